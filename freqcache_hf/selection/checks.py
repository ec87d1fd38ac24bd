"""Model-aware checks of a plan: the model's own evidence that a planned reuse is safe.

The frequency modules propose which current-view tokens may reuse K/V (their candidates and
budget are the upper bound); these checks can only take reuses away. Each reads evidence the
controller computes and hands over, so selection stays apart from the compute that consumes it:

- ``feature_gate``: the vision encoder's output of each token against the input its cached K/V
  were computed from (STC gates ViT-feature reuse the same way, on cosine similarity);
- ``deviation_check``: the first decoder layer's K/V of each token against the cached ones'
  (CacheBlend recomputes the tokens of highest deviation). At layer 0 a token's K/V depend on
  its input alone, so the controller gets them from two projections, without attention;
- ``answer_margin``: an answer token's logit margin; the smallest of the first ``margin_tokens``
  the controller compares with ``min_answer_margin`` after the decode (Gated VLA-Cache
  recomputes a low-margin step).

Their settings are :class:`~freqcache_hf.config.CheckSettings`. The reasons they give the
tokens they take away are the step records' ``recomputed`` keys.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from freqcache_hf.selection.base import TokenPlan

FEATURE_CHANGED = "feature changed"  # the embedding check took the reuse away
KV_DEVIATION = "kv deviation"  # the first-layer deviation check took it away
LOW_MARGIN = "low margin"  # the margin check recomputed the step after its exact depth-0 prefix
AFTER_LOW_MARGIN = "after low margin"  # the margin check (``next``) recomputes the step after one


def _take_away(plan: TokenPlan, drop: torch.Tensor, reason: str) -> TokenPlan:
    """``plan`` without the reuses in ``drop`` (``(h, w)`` bool), counted under ``reason``."""
    drop = drop & plan.reuse_mask
    stats = {**plan.stats, reason: int(plan.stats.get(reason, 0)) + int(drop.sum())}
    return dataclasses.replace(plan, reuse_mask=plan.reuse_mask & ~drop, stats=stats)


def source_rows(plan: TokenPlan, base: torch.Tensor) -> torch.Tensor:
    """``(h * w, d)``: the row of ``base`` (the base view's per-token inputs) each token would
    reuse (row 0 where it reuses nothing: read only where ``reuse_mask`` is set)."""
    return base[plan.source_index.clamp(min=0).flatten().to(base.device)]


def feature_gate(plan: TokenPlan, current: torch.Tensor, base: torch.Tensor | None, min_cosine: float) -> TokenPlan:
    """``plan`` keeping a reuse only where the cosine similarity of the token's input
    (``current``, ``(h * w, d)``) and its source's (``base``, the inputs the cached K/V were
    computed from) is at least ``min_cosine``; with no ``base`` nothing is kept."""
    if base is None:
        return _take_away(plan, plan.reuse_mask, FEATURE_CHANGED)
    cosine = torch.nn.functional.cosine_similarity(current.float(), source_rows(plan, base).float(), dim=-1)
    changed = (cosine < min_cosine).view(plan.reuse_mask.shape).to(plan.reuse_mask.device)
    return _take_away(plan, changed, FEATURE_CHANGED)


def kv_deviation(new: torch.Tensor, cached: torch.Tensor) -> torch.Tensor:
    """Per token, the relative L2 distance of its new K/V (``(n, d)``, keys and values side by
    side) from the cached ones."""
    new, cached = new.float(), cached.float()
    return (new - cached).norm(dim=-1) / new.norm(dim=-1).clamp_min(1e-12)


def deviation_check(plan: TokenPlan, deviation: torch.Tensor, share: float) -> TokenPlan:
    """``plan`` without the ``ceil(share * n_reused)`` planned reuses of largest ``deviation``
    (``(h * w,)``, read only where ``reuse_mask`` is set)."""
    n_drop = math.ceil(share * plan.n_reused)
    if n_drop == 0:
        return plan
    mask = plan.reuse_mask.flatten()
    scores = torch.where(mask, deviation.to(mask.device).float(), float("-inf"))
    drop = torch.zeros_like(mask)
    drop[torch.topk(scores, n_drop).indices] = True
    return _take_away(plan, drop.view(plan.reuse_mask.shape), KV_DEVIATION)


def answer_margin(scores: torch.Tensor) -> float:
    """An answer token's margin: its top score less the runner-up's, over the tokens the logits
    processors left possible (``inf`` where one token is left)."""
    finite = scores[0].float()
    finite = finite[torch.isfinite(finite)]
    if finite.numel() < 2:
        return math.inf
    top = torch.topk(finite, 2).values
    return float(top[0] - top[1])
