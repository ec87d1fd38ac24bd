"""How approximate each position's K/V are: a depth per prompt position.

A position's K/V are exact (depth 0) when they are what stock Transformers would compute from
exact K/V before them. Reusing K/V in another context (a moved history frame, a token the
strategy takes from the last frame, an image from the frame store) approximates them: their
depth is the depth the numbers had where they were computed (their *origin depth*) plus one.
A computed position reads every position before it through attention, so its depth is the
largest depth before it; its origin depth is the same. The exact prefix keeps both as they were.

Two per-position tensors are kept with the cached sequence: ``depth`` (how approximate the K/V
are where they sit) and ``origin`` (the depth of the numbers when they were computed, which a
later reuse adds one to). A reuse whose depth would pass ``max_depth`` is recomputed instead:
that image alone, or with ``depth_action="prompt"`` everything after the exact prefix's depth-0
part, so that depths start again at 0.
"""

from __future__ import annotations

import torch


def fill_computed(depth: torch.Tensor, origin: torch.Tensor, computed: torch.Tensor) -> None:
    """Set ``depth`` and ``origin`` (``(L,)``, in place) at the ``computed`` positions (bool
    ``(L,)``) to the largest depth before each (0 for none); the other positions are read."""
    known = torch.where(computed, 0, depth)
    running = torch.cummax(known, dim=0).values
    before = torch.cat([running.new_zeros(1), running[:-1]])
    depth.copy_(torch.where(computed, before, depth))
    origin.copy_(torch.where(computed, before, origin))


def reuse_allowed(origin: torch.Tensor, max_depth: int | None) -> torch.Tensor:
    """Whether K/V of origin depth ``origin`` may be reused once more under ``max_depth``."""
    if max_depth is None:
        return torch.ones_like(origin, dtype=torch.bool)
    return origin + 1 <= max_depth
