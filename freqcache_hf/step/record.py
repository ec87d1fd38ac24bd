"""The recorder: a step's record (:class:`~freqcache_hf.session.StepRecord`) from its plan and
its outcome: what was reused, from where, why the rest was not, and the time."""

from __future__ import annotations

import torch

from freqcache_hf.kv.layout import PromptLayout
from freqcache_hf.kv.matching import DEPTH_BOUND, Match
from freqcache_hf.selection.base import TokenPlan
from freqcache_hf.selection.checks import FEATURE_CHANGED, KV_DEVIATION
from freqcache_hf.session import ImageRecord, Session, StepRecord
from freqcache_hf.step.compute import Computed

# Why the strategy's current frame has recomputed tokens (``ImageRecord.recomputed``).
FLUSHED = "flushed"  # the strategy saw a scene cut
BY_STRATEGY = "strategy"  # the strategy did not pick them (not aligned, an edge, past the budget)
AGE_BOUND = "age bound"  # their reuse would pass the strategy's max_reuse_age
BLENDED = "blend"  # reused, then recomputed in full by the blend (the cache setting blend_share)
FOLLOW_UP = "follow-up turn"  # new in a turn that continues the last prompt (computed, nothing planned)


def step_record(session: Session, strategy: str, computed: Computed, latency_ms: dict[str, float]) -> StepRecord:
    """The record of a computed step, once it is committed to ``session`` (its depths and store
    are the step's own then)."""
    plan = computed.plan
    layout, match = plan.layout, plan.match
    images = image_records(layout, match, plan.tokens, computed.features.computed, session.depth)
    if plan.approximate is not None:
        count_blended(images, layout, plan.approximate, computed.prefilled.blended)
    current, counts = images[-1], computed.decoded.counts
    return StepRecord(
        step=session.steps, session=session.name, strategy=strategy, n_tokens=layout.n_visual,
        n_reused=sum(record.n_reused for record in images),
        n_recomputed=int(computed.prefilled.computed_in_full(plan).numel()), n_prefix_reused=match.n_exact,
        n_prompt=layout.length, full_recompute=match.restart, follow_up=match.follow_up, flushed=current.flushed,
        shift=current.shift, sim_freq=current.sim_freq, entropy=current.entropy, alpha=current.alpha,
        n_candidates=current.n_candidates, images=images, store_images=len(session.store),
        store_bytes=session.store.nbytes, latency_ms=latency_ms, prefill_flops=computed.flops,
        answer_margin=computed.margin, n_answer=len(computed.answer), decode_passes=counts.passes,
        n_decoded=counts.tokens, n_drafted=counts.drafted, n_accepted=counts.accepted,
    )  # fmt: skip


def image_records(
    layout: PromptLayout, match: Match, tokens: TokenPlan | None, computed: list[bool], depth: torch.Tensor
) -> list[ImageRecord]:
    """One record per image: how many of its tokens reused K/V, from where, and why the others
    were recomputed."""
    records = []
    for index, span in enumerate(layout.images):
        role = "current" if index == len(layout.images) - 1 else "history"
        if span.end <= match.n_exact:
            record = ImageRecord(n_tokens=span.length, n_reused=span.length, flushed=False, source="exact")
        elif index in match.carried:
            record = ImageRecord(n_tokens=span.length, n_reused=span.length, flushed=False, source="last prompt")
        elif index in match.stored:
            record = ImageRecord(n_tokens=span.length, n_reused=span.length, flushed=False, source="store")
        elif role == "current" and tokens is not None:
            record = strategy_record(tokens, span.length)
        else:
            record = ImageRecord(n_tokens=span.length, n_reused=0, flushed=False)
            record.recomputed = {match.restart or match.misses.get(index, FOLLOW_UP): span.length}
        record.role = role
        record.depth = int(depth[span.start : span.end].max())
        record.vision_cached = not computed[index]
        records.append(record)
    return records


def count_blended(
    images: list[ImageRecord], layout: PromptLayout, approximate: torch.Tensor, blended: torch.Tensor
) -> None:
    """The blend in each image's record: its reused tokens after the exact prefix (their first
    two layers' K/V computed fresh) in ``n_blended``, those recomputed in full no longer reused."""
    for record, span in zip(images, layout.images, strict=True):
        n_recomputed = int(((blended >= span.start) & (blended < span.end)).sum())
        n_approximate = int(((approximate >= span.start) & (approximate < span.end)).sum())
        record.n_reused -= n_recomputed
        record.n_blended = n_approximate - n_recomputed
        if n_recomputed:
            record.recomputed[BLENDED] = n_recomputed


def strategy_record(tokens: TokenPlan, n_tokens: int) -> ImageRecord:
    """The current view's record where the strategy planned it: its reuse, each reason the others
    were recomputed (the strategy, a flush, the bounds, the gates) and its analysis."""
    record = ImageRecord(n_tokens=n_tokens, n_reused=tokens.n_reused, flushed=tokens.flushed, source="strategy")
    bounded = {AGE_BOUND: int(tokens.stats.get("aged_out", 0)), DEPTH_BOUND: int(tokens.stats.get("too_deep", 0)),
               **{reason: int(tokens.stats.get(reason, 0)) for reason in (FEATURE_CHANGED, KV_DEVIATION)}}  # fmt: skip
    by_strategy = n_tokens - tokens.n_reused - sum(bounded.values())
    counts = {FLUSHED if tokens.flushed else BY_STRATEGY: by_strategy, **bounded}
    record.recomputed = {reason: count for reason, count in counts.items() if count}
    details = tokens.details
    if details is not None:
        record.shift = (int(details.shift[0]), int(details.shift[1]))
        record.sim_freq = float(details.sim_freq)
        record.entropy = float(details.entropy)
        record.alpha = float(details.alpha)
        record.n_candidates = int(details.n_candidates)
    return record
