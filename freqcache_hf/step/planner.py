"""The planner: a request and the session's cache in, a frozen :class:`ReusePlan` out.

Three stages, each pure on what it is given:

1. **read**: the prompt's images (identified by their pixels), token ids, M-RoPE positions and
   the current view as the model saw it;
2. **match** (:mod:`freqcache_hf.kv.matching`): the prompt against the session's cached sequence
   and frame store; moved images whose reuse would pass the depth bound are recomputed (with
   ``depth_action="prompt"``, everything from the first approximate position is);
3. **plan the current view**: the strategy's plan against the base's current view, bounded by
   reuse age and depth, and every prefill position's source.

:meth:`Planner.fallback` is the plan the margin check falls back to: only the exact prefix's
depth-0 K/V (stock's own) reused, everything after it recomputed.
"""

from __future__ import annotations

import dataclasses

import torch

from freqcache_hf.config import Settings
from freqcache_hf.errors import FreqCacheError
from freqcache_hf.kv.depth import reuse_allowed
from freqcache_hf.kv.matching import DEPTH_BOUND, Match, MatchRules, cut_to_exact_depth_0, match_prompt
from freqcache_hf.kv.store import StoredImage
from freqcache_hf.pixels import image_keys, image_slices
from freqcache_hf.selection.age import bound_reuse_age
from freqcache_hf.selection.checks import AFTER_LOW_MARGIN, LOW_MARGIN
from freqcache_hf.session import Analysed, Session
from freqcache_hf.step.plan import CurrentPlan, Prompt, ReusePlan, sourced
from freqcache_hf.step.request import Request


