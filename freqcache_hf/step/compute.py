"""One pass of a plan through the model: vision, the gates, the prefill, the decode.

``compute`` runs them in order, each section timed on the step's clock, and returns what they
made as one frozen :class:`Computed`, which the verifier judges, the session commits and the
recorder reads. A plan the margin check does not trust is computed again from the planner's
fallback plan (:meth:`Computed.after` keeps the first pass's margin and both prefills' FLOPs).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from freqcache_hf.config import Settings
from freqcache_hf.drafting import Drafts
from freqcache_hf.session import Session
from freqcache_hf.step import gates
from freqcache_hf.step.decode import Decoded, decode
from freqcache_hf.step.plan import ReusePlan
from freqcache_hf.step.prefill import Prefilled, prefill
from freqcache_hf.step.vision import Features, vision_features
from freqcache_hf.timing import Clock


@dataclass(frozen=True)
class Computed:
    """A plan computed.

    Attributes:
        plan: the plan as the gates left it.
        features: the vision features it needed, and which images went through the vision tower.
        inputs: the current view's inputs behind its K/V, for the next step's gates (None without them).
        prefilled: the prompt's K/V, what the blend recomputed, the prefill's FLOPs.
        decoded: the answer and the cache it was decoded from.
        margin: the answer's margin the margin check read (the first pass's, after a fallback).
        flops: the prefills' FLOPs (when counted; both passes', after a fallback).
    """

    plan: ReusePlan
    features: Features
    inputs: torch.Tensor | None
    prefilled: Prefilled
    decoded: Decoded
    margin: float | None
    flops: int | None

    def after(self, first: Computed) -> Computed:
        """This pass (a fallback) as the record of its step: ``first``'s margin, the one that
        fired, and both passes' FLOPs and decode passes."""
        flops = None if self.flops is None else self.flops + (first.flops or 0)
        decoded = dataclasses.replace(self.decoded, counts=first.decoded.counts + self.decoded.counts)
        return dataclasses.replace(self, margin=first.margin, flops=flops, decoded=decoded)

    @property
    def answer(self) -> tuple[int, ...]:
        """The answer's token ids."""
        return tuple(self.decoded.sequences[0, self.plan.layout.length :].tolist())


@dataclass(frozen=True)
class Call:
    """What a ``generate`` call brings to every pass of its step.

    Attributes:
        kwargs: its keyword arguments (the prompt's tensors taken out).
        clock: the step's clock.
        count_flops: its prefills run under torch's FLOP counter.
        undrafted: why it decodes without drafts (:func:`~freqcache_hf.step.request.why_undrafted`;
            None: it may draft).
        tried: the answer an earlier pass of this step decoded (the one the margin check did not
            trust), drafted from first.
    """

    kwargs: dict[str, Any]
    clock: Clock
    count_flops: bool = False
    undrafted: str | None = None
    tried: tuple[int, ...] = ()


def compute(adapter: Any, session: Session, plan: ReusePlan, settings: Settings, call: Call) -> Computed:
    """``plan`` through vision, the gates, the prefill and the decode."""
    checks, blend_share, clock = settings.checks, settings.cache.blend_share, call.clock
    with clock.section("vision"):
        features = vision_features(adapter, session, plan, checks)
    inputs = None
    with clock.section("checks"):
        if checks is not None and checks.needs_features:
            evidence = gates.Evidence(features.current(plan), session.base_inputs)
            plan = gates.narrow(adapter, plan, evidence, checks, blend_share is not None)
            inputs = gates.inputs_behind_kv(plan, evidence)
    with clock.section("prefill"):
        prefilled = prefill(adapter, session, plan, features, blend_share, call.count_flops)
    with clock.section("decode"):
        decoded = decode(adapter, plan, prefilled, call.kwargs, checks, drafts(session, plan, settings, call))
    return Computed(plan, features, inputs, prefilled, decoded, decoded.margin, prefilled.flops)


def drafts(session: Session, plan: ReusePlan, settings: Settings, call: Call) -> Drafts | None:
    """What this pass drafts its answer from (the earlier answers of the session, this step's
    tried one first), or None: drafting is off (``draft_tokens`` 0), the call cannot draft, or
    there is no earlier answer."""
    answers = session.answers.for_turn(plan.match.follow_up)
    if call.tried:
        answers = [call.tried, *answers]
    if not settings.cache.draft_tokens or call.undrafted is not None or not answers:
        return None
    return Drafts(tuple(answers), settings.cache.draft_tokens)
