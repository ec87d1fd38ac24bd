"""The verifier: the margin check (Gated VLA-Cache) judges a step by its outcome, the answer.

Where the prompt holds visual K/V that are not stock's own (reused from another context, or in
the exact prefix at a depth above 0: approximated at an earlier step) and the answer is a near
tie (its margin below ``min_answer_margin``), the step is not trusted: with ``margin_action
"now"`` the controller computes it again from the planner's fallback plan (stock's own K/V
only), with ``"next"`` the answer stands and the next step reuses nothing.
"""

from __future__ import annotations

import warnings

import torch

from freqcache_hf.errors import FreqCacheWarning
from freqcache_hf.selection.checks import CheckSettings
from freqcache_hf.session import Session
from freqcache_hf.step.compute import Computed


def margin_verdict(session: Session, computed: Computed, checks: CheckSettings | None) -> bool | None:
    """Whether the margin check fires on this step (True: the answer is not trusted); None where
    it cannot: the check is off, or every visual K/V of the prompt is stock's own."""
    if checks is None or checks.min_answer_margin is None or computed.margin is None:
        return None
    plan = computed.plan
    layout = plan.layout
    approximate = torch.zeros(layout.length, dtype=torch.bool, device=layout.input_ids.device)
    for span in layout.images:
        approximate[span.start : span.end] = True  # every visual position, to start with
    n_exact = plan.match.n_exact
    if n_exact:
        approximate[:n_exact] &= session.depth[:n_exact].to(approximate.device) > 0
    approximate[computed.prefilled.computed_in_full(plan).to(approximate.device)] = False
    if not bool(approximate.any()):
        return None
    return computed.margin < checks.min_answer_margin


class MarginTally:
    """How often the margin check fired on the steps it could fire on; said once (a
    ``FreqCacheWarning``) when that is nearly every one of them: a model unsure of nearly every
    answer (random weights, or a threshold above its margins) gets no reuse, only a second
    prefill, and its user should hear which setting changes that."""

    AFTER = 8  # steps the check could fire on, before a share is worth a word
    NEARLY_ALL = 0.9

    def __init__(self, strategy_name: str) -> None:
        self.strategy_name = strategy_name
        self.armed = self.fired = 0
        self.said = False

    def count(self, fired: bool | None) -> None:
        """One step's verdict (None: the check could not fire)."""
        if fired is None:
            return
        self.armed, self.fired = self.armed + 1, self.fired + int(fired)
        if self.said or self.armed < self.AFTER or self.fired < self.NEARLY_ALL * self.armed:
            return
        self.said = True
        warnings.warn(
            f"the margin check (strategy {self.strategy_name!r}) computed {self.fired} of {self.armed} reusing steps "
            "again: this model's answers are near ties at min_answer_margin, so it pays for a second prefill "
            "instead of reusing; min_answer_margin=None turns the check off, a smaller min_answer_margin fires it less",
            FreqCacheWarning,
            stacklevel=2,
        )
