"""FreqCache on Qwen2.5-VL: the controller that makes a plain per-step ``generate()`` reuse K/V.

``attach`` gives a loaded model a ``model.freqcache`` controller and replaces the instance's
``generate``; ``model.freqcache.detach()`` (or leaving an ``attached(model)`` block) restores
it. Each call goes through these stages, one method each:

1. **request**: the prompt's tensors are taken out of the keyword arguments and checked;
2. **layout**: token ids, M-RoPE positions and image spans (each image identified by its pixels);
3. **match** (``freqcache_hf.kv.matching``): the prompt against the session's cached sequence —
   exact prefix, follow-up turn, local text edits, images by identity (from the last prompt or
   the session's frame store), or a restart; reuses past the depth bound are dropped;
4. **plan**: the strategy decides the current frame's tokens against the base's current frame,
   and every prefill position gets its source (or "recompute"), checked against the plan's
   invariants;
5. **vision**: features for the images that have a recomputed token (kept per session);
6. **prefill** (``freqcache_hf.kv.engine``): reused K/V gathered and re-rotated, the recomputed
   positions through the decoder layers;
7. **decode**: the stock ``generate`` from that cache computes the last prompt token and the answer;
8. **bookkeeping**: the K/V of the prompt and the answer are kept for the next step, with each
   position's depth (``freqcache_hf.kv.depth``); the images' K/V go to the frame store
   (``freqcache_hf.kv.store``), and the step's record is written.

A model class with InternVLA-N1's latent pass (``generate_latents``, ``get_n_query()``,
``get_model().latent_queries``) also gets a ``generate_latents`` that computes only the latent
queries (and the answer's last token) on top of the session's cached K/V, when given the last
step's output ids and images; anything else runs the stock method.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import inspect
import sys
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from transformers import Qwen2_5_VLForConditionalGeneration

from freqcache_hf.config import CheckSettings, Settings
from freqcache_hf.errors import FreqCacheError, FreqCacheWarning, check_session_known
from freqcache_hf.kv import engine
from freqcache_hf.kv.config import CacheConfig
from freqcache_hf.kv.depth import fill_computed, reuse_allowed
from freqcache_hf.kv.layout import PromptLayout, find_images
from freqcache_hf.kv.matching import (
    DEPTH_BOUND,
    Match,
    MatchRules,
    build_sources,
    check_sources,
    cut_to_exact_depth_0,
    match_prompt,
)
from freqcache_hf.kv.rope import check_rotary_is_a_rotation
from freqcache_hf.kv.store import FrameStore, StoredImage
from freqcache_hf.models.backends import backend
from freqcache_hf.models.pixels import frames_from_pixel_values, image_key, image_slices, normalisation
from freqcache_hf.models.settings import CacheSettings
from freqcache_hf.names import DEFAULT_SESSION
from freqcache_hf.random_weights import RANDOM_WEIGHTS_NOTE, has_random_weights
from freqcache_hf.selection import ReuseStrategy, TokenPlan
from freqcache_hf.selection.age import bound_reuse_age
from freqcache_hf.selection.checks import (
    AFTER_LOW_MARGIN,
    FEATURE_CHANGED,
    KV_DEVIATION,
    LOW_MARGIN,
    answer_margin,
    deviation_check,
    feature_gate,
    kv_deviation,
    source_rows,
)
from freqcache_hf.session import ImageRecord, KeptStep, Session, StepRecord
from freqcache_hf.timing import Clock

# Why the strategy's current frame has recomputed tokens (``ImageRecord.recomputed``).
FLUSHED = "flushed"  # the strategy saw a scene cut
BY_STRATEGY = "strategy"  # the strategy did not pick them (not aligned, an edge, past the budget)
AGE_BOUND = "age bound"  # their reuse would pass the strategy's max_reuse_age
BLENDED = "blend"  # reused, then recomputed in full by the blend (the cache setting blend_share)
FOLLOW_UP = "follow-up turn"  # new in a turn that continues the last prompt (computed, nothing planned)


_ABSENT = object()  # an instance attribute attach found missing (the class's method showed through)


def attach(
    model: Qwen2_5_VLForConditionalGeneration, settings: Settings, checkpoint: str | Path | None = None
) -> FreqCacheController:
    """Give ``model`` a FreqCache controller (``model.freqcache``) and a reusing ``generate``
    (and ``generate_latents``, for InternVLA-N1's latent pass); ``model.freqcache.detach()``
    puts back what was there."""
    if isinstance(getattr(model, "freqcache", None), FreqCacheController):
        raise FreqCacheError("this model already has a FreqCache controller: call model.freqcache.detach() first")
    controller = make_controller(model, settings, checkpoint)
    replaced = {"freqcache": controller, "generate": controller.generate}
    if has_latent_pass(model):
        replaced["generate_latents"] = controller.generate_latents
    controller._replaced = {name: vars(model).get(name, _ABSENT) for name in replaced}
    for name, value in replaced.items():
        setattr(model, name, value)
    return controller


@contextlib.contextmanager
def attached(
    model: Qwen2_5_VLForConditionalGeneration,
    strategy_name: str = "freqcache",
    config: Mapping[str, object] | None = None,
) -> Iterator[FreqCacheController]:
    """FreqCache on an already loaded ``model`` for the ``with`` block only: attached on entry,
    detached in ``finally`` (the model is stock again, whatever the block raised). ``config``: the
    strategy's, the checks' and the KV engine's settings in one mapping (:class:`Settings`)."""
    settings = Settings.parse(strategy_name, config)
    controller = attach(model, settings, checkpoint=getattr(model, "name_or_path", None) or None)
    try:
        yield controller
    finally:
        controller.detach()


def latent_start_ids(model: torch.nn.Module) -> list[int]:
    """The tokens InternVLA-N1's ``generate_latents`` puts between the answer and the latent
    queries, read from the model's own code: InternNav's releases of August and September 2025
    append ``TRAJ_START_TOKEN_INDEX`` (151665) there, later ones nothing."""
    method = type(model).generate_latents
    start = getattr(sys.modules.get(method.__module__), "TRAJ_START_TOKEN_INDEX", None)
    try:
        uses_start = "TRAJ_START_TOKEN_INDEX" in inspect.getsource(method)
    except (OSError, TypeError):  # no source to read (a compiled or dynamically built class)
        uses_start = False
    return [int(start)] if uses_start and start is not None else []


def has_latent_pass(model: torch.nn.Module) -> bool:
    """Whether ``model`` has InternVLA-N1's latent pass: ``generate_latents``, ``get_n_query()``
    and ``get_model().latent_queries`` (InternNav's ``InternVLAN1ForCausalLM``)."""
    methods = ("generate_latents", "get_n_query", "get_model")
    if not all(callable(getattr(type(model), name, None)) for name in methods):
        return False
    return isinstance(getattr(model.get_model(), "latent_queries", None), torch.Tensor)


def make_controller(
    model: Qwen2_5_VLForConditionalGeneration, settings: Settings, checkpoint: str | Path | None = None
) -> FreqCacheController:
    """A controller for ``model`` without patching it: several can share one model (each with
    its own sessions), as ``freqcache bench`` does to compare strategies on the same weights.
    ``settings``: ``Settings.parse(cache_strategy, freqcache_config)``; on a checkpoint whose
    config says its weights are random, the margin check is off unless a margin setting was
    given (:func:`for_random_weights`). ``checkpoint``: the folder whose image processor gives
    the pixel normalisation."""
    if not isinstance(model, Qwen2_5_VLForConditionalGeneration):
        raise FreqCacheError(f"FreqCache needs a Qwen2.5-VL model; got {type(model).__name__}")
    settings = for_random_weights(model, settings)
    check_token_size(model, settings.strategy)
    try:
        check_rotary_is_a_rotation(backend().text_model(model).rotary_emb)
    except ValueError as error:
        raise FreqCacheError(str(error)) from error
    return FreqCacheController(model, settings, normalisation(checkpoint))


def for_random_weights(model: Qwen2_5_VLForConditionalGeneration, settings: Settings) -> Settings:
    """``settings`` with the margin check off where ``model``'s config says its weights are
    random and no margin setting was given (:mod:`freqcache_hf.random_weights`), said once."""
    if not has_random_weights(model.config):
        return settings
    changed = settings.for_random_weights()
    if changed is not settings:
        warnings.warn(RANDOM_WEIGHTS_NOTE, FreqCacheWarning, stacklevel=3)
    return changed


def check_token_size(model: Qwen2_5_VLForConditionalGeneration, strategy: ReuseStrategy) -> None:
    """The strategy's block is one of the model's visual tokens."""
    vision = model.config.vision_config
    token = vision.patch_size * vision.spatial_merge_size
    block = getattr(getattr(strategy, "config", strategy), "block_size", token)
    if block != token:
        raise FreqCacheError(f"block_size={block}: one visual token of this model is {token} pixels wide")


class FreqCacheController(CacheSettings):
    """``model.freqcache``: sessions, statistics and the reusing ``generate``.

    Sessions are implicit (one called ``"default"``) or explicit: ``with model.freqcache.session(
    "robot-1"): model.generate(...)`` keeps each robot's history apart. Not thread-safe: one
    ``generate`` at a time per model.
    """

    def __init__(
        self,
        model: Qwen2_5_VLForConditionalGeneration,
        settings: Settings,
        normalisation: tuple[tuple[float, ...], tuple[float, ...]],
    ) -> None:
        self.model = model
        self._settings = settings
        self._image_mean, self._image_std = normalisation  # the image processor's mean and std
        self.sessions: dict[str, Session] = {}
        self._current = DEFAULT_SESSION
        self._stock_generate = type(model).generate.__get__(model)
        self._replaced: dict[str, Any] = {}  # what attach replaced on the model, for detach
        self._count_flops, self._prefill_flops = False, None  # see counting_flops
        self._stock_generate_latents = getattr(type(model), "generate_latents", None)
        # Token ids the latent pass puts between the answer and the latent queries (InternNav's
        # trajectory-start token in its 2025-08/09 releases); read from the model's code.
        self.latent_start_ids = latent_start_ids(model) if has_latent_pass(model) else []
        config = model.config
        self._markers = {config.vision_start_token_id, config.vision_end_token_id}
        self._margin_tally = MarginTally(settings.name)
        self._names: set[str] = set()  # every session that has run, for reset

    def detach(self) -> None:
        """Give the model back what ``attach`` replaced (its own ``generate``, and
        ``generate_latents``) and drop ``model.freqcache`` and every session's history. The
        controller itself still works when called directly."""
        for name, previous in self._replaced.items():
            if previous is _ABSENT:
                vars(self.model).pop(name, None)
            else:
                setattr(self.model, name, previous)
        self._replaced = {}
        self.sessions.clear()

    @contextlib.contextmanager
    def counting_flops(self) -> Iterator[None]:
        """Count each prefill's FLOPs (torch's FlopCounterMode) inside the block: the step
        records' ``prefill_flops``. The counter makes a step several times slower: measure
        latency outside such a block."""
        self._count_flops = True
        try:
            yield
        finally:
            self._count_flops, self._prefill_flops = False, None

    @property
    def strategy_name(self) -> str:
        """The cache strategy's name."""
        return self._settings.name

    @property
    def strategy(self) -> ReuseStrategy:
        """The strategy that plans the current view."""
        return self._settings.strategy

    @property
    def checks(self) -> CheckSettings | None:
        """The model-aware checks' settings (None: the strategy reads none)."""
        return self._settings.checks

    @property
    def config(self) -> CacheConfig:
        """The KV engine's settings."""
        return self._settings.cache

    def configure(self, **settings: Any) -> CacheConfig:
        """Change any setting that decides reuse: the strategy's (``alpha_max``, ``threshold``,
        ...: the strategy is rebuilt from its settings so far and these), the checks' and the KV
        engine's (see :class:`~freqcache_hf.kv.config.CacheConfig`). Every name and value is
        checked first; a refused one changes nothing."""
        changed = self._settings.replace(settings)
        check_token_size(self.model, changed.strategy)
        self._settings = changed
        self._config_changed()
        return self.config

    def settings(self) -> dict[str, Any]:
        """Every setting that decides reuse, as JSON-ready values (:meth:`Settings.to_json`): the
        strategy's name, its settings given so far (the rest are its preset's) and the KV
        engine's whole config. ``from_pretrained(..., cache_strategy=s["cache_strategy"],
        freqcache_config={**s["strategy"], **s["cache"]})`` rebuilds the same controller."""
        return self._settings.to_json()

    def _config_changed(self) -> None:
        """A new config reaches every session's store; a smaller budget evicts at once. Entries
        already stored stay where they are."""
        for session in self.sessions.values():
            session.store.config = self.config
            session.store.shrink()
            session.vision.budget = self.config.max_vision_frames
            session.vision.shrink()

    # --- sessions -------------------------------------------------------------------------

    @contextlib.contextmanager
    def session(self, name: str) -> Iterator[Session]:
        """Run the enclosed ``generate`` calls in session ``name`` (created on first use)."""
        previous, self._current = self._current, name
        try:
            yield self._session(name)
        finally:
            self._current = previous

    def _session(self, name: str) -> Session:
        if name not in self.sessions:
            self.sessions[name] = Session(name, store=FrameStore(self.config))
            self._names.add(name)
        return self.sessions[name]

    def reset(self, name: str | None = None) -> None:
        """Forget the history of session ``name``, or of every session. A name no session has ever
        run under is refused (a typo would leave the robot's history in place): a new session
        starts empty and needs no reset; ``"default"``, the implicit one, is always known."""
        check_session_known(name, self._names)
        if name is None:
            self.sessions.clear()
        elif name in self.sessions:
            self.sessions[name].reset()

    @property
    def last_step(self) -> StepRecord | None:
        """The record of the current session's latest ``generate`` (None before the first, and
        after one that FreqCache did not plan: text only, or ``use_cache=False``)."""
        return self._session(self._current).last_step

    @property
    def last_frame(self) -> torch.Tensor | None:
        """The current session's latest current frame as the model saw it, ``(3, H, W)`` in [0, 1]."""
        return self._session(self._current).current_frame

    @property
    def last_plan(self) -> TokenPlan | None:
        """The strategy's plan for the last image of the current session's latest step (None
        after a full recompute)."""
        return self._session(self._current).last_plan

    # --- generate -------------------------------------------------------------------------

    def stock_generate(self, *args: Any, **kwargs: Any) -> Any:
        """The model's own ``generate``, bypassing FreqCache (no history is read or written)."""
        return self._stock_generate(*args, **kwargs)

    @torch.no_grad()
    def generate(self, inputs: torch.Tensor | None = None, **kwargs: Any) -> Any:
        """``generate`` with K/V reuse across calls of the current session. Same arguments and
        outputs as the stock method; batch size 1, images only (no video)."""
        request = _Request.pop_from(inputs, kwargs, self.model.config.image_token_id)
        if request.pixel_values is None or kwargs.get("use_cache") is False:
            # Nothing to reuse: a text-only prompt, or caching switched off. The session's history
            # stays for the next image step; its record says this call planned nothing.
            session = self._session(self._current)
            session.last_step = session.last_plan = None
            return self._stock_generate(**request.model_inputs(), **kwargs)

        check_generation(self.model, kwargs, request.input_ids.shape[1])
        self._check_streamer(kwargs)
        session = self._session(self._current)
        clock = Clock(request.input_ids.device)
        with clock.section("analysis"):  # everything FreqCache adds before the model runs
            step = self._read(request)
            self._match(session, step)
            self._plan(session, step)
        output, cache = self._compute(session, step, kwargs, clock)
        fired = self._low_margin(session, step)
        self._margin_tally.count(fired)
        if fired:
            if self.checks.margin_action == "now":  # the step again from stock's K/V: full compute's answer
                margin, flops = step.margin, self._prefill_flops
                step = self._from_stock_kv(session, step)
                output, cache = self._compute(session, step, kwargs, clock)
                step.margin = margin  # the record keeps the margin that fired, and both prefills' FLOPs
                if flops is not None:
                    self._prefill_flops += flops
            else:
                step.full_next = True
        self._remember(session, step, cache, output)
        session.record(self._step_record(session, step, clock))
        return output

    def _check_streamer(self, kwargs: dict[str, Any]) -> None:
        """Refuse a streamer where the margin check may decode a step twice (``now``): the
        streamer would print the reused step's answer and then full compute's."""
        checks = self.checks
        if kwargs.get("streamer") is None or checks is None or checks.min_answer_margin is None:
            return
        if checks.margin_action == "now":
            raise FreqCacheError(
                "the margin check (margin_action 'now') may decode a step twice, so a streamer would print two "
                "answers; set margin_action='next' or min_answer_margin=None to stream"
            )

    def _compute(self, session: Session, step: _Step, kwargs: dict[str, Any], clock: Clock) -> tuple[Any, Any]:
        """The stages that run the model on a planned step: vision, checks, prefill, decode."""
        with clock.section("vision"):
            self._vision_features(session, step)
        with clock.section("checks"):
            self._check(session, step)
        with clock.section("prefill"):
            buffers = self._prefill(session, step)
        with clock.section("decode"):
            return self._decode(step, buffers, kwargs)

    # --- the stages of a step, each filling its part of ``_Step`` -------------------------

    def _read(self, request: _Request) -> _Step:
        """Stage 2, layout: the prompt's images (identified by their pixels), token ids, M-RoPE
        positions and the current frame as the model saw it."""
        slices = image_slices(request.pixel_values, request.image_grid_thw)
        layout, rope_deltas = self._layout(request, [image_key(pixels, grid) for pixels, grid in slices])
        return _Step(request, slices, layout, rope_deltas, self._current_frame(slices[-1]))

    def _match(self, session: Session, step: _Step) -> None:
        """Stage 3, match: the prompt against the session's cache, reuses past the depth bound
        dropped; after a low-margin step whose check said ``next``, nothing is reused."""
        if session.full_next:
            step.match = Match(restart=AFTER_LOW_MARGIN)
            return
        rules = MatchRules(self._markers, self.config.max_text_edit, self.config.reuse_history)
        match = match_prompt(session.cached, session.prompt_length, session.base_length, step.layout, rules,
                             session.store)  # fmt: skip
        step.match, step.stored = self._bound_image_depth(session, match)
        if self.config.depth_action == "prompt" and DEPTH_BOUND in step.match.misses.values():
            self._cut_at_the_bound(session, step, match)

    def _plan(self, session: Session, step: _Step) -> None:
        """Stage 4, plan: the strategy's plan of the current frame (bounded by age and depth) and
        every prefill position's source, checked against the plan's invariants."""
        match = step.match
        if match.current is not None:
            plan = self.strategy.plan(session.base_frame, step.frame)
            plan, ages = bound_reuse_age(plan, session.base_ages, self.strategy.max_reuse_age)
            step.plan, step.ages = self._bound_token_depth(session, match, plan, ages)
            if self.config.depth_action == "prompt" and step.plan.stats.get("too_deep"):
                self._cut_at_the_bound(session, step, match)
        self._sources(session, step)

    def _cut_at_the_bound(self, session: Session, step: _Step, match: Match) -> None:
        """``depth_action="prompt"``: ``match`` cut to its exact prefix's depth-0 part, nothing
        moved or planned after it (see :func:`~freqcache_hf.kv.matching.cut_to_exact_depth_0`)."""
        step.match, step.stored = cut_to_exact_depth_0(match, session.depth, step.layout), {}
        step.plan = step.ages = None

    def _sources(self, session: Session, step: _Step) -> None:
        """Every prefill position's source under the step's match and plan, checked against the
        plan's invariants, and the positions to recompute."""
        match, layout, plan = step.match, step.layout, step.plan
        current = None if plan is None else torch.where(plan.reuse_mask, plan.source_index, -1).flatten()
        step.source = build_sources(_moved_from_the_cache(match, step.stored), layout, layout.length - 1, current)
        check_sources(step.source, layout, session.cached, match.n_exact)
        taken = step.source >= 0
        for k in step.stored:
            taken[layout.images[k].start : layout.images[k].end] = True
        step.recompute = torch.nonzero(~taken).flatten()
        if self.config.blend_share is not None:  # every reuse after the exact prefix, for the blend
            step.approximate = match.n_exact + torch.nonzero(taken[match.n_exact :]).flatten()

    def _from_stock_kv(self, session: Session, step: _Step) -> _Step:
        """``step`` planned again for the margin check (``now``): only the part of its exact prefix
        at depth 0 reused, which is stock's own K/V, and everything after it recomputed
        (``low margin``), so the answer is full compute's at less than a full step's cost."""
        match = cut_to_exact_depth_0(step.match, session.depth, step.layout, LOW_MARGIN)
        again = _Step(step.request, step.slices, step.layout, step.rope_deltas, step.frame, match=match)
        self._plan(session, again)
        return again

    @torch.no_grad()
    def generate_latents(
        self, input_ids: torch.Tensor, pixel_values: torch.Tensor, image_grid_thw: torch.Tensor
    ) -> torch.Tensor:
        """InternVLA-N1's latent pass: the last hidden states ``(1, n_query, hidden)`` of the latent
        queries appended to ``input_ids``.

        When ``input_ids`` are the current session's last ``generate`` output (prompt and answer)
        and the images are that prompt's, the session holds the K/V of all of it but the answer's
        last token: only that token (with ``latent_start_ids``, if the model's method appends
        any) and the latent queries go through the decoder, over the cached K/V, and the vision
        encoder does not run. Anything else runs the model's own method."""
        if self._stock_generate_latents is None:
            raise FreqCacheError(
                f"{type(self.model).__name__} has no latent pass (InternVLA-N1's generate_latents): nothing to run"
            )
        session = self._session(self._current)
        if not self._continues_last_step(session, input_ids, pixel_values, image_grid_thw):
            return self._stock_generate_latents(self.model, input_ids, pixel_values, image_grid_thw)
        text_model = backend().text_model(self.model)
        queries = self.model.get_model().latent_queries
        n_cached = session.cached.length
        start = torch.tensor(self.latent_start_ids, dtype=session.sequence.dtype, device=session.sequence.device)
        ids = torch.cat([session.sequence[n_cached:], start])
        embeds = torch.cat([text_model.embed_tokens(ids)[None], queries.to(session.kv[0][0].dtype)], dim=1)
        n_new = embeds.shape[1]
        # Latent queries are text positions: M-RoPE continues one by one after the answer.
        positions = session.cached.extend(torch.zeros(n_new, dtype=ids.dtype, device=ids.device)).position_ids
        buffers = [
            (torch.cat([k, k.new_empty(*k.shape[:2], n_new, k.shape[3])], 2),
             torch.cat([v, v.new_empty(*v.shape[:2], n_new, v.shape[3])], 2))
            for k, v in session.kv
        ]  # fmt: skip
        rows = torch.arange(n_cached, n_cached + n_new, device=embeds.device)
        decoder = engine.Decoder(text_model, functools.partial(backend().rotary, self.model))
        hidden = engine.run_layers(decoder, embeds, positions[:, n_cached:], rows, buffers, return_hidden=True)
        return hidden[:, -queries.shape[1] :]

    def _continues_last_step(
        self, session: Session, input_ids: torch.Tensor, pixel_values: torch.Tensor, image_grid_thw: torch.Tensor
    ) -> bool:
        """Whether a latent pass's inputs are the session's last output and that prompt's images."""
        last = session.sequence
        if last is None or input_ids.dim() != 2 or input_ids.shape != (1, last.shape[0]):
            return False
        if not torch.equal(input_ids[0].to(last.device), last) or pixel_values is None or image_grid_thw is None:
            return False
        keys = [image_key(pixels, grid) for pixels, grid in image_slices(pixel_values, image_grid_thw)]
        return keys == [span.key for span in session.cached.images]

    def _bound_image_depth(self, session: Session, match: Match) -> tuple[Match, dict[int, StoredImage]]:
        """``match`` without the moved images whose depth would pass the store's ``max_depth``
        (they are recomputed, their miss ``depth bound``), and the store's entries of the moved
        images it holds: those of ``match.stored``, and those of the last prompt too (their keys
        are then rotated once from where they were computed, not once per step: in bf16, 98
        step-by-step moves drift 20 % of a key, one move 0.8 %)."""
        max_depth = self.config.max_depth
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

    def _bound_token_depth(
        self, session: Session, match: Match, plan: TokenPlan, ages: torch.Tensor
    ) -> tuple[TokenPlan, torch.Tensor]:
        """The plan without the current-frame reuses whose depth would pass ``max_depth``."""
        max_depth = self.config.max_depth
        if max_depth is None:
            return plan, ages
        span = match.current
        allowed = reuse_allowed(session.origin[span.start : span.end], max_depth).to(plan.source_index.device)
        keep = allowed[plan.source_index.clamp(min=0).flatten()].view(plan.reuse_mask.shape)
        if bool((plan.reuse_mask & ~keep).any()):
            stats = {**plan.stats, "too_deep": int((plan.reuse_mask & ~keep).sum())}
            plan = dataclasses.replace(plan, reuse_mask=plan.reuse_mask & keep, stats=stats)
        return plan, torch.where(plan.reuse_mask.to(ages.device), ages, 0)

    def _layout(self, request: _Request, keys: list[tuple]) -> tuple[PromptLayout, torch.Tensor]:
        """Token ids, M-RoPE positions (the model's own ``get_rope_index``) and image spans, and
        the rope deltas the stock decode needs."""
        config = self.model.config
        positions, rope_deltas = backend().rope_index(
            self.model, request.input_ids, request.image_grid_thw, request.attention_mask, request.mm_token_type_ids
        )
        merge = config.vision_config.spatial_merge_size
        grids = [(h // merge, w // merge) for _, h, w in request.image_grid_thw.tolist()]
        ids = request.input_ids[0]
        try:
            images = find_images(ids, config.image_token_id, grids, keys)
        except ValueError as error:
            raise FreqCacheError(str(error)) from error
        return PromptLayout(ids, positions[:, 0], images), rope_deltas

    def _current_frame(self, current: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """The last image as the model saw it, ``(3, H, W)`` in [0, 1], for the strategy."""
        vision = self.model.config.vision_config
        pixels, grid = current
        return frames_from_pixel_values(pixels, grid[None], vision, self._image_mean, self._image_std)[0]

    def _vision_features(self, session: Session, step: _Step) -> None:
        """Stage 5, vision: features of the images with a recomputed token (by image index), and
        which images went through the vision tower at this step.

        The vision tower sees each image alone, so a frame's features do not depend on the rest
        of the prompt: they are kept per session (up to ``max_vision_frames``, least recently
        used dropped) and computed once. An image whose tokens all reuse K/V needs none, unless
        the blend (``blend_share``) runs them through the first layer."""
        layout = step.layout
        needed = torch.zeros(layout.length, dtype=torch.bool, device=step.recompute.device)
        needed[step.recompute] = True
        if step.approximate is not None:  # the blend runs them through the first layer
            needed[step.approximate] = True
        checks = self.checks
        if checks is not None and checks.needs_features:  # the checks read the current view's
            needed[layout.images[-1].start : layout.images[-1].end] = True
        wanted = [k for k, span in enumerate(layout.images) if bool(needed[span.start : span.end].any())]
        session.vision.budget = self.config.max_vision_frames
        missing = [k for k in wanted if layout.images[k].key not in session.vision]
        computed: dict[int, torch.Tensor] = {}
        if missing:
            pixels = torch.cat([step.slices[k][0] for k in missing])
            grids = torch.stack([step.slices[k][1] for k in missing])
            features = backend().image_features(self.model, pixels, grids)
            computed = dict(zip(missing, features, strict=True))
        for k in wanted:  # a value just computed is used even if the budget is smaller than the prompt
            step.features[k] = computed[k] if k in missing else session.vision.get(layout.images[k].key)
        for k in wanted:
            session.vision.put(layout.images[k].key, step.features[k])
        step.computed = [k in missing for k in range(len(layout.images))]

    def _check(self, session: Session, step: _Step) -> None:
        """Stage 5b, checks: the strategy's model-aware checks take planned reuses of the current
        view away (:mod:`freqcache_hf.selection.checks`); then the current view's inputs behind
        its K/V (the cached ones' where reused, its features elsewhere) are kept for the next step."""
        checks = self.checks
        if checks is None or not checks.needs_features:
            return
        current, plan, base = step.features[len(step.layout.images) - 1], step.plan, session.base_inputs
        if plan is not None and plan.n_reused:
            if base is None:  # nothing to compare with (the checks came on after the base view)
                plan = feature_gate(plan, current, None, 1.0)
            elif checks.min_feature_cosine is not None:
                plan = feature_gate(plan, current, base, checks.min_feature_cosine)
            if checks.kv_recompute_share > 0 and plan.n_reused:
                plan = deviation_check(plan, self._kv_deviation(plan, current, base), checks.kv_recompute_share)
            if plan is not step.plan:
                step.plan, step.ages = plan, torch.where(plan.reuse_mask.to(step.ages.device), step.ages, 0)
                self._sources(session, step)
        reused = None if plan is None else plan.reuse_mask.flatten().to(current.device)[:, None]
        step.inputs = current if reused is None or not bool(reused.any()) else torch.where(
            reused, source_rows(plan, base).to(current.dtype), current)  # fmt: skip

    def _kv_deviation(self, plan: TokenPlan, current: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        """Per current-view token, its first-layer K/V deviation from its source's (0 where it
        reuses nothing); only the planned reuses go through layer 0's projections."""
        text_model = backend().text_model(self.model)
        rows = torch.nonzero(plan.reuse_mask.flatten()).flatten().to(current.device)
        deviation = torch.zeros(current.shape[0], device=current.device)
        new = engine.first_layer_kv(text_model, current[rows])
        cached = engine.first_layer_kv(text_model, source_rows(plan, base)[rows].to(current.dtype))
        deviation[rows] = kv_deviation(new, cached)
        return deviation

    def _low_margin(self, session: Session, step: _Step) -> bool | None:
        """Whether the margin check fires: the answer's margin (the smallest of its first
        ``margin_tokens``) below ``min_answer_margin``; None where it cannot: the check is off,
        or every visual K/V of the prompt is stock's own (none reused from another context, none
        in the exact prefix at a depth above 0, i.e. approximated at an earlier step)."""
        checks = self.checks
        if checks is None or checks.min_answer_margin is None or step.margin is None:
            return None
        approximate = step.layout.input_ids == self.model.config.image_token_id
        n_exact = step.match.n_exact
        if n_exact:
            approximate[:n_exact] &= session.depth[:n_exact].to(approximate.device) > 0
        approximate[step.computed_in_full.to(approximate.device)] = False
        if not bool(approximate.any()):
            return None
        return step.margin < checks.min_answer_margin

    def _prefill(self, session: Session, step: _Step) -> engine.KV:
        """Stage 6, prefill: K/V of the prompt positions 0 .. L-2, reused ones gathered from the
        last prompt and the frame store (keys re-rotated), the rest through the decoder layers."""
        text_model = backend().text_model(self.model)
        rotary = functools.partial(backend().rotary, self.model)
        layout, source = step.layout, step.source
        n_prefill = source.shape[0]
        inputs_embeds = text_model.embed_tokens(step.request.input_ids[:, :n_prefill])
        for k, image in step.features.items():
            span = layout.images[k]
            inputs_embeds[0, span.start : span.end] = image.to(inputs_embeds.dtype)
        positions = layout.position_ids[:, :n_prefill]
        if bool((source >= 0).any()):
            buffers = engine.gather_history(session.kv, session.cached.position_ids, positions, source, rotary)
        else:
            buffers = engine.empty_buffers(text_model, n_prefill, inputs_embeds)
        for k, entry in step.stored.items():
            span = layout.images[k]
            kv = entry.kv_on(inputs_embeds.device)
            engine.place_stored(buffers, span.start, kv, entry.positions, positions[:, span.start : span.end], rotary)
        decoder = engine.Decoder(text_model, rotary)
        if self._count_flops:  # torch's counter slows the prefill several times: only when asked
            from torch.utils.flop_counter import FlopCounterMode

            with FlopCounterMode(display=False) as counter:
                self._run_prefill(decoder, inputs_embeds, positions, step, buffers)
            self._prefill_flops = counter.get_total_flops()
        else:
            self._run_prefill(decoder, inputs_embeds, positions, step, buffers)
        return buffers

    def _run_prefill(
        self, decoder: engine.Decoder, embeds: torch.Tensor, positions: torch.Tensor, step: _Step, buffers: engine.KV
    ) -> None:
        """The recomputed positions through the decoder; with ``blend_share`` set, the reused
        positions after the exact prefix blended in (``step.blended``: those recomputed in full)."""
        if step.approximate is None:
            engine.partial_prefill(decoder, embeds, positions, step.recompute, buffers)
            return
        if not step.approximate.numel() or len(decoder.text_model.layers) < 2:  # one layer: a blend is full compute
            step.blended = step.approximate
            everything = torch.cat([step.recompute, step.approximate]).sort().values
            engine.partial_prefill(decoder, embeds, positions, everything, buffers)
            return
        blend = engine.blend_first_layer(decoder, embeds, positions, step.recompute, step.approximate, buffers)
        step.blended = engine.most_deviating(step.approximate, blend.deviation, self.config.blend_share)
        engine.blend_rest(decoder, blend, step.recompute, step.blended, buffers)

    def _decode(self, step: _Step, buffers: engine.KV, kwargs: dict[str, Any]) -> tuple[Any, Any]:
        """Stage 7, decode: the stock ``generate`` from the filled cache; it computes the last
        prompt token (its logits are the first answer token's) and decodes as usual."""
        cache = backend().make_cache(self.model, buffers)
        backend().set_rope_deltas(self.model, step.rope_deltas)
        input_ids = step.request.input_ids
        checks = self.checks
        first: list[torch.Tensor] = []
        if checks is not None and checks.min_answer_margin is not None:  # the margin check reads the first scores
            keep = _FirstScores(first, checks.margin_tokens)
            kwargs = {**kwargs, "logits_processor": _with_last(kwargs.get("logits_processor"), keep)}
        output = self._stock_generate(
            input_ids=input_ids, attention_mask=torch.ones_like(input_ids), **backend().generate_kwargs(cache), **kwargs
        )
        step.margin = min(answer_margin(scores) for scores in first) if first else None
        return output, cache

    def _remember(self, session: Session, step: _Step, cache: Any, output: Any) -> None:
        """Stage 8, bookkeeping: this step's K/V (the prompt and the answer tokens the decode fed
        back) kept for the next with each position's depth, and the images' K/V in the frame store."""
        layout, match = step.layout, step.match
        sequences = output if isinstance(output, torch.Tensor) else output.sequences
        kv = backend().cache_kv(cache)
        n_cached = kv[0][0].shape[2]
        depth, origin = _depths(session, match, step.source, step.stored, layout, n_cached)
        session.keep(KeptStep(
            cached=layout.extend(sequences[0, layout.length : n_cached]), kv=kv, sequence=sequences[0],
            prompt_length=layout.length, depth=depth, origin=origin, frame=step.frame, ages=step.ages,
            plan=step.plan, follow_up=match.follow_up, inputs=step.inputs, full_next=step.full_next,
        ))  # fmt: skip
        for index, span in enumerate(layout.images):
            moved = index in match.carried or index in match.stored or span.end <= match.n_exact
            if moved and session.store.get(span.key) is not None:
                continue  # the same K/V as the stored ones (now the most recently used)
            session.store.put(span.key, kv, slice(span.start, span.end), layout.position_ids, origin, span.grid)

    def _step_record(self, session: Session, step: _Step, clock: Clock) -> StepRecord:
        """The step's record: what was reused, from where, why the rest was not, and the time."""
        layout, match = step.layout, step.match
        images = _image_records(layout, match, step.plan, step.computed, session.depth)
        if step.approximate is not None:
            _count_blended(images, layout, step.approximate, step.blended)
        current = images[-1]
        return StepRecord(
            step=session.steps,
            session=session.name,
            strategy=self.strategy_name,
            n_tokens=layout.n_visual,
            n_reused=sum(record.n_reused for record in images),
            n_recomputed=int(step.computed_in_full.numel()),
            n_prefix_reused=match.n_exact,
            n_prompt=layout.length,
            full_recompute=match.restart,
            follow_up=match.follow_up,
            flushed=current.flushed,
            shift=current.shift,
            sim_freq=current.sim_freq,
            entropy=current.entropy,
            alpha=current.alpha,
            n_candidates=current.n_candidates,
            images=images,
            store_images=len(session.store),
            store_bytes=session.store.nbytes,
            latency_ms=clock.total(),
            prefill_flops=self._prefill_flops,
            answer_margin=step.margin,
        )


@dataclass
class _Step:
    """One ``generate`` call's state, filled stage by stage (``_read`` makes it; ``_match``,
    ``_plan`` and ``_vision_features`` fill their fields; the later stages read them)."""

    request: _Request
    slices: list[tuple[torch.Tensor, torch.Tensor]]  # each image's pixel rows and (t, h, w) grid
    layout: PromptLayout
    rope_deltas: torch.Tensor
    frame: torch.Tensor  # the current frame as the model saw it
    match: Match | None = None
    stored: dict[int, StoredImage] = field(default_factory=dict)  # moved images' K/V from the store
    plan: TokenPlan | None = None  # the strategy's plan of the current frame
    ages: torch.Tensor | None = None  # reuse age of each current-frame token
    source: torch.Tensor | None = None  # each prefill position's source in the cache, -1: recompute
    recompute: torch.Tensor | None = None  # the prefill positions that go through the decoder
    features: dict[int, torch.Tensor] = field(default_factory=dict)  # vision features by image index
    computed: list[bool] = field(default_factory=list)  # images that went through the vision tower
    inputs: torch.Tensor | None = None  # the current view's inputs behind its K/V (with the checks on)
    approximate: torch.Tensor | None = None  # reused positions after the exact prefix (with the blend on)
    blended: torch.Tensor | None = None  # those of them the blend recomputed in full
    margin: float | None = None  # the answer's logit margin (with the margin check on: see _low_margin)
    full_next: bool = False  # the margin check asks the next step to run in full

    @property
    def computed_in_full(self) -> torch.Tensor:
        """The prefill positions that went through every decoder layer: the recomputed ones and
        those the blend recomputed in full."""
        return self.recompute if self.blended is None else torch.cat([self.recompute, self.blended])


@dataclass
class _Request:
    """The prompt part of a ``generate`` call, taken out of its keyword arguments and checked."""

    input_ids: torch.Tensor
    pixel_values: torch.Tensor | None
    image_grid_thw: torch.Tensor | None
    attention_mask: torch.Tensor | None
    mm_token_type_ids: torch.Tensor | None

    @classmethod
    def pop_from(cls, inputs: torch.Tensor | None, kwargs: dict[str, Any], image_token_id: int) -> _Request:
        for name in ("past_key_values", "cache"):  # InternNav passes past_key_values=None
            if kwargs.get(name) is None:
                kwargs.pop(name, None)
        for unsupported in ("inputs_embeds", "pixel_values_videos", "cache", "past_key_values"):
            if kwargs.get(unsupported) is not None:
                raise FreqCacheError(f"FreqCache does not support passing {unsupported} to generate")
        request = cls(
            input_ids=kwargs.pop("input_ids", inputs),
            pixel_values=kwargs.pop("pixel_values", None),
            image_grid_thw=kwargs.pop("image_grid_thw", None),
            attention_mask=kwargs.pop("attention_mask", None),
            mm_token_type_ids=kwargs.pop("mm_token_type_ids", None),
        )
        request.check(image_token_id)
        return request

    def check(self, image_token_id: int) -> None:
        if self.input_ids is None:
            raise FreqCacheError("FreqCache needs input_ids")
        if self.input_ids.shape[0] != 1:
            raise FreqCacheError(f"FreqCache supports batch size 1 per generate call, got {self.input_ids.shape[0]}")
        if self.attention_mask is not None and not bool(self.attention_mask.all()):
            raise FreqCacheError("FreqCache does not support padded prompts (attention_mask with zeros)")
        if self.pixel_values is not None and self.image_grid_thw is None:
            raise FreqCacheError("pixel_values were given without image_grid_thw")
        if self.pixel_values is not None and int(self.input_ids[0, -1]) == image_token_id:
            raise FreqCacheError("the prompt must end with text (use add_generation_prompt=True)")

    def model_inputs(self) -> dict[str, Any]:
        """The prompt part, for the stock ``generate``, without the ones not given."""
        inputs = {
            "input_ids": self.input_ids, "attention_mask": self.attention_mask, "pixel_values": self.pixel_values,
            "image_grid_thw": self.image_grid_thw, "mm_token_type_ids": self.mm_token_type_ids,
        }  # fmt: skip
        return {name: value for name, value in inputs.items() if value is not None}


SUPPORTED_MODES = ("greedy_search", "sample")  # GenerationMode values: one sequence on one cache


def check_generation(model: Qwen2_5_VLForConditionalGeneration, kwargs: dict[str, Any], prompt_length: int) -> None:
    """Refuse, in one line, what the reusing ``generate`` cannot do: decoding modes that expand
    or fork the cache (beam search, several sequences, assisted, contrastive or DoLa decoding), a
    cache implementation of Transformers' own, and answers longer than the model's positions.
    The effective settings are the stock method's: ``generation_config`` (or the model's) updated
    by the keyword arguments."""
    import copy

    config = copy.deepcopy(kwargs.get("generation_config") or model.generation_config)
    config.update(**{name: value for name, value in kwargs.items() if hasattr(config, name)})
    stock = "load the model with cache_strategy='none' or call model.freqcache.stock_generate(...)"
    if kwargs.get("assistant_model") is not None or getattr(config, "prompt_lookup_num_tokens", None):
        raise FreqCacheError(f"FreqCache does not support assisted decoding; {stock}")
    mode = getattr(config.get_generation_mode(), "value", None)
    if mode not in SUPPORTED_MODES:
        raise FreqCacheError(
            f"FreqCache supports greedy and sampled decoding, not {mode} (num_beams={config.num_beams}); {stock}"
        )
    if (config.num_return_sequences or 1) > 1:
        raise FreqCacheError(
            f"FreqCache returns one sequence per call, not num_return_sequences={config.num_return_sequences}; {stock}"
        )
    if getattr(config, "cache_implementation", None) is not None:
        raise FreqCacheError(
            f"FreqCache brings its own cache; cache_implementation={config.cache_implementation!r} was given"
        )
    positions = model.config.get_text_config().max_position_embeddings
    if config.max_new_tokens is not None:
        new_tokens = config.max_new_tokens
    else:  # a total length (Transformers' max_length), or neither given
        new_tokens = max(0, (config.max_length or prompt_length) - prompt_length)
    if prompt_length + new_tokens > positions:
        raise FreqCacheError(
            f"a {prompt_length}-token prompt and {new_tokens} new tokens pass the model's {positions} positions "
            "(max_position_embeddings)"
        )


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
        """One step's outcome of ``_low_margin`` (None: the check could not fire)."""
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


class _FirstScores:
    """A logits processor that keeps the first ``n`` scores it is given (the first answer
    tokens', after the processors before it) and changes nothing."""

    def __init__(self, into: list[torch.Tensor], n: int) -> None:
        self.into, self.n = into, n

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        if len(self.into) < self.n:
            self.into.append(scores.detach().clone())
        return scores


def _with_last(given: Any, processor: Any) -> Any:
    """The call's logits processors (a copy) with ``processor`` last."""
    from transformers import LogitsProcessorList

    return LogitsProcessorList([*(given or []), processor])


def _moved_from_the_cache(match: Match, stored: dict[int, StoredImage]) -> Match:
    """``match`` without the moved images whose K/V come from the frame store."""
    return dataclasses.replace(match, carried={k: v for k, v in match.carried.items() if k not in stored})


def _depths(
    session: Session,
    match: Match,
    source: torch.Tensor,
    stored: dict[int, StoredImage],
    layout: PromptLayout,
    n_cached: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth and origin depth ``(n_cached,)`` of this step's cached positions (see
    :mod:`freqcache_hf.kv.depth`): the exact prefix keeps its own, moved K/V are one deeper than
    their origin, computed positions (the last prompt token and the answer too) take the deepest
    before them."""
    device = source.device
    depth = torch.zeros(n_cached, dtype=torch.long, device=device)
    origin = torch.zeros_like(depth)
    computed = torch.ones(n_cached, dtype=torch.bool, device=device)
    n_exact = match.n_exact
    if n_exact:
        depth[:n_exact], origin[:n_exact] = session.depth[:n_exact], session.origin[:n_exact]
        computed[:n_exact] = False
    moved = n_exact + torch.nonzero(source[n_exact:] >= 0).flatten()
    if moved.numel():
        origin[moved] = session.origin[source[moved]]
        depth[moved], computed[moved] = origin[moved] + 1, False
    for k, entry in stored.items():
        span = layout.images[k]
        origin[span.start : span.end] = entry.origin_depth.to(device)
        depth[span.start : span.end], computed[span.start : span.end] = origin[span.start : span.end] + 1, False
    fill_computed(depth, origin, computed)
    return depth, origin


def _image_records(
    layout: PromptLayout, match: Match, plan: TokenPlan | None, computed: list[bool], depth: torch.Tensor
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
        elif role == "current" and plan is not None:
            record = _strategy_record(plan, span.length)
        else:
            record = ImageRecord(n_tokens=span.length, n_reused=0, flushed=False)
            record.recomputed = {match.restart or match.misses.get(index, FOLLOW_UP): span.length}
        record.role = role
        record.depth = int(depth[span.start : span.end].max())
        record.vision_cached = not computed[index]
        records.append(record)
    return records


def _count_blended(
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


def _strategy_record(plan: TokenPlan, n_tokens: int) -> ImageRecord:
    record = ImageRecord(n_tokens=n_tokens, n_reused=plan.n_reused, flushed=plan.flushed, source="strategy")
    bounded = {AGE_BOUND: int(plan.stats.get("aged_out", 0)), DEPTH_BOUND: int(plan.stats.get("too_deep", 0)),
               **{reason: int(plan.stats.get(reason, 0)) for reason in (FEATURE_CHANGED, KV_DEVIATION)}}  # fmt: skip
    by_strategy = n_tokens - plan.n_reused - sum(bounded.values())
    counts = {FLUSHED if plan.flushed else BY_STRATEGY: by_strategy, **bounded}
    record.recomputed = {reason: count for reason, count in counts.items() if count}
    details = plan.details
    if details is not None:
        record.shift = (int(details.shift[0]), int(details.shift[1]))
        record.sim_freq = float(details.sim_freq)
        record.entropy = float(details.entropy)
        record.alpha = float(details.alpha)
        record.n_candidates = int(details.n_candidates)
    return record
