"""The reuse-age bound: a token reused ``max_reuse_age`` steps in a row is recomputed.

A reused token's K/V were computed in an older prompt's context; reusing it again carries that
approximation one more step. Each token of the current frame has an age: 0 when computed, its
source token's age + 1 when reused. ``bound_reuse_age`` takes a strategy's plan and the ages of
the base frame's tokens and drops every reuse that would exceed the bound.
"""

from __future__ import annotations

import dataclasses

import torch

from freqcache_hf.selection.base import TokenPlan


def bound_reuse_age(
    plan: TokenPlan, base_ages: torch.Tensor | None, max_age: int | None
) -> tuple[TokenPlan, torch.Tensor]:
    """The plan with every reuse older than ``max_age`` steps dropped, and the ages of the
    current frame's tokens under it. ``base_ages``: ``(h', w')`` ages of the base frame's tokens
    (None: all 0, the base was computed); ``max_age`` None keeps the plan as it is."""
    if base_ages is None:
        base_ages = torch.zeros(plan.source_index.numel(), dtype=torch.long)
    source = plan.source_index.clamp(min=0).flatten().to(base_ages.device)
    ages = torch.where(plan.reuse_mask.flatten().to(base_ages.device), base_ages.flatten()[source] + 1, 0)
    ages = ages.view(plan.reuse_mask.shape)
    if max_age is None:
        return plan, ages
    too_old = ages > max_age
    if not bool(too_old.any()):
        return plan, ages
    mask = plan.reuse_mask & ~too_old.to(plan.reuse_mask.device)
    stats = {**plan.stats, "aged_out": int(too_old.sum())}
    return dataclasses.replace(plan, reuse_mask=mask, stats=stats), torch.where(too_old, 0, ages)
