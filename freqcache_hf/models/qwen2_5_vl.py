"""FreqCache on Qwen2.5-VL: the controller that makes a plain per-step ``generate()`` reuse K/V.

``attach`` gives a loaded model a ``model.freqcache`` controller and replaces the instance's
``generate``; ``model.freqcache.detach()`` (or leaving an ``attached(model)`` block) restores
it. The controller keeps the sessions and the settings; each ``generate`` is the step pipeline of
:mod:`freqcache_hf.step`, which :meth:`FreqCacheController.generate` reads as: request, plan,
compute, verify (and the fallback plan's compute), commit, record.

A model class with InternVLA-N1's latent pass (``generate_latents``, ``get_n_query()``,
``get_model().latent_queries``) also gets a ``generate_latents`` that computes only the latent
queries (and the answer's last token) on top of the session's cached K/V, when given the last
step's output ids and images; anything else runs the stock method.
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import sys
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import torch
from transformers import Qwen2_5_VLForConditionalGeneration

from freqcache_hf.config import Settings
from freqcache_hf.errors import FreqCacheError, FreqCacheWarning, check_session_known
from freqcache_hf.kv.config import CacheConfig
from freqcache_hf.kv.lru import Lru
from freqcache_hf.kv.rope import check_rotary_is_a_rotation
from freqcache_hf.kv.store import FrameStore
from freqcache_hf.models.adapter import ModelAdapter
from freqcache_hf.models.backends import backend
from freqcache_hf.models.settings import CacheSettings
from freqcache_hf.names import DEFAULT_SESSION
from freqcache_hf.pixels import normalisation
from freqcache_hf.random_weights import RANDOM_WEIGHTS_NOTE, has_random_weights
from freqcache_hf.selection import ReuseStrategy, TokenPlan
from freqcache_hf.selection.checks import CheckSettings
from freqcache_hf.session import Session, StepRecord
from freqcache_hf.step.commit import commit
from freqcache_hf.step.compute import Call, compute
from freqcache_hf.step.latents import continues_last_step, latent_pass
from freqcache_hf.step.planner import Planner
from freqcache_hf.step.record import step_record
from freqcache_hf.step.request import Request, check_generation, check_streamer, generation_settings, why_undrafted
from freqcache_hf.step.verify import MarginTally, margin_verdict
from freqcache_hf.timing import Clock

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
    return FreqCacheController(model, settings, ModelAdapter.of(model, normalisation(checkpoint)))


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
    """``model.freqcache``: sessions, settings and the reusing ``generate``.

    Sessions are implicit (one called ``"default"``) or explicit: ``with model.freqcache.session(
    "robot-1"): model.generate(...)`` keeps each robot's history apart. Not thread-safe: one
    ``generate`` at a time per model.
    """

    def __init__(self, model: Qwen2_5_VLForConditionalGeneration, settings: Settings, adapter: ModelAdapter) -> None:
        self.model = model
        self._settings = settings
        self._adapter = adapter
        self.sessions: dict[str, Session] = {}
        self._current = DEFAULT_SESSION
        self._names: set[str] = set()  # every session that has run, for reset
        self._replaced: dict[str, Any] = {}  # what attach replaced on the model, for detach
        self._count_flops = False  # see counting_flops
        self._margin_tally = MarginTally(settings.name)
        self._undrafted_said: set[str] = set()  # why calls decoded without drafts, each said once
        self._stock_generate_latents = getattr(type(model), "generate_latents", None)
        # Token ids the latent pass puts between the answer and the latent queries (InternNav's
        # trajectory-start token in its 2025-08/09 releases); read from the model's code.
        self.latent_start_ids = latent_start_ids(model) if has_latent_pass(model) else []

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
            self._count_flops = False

    # --- settings -------------------------------------------------------------------------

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
        """A new config reaches every session's store and vision cache; a smaller budget evicts at
        once. Entries already stored stay where they are."""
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
            self.sessions[name] = Session(name, store=FrameStore(self.config),
                                          vision=Lru(self.config.max_vision_frames))  # fmt: skip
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

    def close(self, name: str) -> None:
        """Drop session ``name`` and everything it holds, its name too (a robot that left: a server
        that closes every session it opens keeps nothing of them). A later step under the name
        starts a new session; closing a name that holds nothing is a no-op."""
        self.sessions.pop(name, None)
        self._names.discard(name)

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
        return self._adapter.stock_generate(*args, **kwargs)

    @torch.no_grad()
    def generate(self, inputs: torch.Tensor | None = None, **kwargs: Any) -> Any:
        """``generate`` with K/V reuse across calls of the current session. Same arguments and
        outputs as the stock method; batch size 1, images only (no video)."""
        adapter, settings, session = self._adapter, self._settings, self._session(self._current)
        request = Request.pop_from(inputs, kwargs, adapter.image_token_id)
        if request.pixel_values is None or kwargs.get("use_cache") is False:
            # Nothing to reuse: a text-only prompt, or caching switched off. The session's history
            # stays for the next image step; its record says this call planned nothing.
            session.last_step = session.last_plan = None
            return adapter.stock_generate(**request.model_inputs(), **kwargs)
        generation = generation_settings(self.model, kwargs)
        check_generation(self.model, generation, kwargs, request.input_ids.shape[1])
        check_streamer(kwargs, settings.checks)
        call = Call(kwargs, Clock(request.input_ids.device), self._count_flops, self._undrafted(generation))
        planner = Planner(adapter, settings)
        with call.clock.section("analysis"):  # everything FreqCache adds before the model runs
            plan = planner.plan(session, planner.read(request))
        computed = compute(adapter, session, plan, settings, call)
        fired = margin_verdict(session, computed, settings.checks)
        self._margin_tally.count(fired)
        action = settings.checks.margin_action if fired else None
        if action == "now":  # the step again from stock's own K/V only: full compute's answer
            fallback = planner.fallback(session, computed.plan)
            call = dataclasses.replace(call, tried=computed.answer)
            computed = compute(adapter, session, fallback, settings, call).after(computed)
        commit(adapter, session, computed, full_next=action == "next")
        session.record(step_record(session, settings.name, computed, call.clock.total()))
        return computed.decoded.output

    def _undrafted(self, generation: Any) -> str | None:
        """Why a call with effective settings ``generation`` decodes without drafts (None: it may
        draft); said once per reason."""
        why = why_undrafted(generation)
        if why is not None and self.config.draft_tokens and why not in self._undrafted_said:
            self._undrafted_said.add(why)
            warnings.warn(
                f"calls with {why} decode without drafts (draft_tokens={self.config.draft_tokens} applies to "
                "greedy calls without per-token hidden states or attentions)",
                FreqCacheWarning,
                stacklevel=3,
            )
        return why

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
        encoder does not run (:mod:`freqcache_hf.step.latents`). Anything else runs the model's
        own method."""
        if self._stock_generate_latents is None:
            raise FreqCacheError(
                f"{type(self.model).__name__} has no latent pass (InternVLA-N1's generate_latents): nothing to run"
            )
        session = self._session(self._current)
        if not continues_last_step(session, input_ids, pixel_values, image_grid_thw):
            return self._stock_generate_latents(self.model, input_ids, pixel_values, image_grid_thw)
        return latent_pass(self._adapter, session, self.model.get_model().latent_queries, self.latent_start_ids)
