"""FreqCache on Qwen2.5-VL: the controller that makes a plain per-step ``generate()`` reuse K/V.

``attach`` gives a loaded model a ``model.freqcache`` controller and replaces the instance's
``generate``. Each call then:

1. runs the vision tower on the prompt's images it has not seen before in this session (each
   frame's features are kept), and recovers the current frame as the model saw it from
   ``pixel_values`` (for the analysis);
2. plans every prompt position: the text before the first image is reused exactly as far as it
   is unchanged; a history frame that was in the last prompt takes its K/V from there; the
   current frame (the last image) follows the strategy against the last current frame;
   everything else (text after the first image included) is recomputed;
3. fills the K/V of prompt positions 0 .. L-2 with the engine (``freqcache_hf.kv``): reused
   positions gathered and re-rotated, recomputed ones through the decoder layers;
4. hands that cache to the stock ``generate``, which computes the last prompt token and decodes
   as usual; the prompt part of the resulting cache becomes the session's history.

A session's first step, a change of the text outside the images (another instruction) and a
change of the current frame's size recompute everything.
"""

from __future__ import annotations

import contextlib
import functools
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from transformers import DynamicCache, Qwen2_5_VLForConditionalGeneration

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.frequency import FrequencyConfig
from freqcache_hf.kv import engine
from freqcache_hf.kv.layout import PromptLayout, find_images
from freqcache_hf.kv.rope import check_rotary_is_a_rotation
from freqcache_hf.selection import ReuseStrategy, TokenPlan, make_strategy
from freqcache_hf.session import ImageRecord, Session, StepRecord

# Qwen2-VL's image processor normalises with OpenAI CLIP's statistics unless configured otherwise.
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
DEFAULT_SESSION = "default"


def attach(
    model: Qwen2_5_VLForConditionalGeneration,
    strategy_name: str,
    config: FrequencyConfig | dict | None = None,
    checkpoint: str | Path | None = None,
) -> FreqCacheController:
    """Give ``model`` a FreqCache controller (``model.freqcache``) and a reusing ``generate``."""
    controller = make_controller(model, strategy_name, config, checkpoint)
    model.freqcache = controller
    model.generate = controller.generate
    return controller


def make_controller(
    model: Qwen2_5_VLForConditionalGeneration,
    strategy_name: str,
    config: FrequencyConfig | dict | None = None,
    checkpoint: str | Path | None = None,
) -> FreqCacheController:
    """A controller for ``model`` without patching it: several can share one model (each with
    its own sessions), as ``freqcache bench`` does to compare strategies on the same weights."""
    if not isinstance(model, Qwen2_5_VLForConditionalGeneration):
        raise FreqCacheError(f"FreqCache needs a Qwen2.5-VL model; got {type(model).__name__}")
    check_attention_implementation(model.config._attn_implementation)
    try:
        check_rotary_is_a_rotation(model.model.language_model.rotary_emb)
        strategy = make_strategy(strategy_name, config)
    except ValueError as error:
        raise FreqCacheError(str(error)) from error
    mean, std = _normalisation(checkpoint)
    return FreqCacheController(model, strategy_name, strategy, mean, std)


def check_attention_implementation(name: str) -> None:
    """Reused tokens need an explicit attention mask, which only some implementations take."""
    if name not in engine.SUPPORTED_ATTENTION:
        raise FreqCacheError(
            f"attn_implementation={name!r} is not supported by FreqCache (reused tokens need an explicit "
            f"attention mask); use one of: {', '.join(engine.SUPPORTED_ATTENTION)}"
        )


def _normalisation(checkpoint: str | Path | None) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """image_mean / image_std of the checkpoint's image processor (``processor_config.json`` in
    Transformers 5, ``preprocessor_config.json`` before), CLIP's when neither is there."""
    if checkpoint is not None:
        for name, section in (("processor_config.json", "image_processor"), ("preprocessor_config.json", None)):
            path = Path(checkpoint) / name
            if path.is_file():
                values = json.loads(path.read_text())
                values = values.get(section, {}) if section else values
                if "image_mean" in values:
                    return tuple(values["image_mean"]), tuple(values.get("image_std", CLIP_STD))
    return CLIP_MEAN, CLIP_STD


