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

Their settings are :class:`CheckSettings`. The reasons they give the
tokens they take away are the step records' ``recomputed`` keys.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

import torch

from freqcache_hf.selection.base import TokenPlan
from freqcache_hf.validate import check_fields

MarginAction = Literal["now", "next"]


@dataclass(frozen=True)
class CheckSettings:
    """The model-aware checks (:mod:`freqcache_hf.selection.checks`); each can only take reuses away.

    Attributes:
        min_feature_cosine: the embedding check (not in the paper; ``None``: off): a planned
            reuse of the current view is kept only where the token's vision-encoder output (the
            language model's input) has at least this cosine similarity, in [-1, 1], with the
            input its cached K/V were computed from. The vision tower then runs on the current
            view every step.
        kv_recompute_share: the first-layer deviation check (CacheBlend's selection; 0: off): of
            the planned reuses, this share with the largest first-layer K/V deviation (new K/V
            against the cached ones' inputs through layer 0's projections) is recomputed.
        min_answer_margin: the margin check (Gated VLA-Cache; ``None``: off): a step whose
            prompt holds visual K/V that are not stock's own and whose answer margin (the
            smallest logit margin, top 1 less top 2 after the call's own logits processors and
            before sampling's temperature or top-k/top-p, of its first ``margin_tokens`` tokens)
            is below this is computed again from stock's own K/V. A margin is a log-probability
            ratio, so 0.1 means the two likeliest tokens lie within 10 % of each other.
        margin_tokens: how many of the answer's first tokens the margin check reads (2, the
            default: a navigation answer's row and column, a near tie in either).
        margin_action: ``now`` (the step again, only its exact prefix's depth-0 K/V reused, which
            are stock's own: its answer is full compute's) or ``next`` (the answer stands, the
            next step runs in full).

    The default values are the default preset's, chosen by outcome on the navigation task
    (docs/default-preset.md); the paper preset has neither check (``preset("off")``).
    """

    min_feature_cosine: float | None = 0.99
    kv_recompute_share: float = 0.0
    min_answer_margin: float | None = 0.15
    margin_action: MarginAction = "now"
    margin_tokens: int = 2

    def __post_init__(self) -> None:
        check_fields(self, "check setting")
        cosine, share, margin = self.min_feature_cosine, self.kv_recompute_share, self.min_answer_margin
        if cosine is not None and not -1.0 <= cosine <= 1.0:
            raise ValueError(f"min_feature_cosine is a cosine, in [-1, 1] (or None: off), got {cosine}")
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"kv_recompute_share is a share of the planned reuses, in [0, 1], got {share}")
        if margin is not None and margin < 0:
            raise ValueError(f"min_answer_margin is a logit margin, 0 or more (or None: off), got {margin}")
        if self.margin_tokens < 1:
            raise ValueError(f"margin_tokens is a count of answer tokens, at least 1, got {self.margin_tokens}")

    @classmethod
    def preset(cls, name: str) -> CheckSettings:
        """``default`` (the measured default's checks) or ``off`` (the paper's: none)."""
        return cls() if name == "default" else cls(min_feature_cosine=None, min_answer_margin=None)

    @property
    def needs_features(self) -> bool:
        """Whether a check reads the current view's features (the vision tower then runs every step)."""
        return self.min_feature_cosine is not None or self.kv_recompute_share > 0

    def unread(self) -> dict[str, str]:
        """The settings the others leave unused, each with the reason (a value given for one is refused)."""
        if self.min_answer_margin is None:
            reason = "min_answer_margin is not set (the margin check is off)"
            return {"margin_action": reason, "margin_tokens": reason}
        return {}


def check_setting_names() -> list[str]:
    """Every field of :class:`CheckSettings`."""
    return [field.name for field in dataclasses.fields(CheckSettings)]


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
    values = scores[0].float()
    if values.numel() >= 2:
        top = torch.topk(values, 2).values
        if bool(torch.isfinite(top).all()):  # then nothing non-finite ranks above them (topk puts NaN first)
            return float(top[0] - top[1])
    finite = values[torch.isfinite(values)]
    if finite.numel() < 2:
        return math.inf
    top = torch.topk(finite, 2).values
    return float(top[0] - top[1])
