"""The gates: model-aware checks that narrow a plan of the current view on the model's evidence.

Each takes a :class:`ReusePlan` and the evidence (the current view's vision features, the inputs
the cached K/V were computed from) and returns a plan that reuses no more
(:mod:`freqcache_hf.selection.checks` holds the decisions; here they meet the model):

- the **embedding check** (``min_feature_cosine``): a reuse stands where the token's vision
  feature is close enough to the input behind its K/V;
- the **first-layer deviation check** (``kv_recompute_share``): the share of reuses whose
  first-layer K/V would move most is recomputed.

The margin check is not a gate: it judges the answer (:mod:`freqcache_hf.step.verify`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from freqcache_hf.kv import engine
from freqcache_hf.selection.checks import CheckSettings, deviation_check, feature_gate, kv_deviation, source_rows
from freqcache_hf.step.plan import ReusePlan


@dataclass(frozen=True)
class Evidence:
    """What the gates read: the current view's features ``(h * w, hidden)`` and the inputs behind
    the base view's K/V (None: nothing to compare with, as when the checks came on after it)."""

    current: torch.Tensor
    base: torch.Tensor | None


def narrow(adapter: object, plan: ReusePlan, evidence: Evidence, checks: CheckSettings, blend: bool) -> ReusePlan:
    """``plan`` through the embedding check, then the first-layer deviation check."""
    tokens = plan.tokens
    if tokens is None or not tokens.n_reused:
        return plan
    if evidence.base is None:
        tokens = feature_gate(tokens, evidence.current, None, 1.0)
    elif checks.min_feature_cosine is not None:
        tokens = feature_gate(tokens, evidence.current, evidence.base, checks.min_feature_cosine)
    if checks.kv_recompute_share > 0 and tokens.n_reused:
        deviation = first_layer_deviation(adapter, tokens, evidence)
        tokens = deviation_check(tokens, deviation, checks.kv_recompute_share)
    return plan if tokens is plan.tokens else plan.with_tokens(tokens, blend)


def first_layer_deviation(adapter: object, tokens: object, evidence: Evidence) -> torch.Tensor:
    """Per current-view token, its first-layer K/V deviation from its source's (0 where it reuses
    nothing); only the planned reuses go through layer 0's projections."""
    current = evidence.current
    rows = torch.nonzero(tokens.reuse_mask.flatten()).flatten().to(current.device)
    deviation = torch.zeros(current.shape[0], device=current.device)
    new = engine.first_layer_kv(adapter.text_model, current[rows])
    cached = engine.first_layer_kv(adapter.text_model, source_rows(tokens, evidence.base)[rows].to(current.dtype))
    deviation[rows] = kv_deviation(new, cached)
    return deviation


def inputs_behind_kv(plan: ReusePlan, evidence: Evidence) -> torch.Tensor:
    """The current view's inputs behind its K/V once ``plan`` is computed (the base's where a token
    is reused, its own features elsewhere), which the next step's gates compare with."""
    current, tokens = evidence.current, plan.tokens
    reused = None if tokens is None else tokens.reuse_mask.flatten().to(current.device)[:, None]
    if reused is None or not bool(reused.any()):
        return current
    return torch.where(reused, source_rows(tokens, evidence.base).to(current.dtype), current)