def frames_from_pixel_values(
    pixel_values: torch.Tensor,
    image_grid_thw: torch.Tensor,
    patch_size: int,
    merge_size: int,
    temporal_patch_size: int,
    mean: tuple[float, ...],
    std: tuple[float, ...],
) -> list[torch.Tensor]:
    """Undo the Qwen2-VL image processor: each image as ``(3, H, W)`` in [0, 1], as resized.

    The processor cuts the normalised image into patches and orders them as
    (t, h/m, w/m, m, m, channel, temporal, p, p); this inverts that permutation.
    """
    frames = []
    offset = 0
    mean_t = torch.tensor(mean, device=pixel_values.device).view(3, 1, 1)
    std_t = torch.tensor(std, device=pixel_values.device).view(3, 1, 1)
    for t, h, w in image_grid_thw.tolist():
        count = t * h * w
        patches = pixel_values[offset : offset + count]
        offset += count
        patches = patches.reshape(
            t, h // merge_size, w // merge_size, merge_size, merge_size, 3, temporal_patch_size, patch_size, patch_size
        )
        # The first temporal copy of the first frame only: a still image repeats it.
        patches = patches[0, :, :, :, :, :, 0].float()
        image = patches.permute(4, 0, 2, 5, 1, 3, 6).reshape(3, h * patch_size, w * patch_size)
        frames.append(torch.addcmul(mean_t, image, std_t).clamp_(0.0, 1.0))
    return frames


class _Clock:
    """Wall-clock sections in ms, synchronising CUDA so that GPU work lands in its section."""

    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"
        self.ms: dict[str, float] = {"analysis": 0.0, "vision": 0.0, "prefill": 0.0, "decode": 0.0}
        self.start = self._now()

    def _now(self) -> float:
        if self.cuda:
            torch.cuda.synchronize()
        return time.perf_counter()

    @contextlib.contextmanager
    def section(self, name: str) -> Iterator[None]:
        begin = self._now()
        try:
            yield
        finally:
            self.ms[name] += (self._now() - begin) * 1e3

    def total(self) -> dict[str, float]:
        return {**self.ms, "total": (self._now() - self.start) * 1e3}