class Planner:
    """Plans steps of one model under one set of settings (``adapter``: a
    :class:`~freqcache_hf.models.adapter.ModelAdapter`)."""

    def __init__(self, adapter: object, settings: Settings) -> None:
        self.adapter = adapter
        self.settings = settings

    @property
    def _blend(self) -> bool:
        return self.settings.cache.blend_share is not None

    def read(self, request: Request) -> Prompt:
        """Stage 1: the request as FreqCache reads it."""
        slices = image_slices(request.pixel_values, request.image_grid_thw)
        try:
            layout, rope_deltas = self.adapter.layout(request, image_keys(request.pixel_values, request.image_grid_thw))
        except ValueError as error:
            raise FreqCacheError(str(error)) from error
        return Prompt(request, slices, layout, rope_deltas, self.adapter.frame(*slices[-1]))

    def plan(self, session: Session, prompt: Prompt) -> ReusePlan:
        """Stages 2 and 3: what ``prompt`` reuses of ``session``'s cache."""
        match, stored = self._match(session, prompt)
        if match.current is None:
            return sourced(prompt, match, stored, None, session, self._blend)
        current = self._plan_current(session, prompt, match)
        if self.settings.cache.depth_action == "prompt" and current.tokens.stats.get("too_deep"):
            return self._cut(session, prompt, match, DEPTH_BOUND)
        return sourced(prompt, match, stored, current, session, self._blend)

    def fallback(self, session: Session, plan: ReusePlan) -> ReusePlan:
        """``plan`` cut to its exact prefix's depth-0 part, the rest recomputed (``low margin``):
        the margin check's second pass, whose answer is full compute's at less than its cost."""
        return self._cut(session, plan.prompt, plan.match, LOW_MARGIN)

    def _cut(self, session: Session, prompt: Prompt, match: Match, reason: str) -> ReusePlan:
        """``match`` cut to its exact prefix's depth-0 part, nothing moved or planned after it
        (see :func:`~freqcache_hf.kv.matching.cut_to_exact_depth_0`)."""
        cut = cut_to_exact_depth_0(match, session.depth, prompt.layout, reason)
        return sourced(prompt, cut, {}, None, session, self._blend)

    def _match(self, session: Session, prompt: Prompt) -> tuple[Match, dict[int, StoredImage]]:
        """Stage 2; after a low-margin step whose check said ``next``, nothing is reused."""
        if session.full_next:
            return Match(restart=AFTER_LOW_MARGIN), {}
        cache = self.settings.cache
        rules = MatchRules(self.adapter.markers, cache.max_text_edit, cache.reuse_history)
        match = match_prompt(session.cached, session.prompt_length, session.base_length, prompt.layout, rules,
                             session.store)  # fmt: skip
        bounded, stored = self._bound_image_depth(session, match)
        if cache.depth_action == "prompt" and DEPTH_BOUND in bounded.misses.values():
            return cut_to_exact_depth_0(match, session.depth, prompt.layout), {}
        return bounded, stored

    def _bound_image_depth(self, session: Session, match: Match) -> tuple[Match, dict[int, StoredImage]]:
        """``match`` without the moved images whose depth would pass ``max_depth`` (they are
        recomputed, their miss ``depth bound``), and the store's entries of the moved images it
        holds: those of ``match.stored``, and those of the last prompt too (their keys are then
        rotated once from where they were computed, not once per step, whose rounding would add
        up in bf16)."""
        max_depth = self.settings.cache.max_depth
        keys = {**{k: span.key for k, span in match.carried.items()}, **match.stored}
        stored = {k: entry for k, key in keys.items() if (entry := session.store.get(key)) is not None}
        if max_depth is None:
            return match, stored
        too_deep = set()
        for k in keys:
            # The same numbers either way: the store's entry, else the last prompt's positions.
            span = match.carried.get(k)
            origin = stored[k].origin_depth if k in stored else session.origin[span.start : span.end]
            if not bool(reuse_allowed(origin, max_depth).all()):
                too_deep.add(k)
        bounded = dataclasses.replace(
            match,
            carried={k: v for k, v in match.carried.items() if k not in too_deep},
            stored={k: v for k, v in match.stored.items() if k not in too_deep},
            misses={**match.misses, **dict.fromkeys(too_deep, DEPTH_BOUND)},
        )
        return bounded, {k: entry for k, entry in stored.items() if k not in too_deep}

    def _plan_current(self, session: Session, prompt: Prompt, match: Match) -> CurrentPlan:
        """Stage 3: the strategy's plan of the current view against the base's, without the
        reuses past the strategy's age bound or the depth bound, and each token's reuse age."""
        strategy = self.settings.strategy
        analysed = self._analysed(session, prompt)
        tokens, ages = bound_reuse_age(analysed.tokens, session.base_ages, strategy.max_reuse_age)
        max_depth = self.settings.cache.max_depth
        if max_depth is None:
            return CurrentPlan(tokens, ages, analysed)
        span = match.current
        allowed = reuse_allowed(session.origin[span.start : span.end], max_depth).to(tokens.source_index.device)
        keep = allowed[tokens.source_index.clamp(min=0).flatten()].view(tokens.reuse_mask.shape)
        if bool((tokens.reuse_mask & ~keep).any()):
            stats = {**tokens.stats, "too_deep": int((tokens.reuse_mask & ~keep).sum())}
            tokens = dataclasses.replace(tokens, reuse_mask=tokens.reuse_mask & keep, stats=stats)
        return CurrentPlan(tokens, torch.where(tokens.reuse_mask.to(ages.device), ages, 0), analysed)

    def _analysed(self, session: Session, prompt: Prompt) -> Analysed:
        """The strategy's plan of the current view against the base's; the pair the session's
        last analysis was of (the same two pictures, the same strategy) is not analysed again,
        nor the base's picture where that analysis made it as its current view."""
        strategy, last = self.settings.strategy, session.analysed
        key = (session.base_key, prompt.layout.images[-1].key, strategy)
        if last is not None and last.key == key:
            return last
        kept = last is not None and last.current is not None and last.key[1:] == (session.base_key, strategy)
        base = last.current if kept else strategy.prepare(session.base_frame)
        current = base if key[1] == session.base_key else strategy.prepare(prompt.frame)
        return Analysed(key, strategy.plan(base, current), current)