class FreqCacheController:
    """``model.freqcache``: sessions, statistics and the reusing ``generate``.

    Sessions are implicit (one called ``"default"``) or explicit: ``with model.freqcache.session(
    "robot-1"): model.generate(...)`` keeps each robot's history apart. Not thread-safe: one
    ``generate`` at a time per model.
    """

    def __init__(
        self,
        model: Qwen2_5_VLForConditionalGeneration,
        strategy_name: str,
        strategy: ReuseStrategy,
        image_mean: tuple[float, ...],
        image_std: tuple[float, ...],
    ) -> None:
        self.model = model
        self.strategy_name = strategy_name
        self.strategy = strategy
        self.image_mean, self.image_std = image_mean, image_std
        self.sessions: dict[str, Session] = {}
        self._current = DEFAULT_SESSION
        self._stock_generate = type(model).generate.__get__(model)
        # Move history frames' K/V to their new position (off: only the current frame is reused).
        self.reuse_history = True
        # Vision features kept per session (a 7B model's 196-token frame is about 1.4 MB in bf16).
        self.max_vision_frames = 256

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
            self.sessions[name] = Session(name)
        return self.sessions[name]

    def reset(self, name: str | None = None) -> None:
        """Forget the history of session ``name``, or of every session."""
        if name is None:
            self.sessions.clear()
        elif name in self.sessions:
            self.sessions[name].reset()

    @property
    def last_step(self) -> StepRecord | None:
        """The record of the current session's latest step."""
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
        input_ids = kwargs.pop("input_ids", inputs)
        pixel_values = kwargs.pop("pixel_values", None)
        image_grid_thw = kwargs.pop("image_grid_thw", None)
        attention_mask = kwargs.pop("attention_mask", None)
        mm_token_type_ids = kwargs.pop("mm_token_type_ids", None)
        for unsupported in ("inputs_embeds", "pixel_values_videos", "cache", "past_key_values"):
            if kwargs.get(unsupported) is not None:
                raise FreqCacheError(f"FreqCache does not support passing {unsupported} to generate")
        if input_ids is None:
            raise FreqCacheError("FreqCache needs input_ids")
        if input_ids.shape[0] != 1:
            raise FreqCacheError(f"FreqCache supports batch size 1 per generate call, got {input_ids.shape[0]}")
        if attention_mask is not None and not bool(attention_mask.all()):
            raise FreqCacheError("FreqCache does not support padded prompts (attention_mask with zeros)")
        if pixel_values is None or kwargs.get("use_cache") is False:
            # Nothing to reuse: a text-only prompt, or caching switched off.
            return self._stock_generate(
                input_ids=input_ids, attention_mask=attention_mask, pixel_values=pixel_values,
                image_grid_thw=image_grid_thw, mm_token_type_ids=mm_token_type_ids, **kwargs,
            )  # fmt: skip
        if image_grid_thw is None:
            raise FreqCacheError("pixel_values were given without image_grid_thw")

        session = self._session(self._current)
        clock = _Clock(input_ids.device)
        qwen = self.model.model
        config = self.model.config
        vision = config.vision_config
        text_model = qwen.language_model
        ids = input_ids[0]
        if int(ids[-1]) == config.image_token_id:
            raise FreqCacheError("the prompt must end with text (use add_generation_prompt=True)")

        slices = _image_slices(pixel_values, image_grid_thw)
        keys = [image_key(pixels, grid) for pixels, grid in slices]
        with clock.section("vision"):
            image_embeds, vision_cached = self._vision_features(session, slices, keys)
        with clock.section("analysis"):
            current_pixels, current_grid = slices[-1]
            current_frame = frames_from_pixel_values(
                current_pixels, current_grid[None], vision.patch_size, vision.spatial_merge_size,
                vision.temporal_patch_size, self.image_mean, self.image_std,
            )[0]  # fmt: skip

        if mm_token_type_ids is None:
            mm_token_type_ids = (input_ids == config.image_token_id).to(torch.int32)
        positions, rope_deltas = qwen.get_rope_index(
            input_ids, mm_token_type_ids, image_grid_thw=image_grid_thw, attention_mask=attention_mask
        )
        merge = vision.spatial_merge_size
        grids = [(h // merge, w // merge) for _, h, w in image_grid_thw.tolist()]
        try:
            layout = PromptLayout(ids, positions[:, 0], find_images(ids, config.image_token_id, grids))
        except ValueError as error:
            raise FreqCacheError(str(error)) from error
        vision_markers = torch.tensor(
            [config.image_token_id, config.vision_start_token_id, config.vision_end_token_id], device=ids.device
        )
        text_signature = ids[~torch.isin(ids, vision_markers)]

        length = layout.length
        n_prefill = length - 1  # the last prompt token goes with the decode
        full_recompute = None
        if session.kv is None:
            full_recompute = "first step"
        elif not torch.equal(text_signature, session.text_signature) or (
            layout.images[-1].grid != session.layout.images[-1].grid
        ):
            full_recompute = "layout changed"  # another instruction, or another current-frame size
        if full_recompute is None:
            with clock.section("analysis"):
                source, image_records, plan, n_prefix = self._plan_positions(
                    session, layout, keys, current_frame, n_prefill
                )
        else:
            source = torch.full((n_prefill,), -1, dtype=torch.long, device=ids.device)
            image_records = [
                ImageRecord(n_tokens=span.length, n_reused=0, flushed=False, role="history") for span in layout.images
            ]
            image_records[-1].role = "current"
            plan, n_prefix = None, 0
        for record, cached in zip(image_records, vision_cached, strict=True):
            record.vision_cached = cached

        with clock.section("prefill"):
            inputs_embeds = text_model.embed_tokens(input_ids[:, :n_prefill])
            image_mask = ids[:n_prefill] == config.image_token_id
            inputs_embeds[0, image_mask] = image_embeds.to(inputs_embeds.dtype)
            prefill_positions = positions[:, 0, :n_prefill]
            if full_recompute is None:
                buffers = engine.gather_history(
                    session.kv, session.layout.position_ids, prefill_positions, source, text_model.rotary_emb
                )
            else:
                buffers = engine.empty_buffers(text_model, n_prefill, inputs_embeds)
            recompute = torch.nonzero(source < 0).flatten()
            engine.partial_prefill(
                text_model, inputs_embeds, prefill_positions, recompute, buffers, config._attn_implementation
            )

        with clock.section("decode"):
            cache = DynamicCache(ddp_cache_data=buffers, config=config)
            qwen.rope_deltas = rope_deltas
            output = self._stock_generate(
                input_ids=input_ids, attention_mask=torch.ones_like(input_ids), cache=cache, **kwargs
            )

        session.kv = [(layer.keys[:, :, :length], layer.values[:, :, :length]) for layer in cache.layers]
        session.layout = layout
        session.image_keys = keys
        session.current_frame = current_frame
        session.text_signature = text_signature
        session.last_plan = plan
        current = image_records[-1]
        session.last_step = StepRecord(
            step=session.steps,
            session=session.name,
            strategy=self.strategy_name,
            n_tokens=layout.n_visual,
            n_reused=sum(record.n_reused for record in image_records),
            n_recomputed=int(recompute.numel()),
            n_prefix_reused=n_prefix,
            n_prompt=length,
            full_recompute=full_recompute,
            flushed=current.flushed,
            shift=current.shift,
            sim_freq=current.sim_freq,
            entropy=current.entropy,
            alpha=current.alpha,
            n_candidates=current.n_candidates,
            images=image_records,
            latency_ms=clock.total(),
        )
        session.steps += 1
        return output

    def _vision_features(
        self, session: Session, slices: list[tuple[torch.Tensor, torch.Tensor]], keys: list[tuple]
    ) -> tuple[torch.Tensor, list[bool]]:
        """Vision features of every image, in prompt order, and which came from the cache.

        The vision tower sees each image alone, so a frame's features do not depend on the rest
        of the prompt: every frame's features are kept (up to ``max_vision_frames``, least
        recently used dropped) and computed once, so a frame shown again as history costs no
        vision work."""
        missing = [k for k, key in enumerate(keys) if key not in session.vision]
        computed: dict[int, torch.Tensor] = {}
        if missing:
            pixels = torch.cat([slices[k][0] for k in missing])
            grids = torch.stack([slices[k][1] for k in missing])
            features = self.model.model.get_image_features(pixels, grids).pooler_output
            computed = dict(zip(missing, features, strict=True))
        parts = []
        for k, key in enumerate(keys):
            if k in computed:
                part = computed[k]
                session.vision[key] = part
            else:
                part = session.vision[key]
                session.vision.move_to_end(key)
            parts.append(part)
        while len(session.vision) > self.max_vision_frames:
            session.vision.popitem(last=False)
        return torch.cat(parts), [k not in computed for k in range(len(keys))]

    def _plan_positions(
        self,
        session: Session,
        layout: PromptLayout,
        keys: list[tuple],
        current_frame: torch.Tensor,
        n_prefill: int,
    ) -> tuple[torch.Tensor, list[ImageRecord], TokenPlan | None, int]:
        """For each prefill position, its source in the last prompt (-1: recompute).

        - Text before the first image: reused exactly as far as it equals the last prompt's.
        - A history frame that was in the last prompt (any slot, the current one included):
          every token takes its K/V from there, moved to the new position by re-rotation.
        - The current frame (the last image): as the strategy decides against the last prompt's
          current frame.
        - Everything else, text after the first image included: recomputed.

        Returns the sources, one record per image, the current frame's plan, and the length of
        the exactly reused prefix.
        """
        device = layout.input_ids.device
        previous = session.layout
        source = torch.full((n_prefill,), -1, dtype=torch.long, device=device)
        limit = min(layout.prefix_length, previous.prefix_length)
        same = layout.input_ids[:limit] == previous.input_ids[:limit].to(device)
        n_prefix = int(same.long().cumprod(0).sum())
        source[:n_prefix] = torch.arange(n_prefix, device=device)

        previous_span = dict(zip(session.image_keys, previous.images, strict=True))
        records: list[ImageRecord] = []
        for span, key in zip(layout.images[:-1], keys[:-1], strict=True):
            earlier = previous_span.get(key) if self.reuse_history else None
            if earlier is None:
                records.append(ImageRecord(n_tokens=span.length, n_reused=0, flushed=False, role="history"))
                continue
            source[span.start : span.end] = torch.arange(earlier.start, earlier.end, device=device)
            records.append(ImageRecord(n_tokens=span.length, n_reused=span.length, flushed=False, role="history",
                                       source="last prompt"))  # fmt: skip

        span, earlier = layout.images[-1], previous.images[-1]
        plan = self.strategy.plan(session.current_frame, current_frame)
        reused = torch.nonzero(plan.reuse_mask.flatten()).flatten().to(device)
        source[span.start + reused] = earlier.start + plan.source_index.flatten().to(device)[reused]
        record = _image_record(plan, span.length)
        record.source = "strategy"
        records.append(record)
        return source, records, plan, n_prefix


def _image_slices(pixel_values: torch.Tensor, image_grid_thw: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Each image's rows of ``pixel_values`` with its (t, h, w) patch grid."""
    counts = image_grid_thw.prod(-1).tolist()
    return list(zip(torch.split(pixel_values, counts), image_grid_thw, strict=True))


def image_key(pixels: torch.Tensor, grid: torch.Tensor) -> tuple:
    """Identity of an image from its processed pixels: its grid and two float64 projections of
    the pixels (a sum and a fixed pseudo-random +-1 weighting). Different frames collide with
    negligible probability; the same frame gives the same key wherever it sits in a prompt."""
    flat = pixels.reshape(-1).double()
    signs = _signs(flat.numel(), str(flat.device))
    return (*grid.tolist(), round(float(flat.sum()), 6), round(float(flat @ signs), 6))


@functools.lru_cache(maxsize=8)
def _signs(length: int, device: str) -> torch.Tensor:
    generator = torch.Generator().manual_seed(20251213)
    return (torch.randint(0, 2, (length,), generator=generator).double() * 2 - 1).to(device)


def _image_record(plan: TokenPlan, n_tokens: int) -> ImageRecord:
    record = ImageRecord(n_tokens=n_tokens, n_reused=plan.n_reused, flushed=plan.flushed)
    details = plan.details
    if details is not None:
        record.shift = (int(details.shift[0]), int(details.shift[1]))
        record.sim_freq = float(details.sim_freq)
        record.entropy = float(details.entropy)
        record.alpha = float(details.alpha)
        record.n_candidates = int(details.n_candidates)
    return record
