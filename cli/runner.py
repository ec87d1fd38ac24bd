"""The work behind ``freqcache run``: load the model, walk the frames, one record per step.

Kept apart from the Typer app so that it can be driven (and tested) without a terminal.
"""

from __future__ import annotations

import os
import statistics
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from PIL import Image, ImageDraw

from cli.frames import open_source
from freqcache_hf import FreqCacheError
from freqcache_hf.prompts import navigation_messages, sample_history
from freqcache_hf.selection import NO_STRATEGY
from freqcache_hf.timing import timed_call

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


class RunError(ValueError):
    """Bad input to ``freqcache run``: reported as one line, exit code 2."""


def default_model_dir(size: str = "tiny") -> Path:
    """The embedded random checkpoint, built on first use into ``$FREQCACHE_HOME`` (default
    ``~/.cache/freqcache-hf``) without any network."""
    from freqcache_hf.testing import save_tiny_model

    home = Path(os.environ.get("FREQCACHE_HOME", Path.home() / ".cache" / "freqcache-hf"))
    target = home / f"{size}-seed0"
    if not (target / "config.json").is_file():
        home.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=home, prefix=f".{size}-"))
        save_tiny_model(staging / "model", size=size, seed=0)
        (staging / "model").replace(target)
        staging.rmdir()
    return target


@dataclass
class RunOptions:
    """Everything ``freqcache run`` was asked for."""

    source: Path
    instruction: str
    model: Path | None = None
    strategy: str = "freqcache"
    preset: str = "default"
    overrides: dict[str, Any] = field(default_factory=dict)
    stride: int = 1
    max_steps: int | None = None
    max_new_tokens: int = 8
    device: str = "auto"
    dtype: str = "float32"
    resize: tuple[int, int] | None = None
    min_pixels: int | None = None
    max_pixels: int | None = None
    prompt_template: str = "qwen"
    history: int = 0
    compare: bool = False
    save_masks: Path | None = None


def load_model(options: RunOptions, log: Callable[[str], None]) -> tuple[Any, Any, Path]:
    """Model and processor, with clear errors for a missing or foreign checkpoint."""
    from transformers import AutoConfig, AutoModelForImageTextToText, AutoProcessor, Qwen2_5_VLConfig

    if options.model is None:
        path = default_model_dir("tiny")
        log(f"model: the embedded tiny random Qwen2.5-VL checkpoint ({path})")
    else:
        path = options.model
        if not path.is_dir():
            raise RunError(f"model folder {path} does not exist")
        if not (path / "config.json").is_file():
            raise RunError(f"{path} is not a model checkpoint (no config.json)")
    try:
        config = AutoConfig.from_pretrained(path)
    except (OSError, ValueError, KeyError) as error:
        raise RunError(f"cannot read the model config in {path}: {error}") from error
    if not isinstance(config, Qwen2_5_VLConfig):
        raise RunError(f"{path} is a {config.model_type!r} checkpoint, not Qwen2.5-VL")
    if options.dtype not in DTYPES:
        raise RunError(f"unknown dtype {options.dtype!r}; choose one of: {', '.join(DTYPES)}")
    device = options.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RunError("--device cuda was asked for but CUDA is not available")

    strategy_kwargs: dict[str, Any] = {}
    if options.strategy != NO_STRATEGY:
        from freqcache_hf.frequency import FrequencyConfig
        from freqcache_hf.selection import STRATEGIES, FreqCacheStrategy

        settings: Any = options.overrides or None
        if issubclass(STRATEGIES[options.strategy], FreqCacheStrategy):
            known = set(FrequencyConfig.__dataclass_fields__)
            for key in options.overrides:
                if key not in known:
                    raise RunError(f"unknown FreqCache setting {key!r}; known: {', '.join(sorted(known))}")
            try:
                settings = FrequencyConfig.preset(options.preset, **options.overrides)
            except (TypeError, ValueError) as error:
                raise RunError(f"bad FreqCache settings: {error}") from error
        strategy_kwargs = {"cache_strategy": options.strategy, "freqcache_config": settings}
    try:
        model = AutoModelForImageTextToText.from_pretrained(path, dtype=DTYPES[options.dtype], **strategy_kwargs)
    except FreqCacheError as error:
        raise RunError(str(error)) from error
    model = model.to(device).eval()
    processor = AutoProcessor.from_pretrained(path)
    return model, processor, path


def mask_overlay(image: Image.Image, record: Any, plan: Any, block: int = 28) -> Image.Image:
    """The frame with its token grid coloured: reused green, edge (refreshed) yellow, other
    recomputed red, as in the paper's Fig. 7."""
    overlay = Image.new("RGBA", image.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(overlay)
    h, w = plan.reuse_mask.shape
    reuse = plan.reuse_mask.tolist()
    edges = plan.details.edge_mask.tolist() if plan.details is not None else [[False] * w for _ in range(h)]
    for i in range(h):
        for j in range(w):
            if reuse[i][j]:
                colour = (0, 200, 0, 90)
            elif edges[i][j]:
                colour = (255, 210, 0, 110)
            else:
                colour = (220, 0, 0, 70)
            draw.rectangle([j * block, i * block, (j + 1) * block - 1, (i + 1) * block - 1], fill=colour)
    return Image.alpha_composite(image.convert("RGBA"), overlay).convert("RGB")


@dataclass
class Prepared:
    """A run whose input and model are open: every error that can be found up front was."""

    options: RunOptions
    source: Any
    model: Any
    processor: Any


def select_frames(
    source: Any, stride: int, max_steps: int | None, resize: tuple[int, int] | None
) -> Iterator[tuple[str, Image.Image]]:
    """Every ``stride``-th frame of ``source``, at most ``max_steps`` of them, resized if asked."""
    taken = 0
    for index, (name, image) in enumerate(source.frames()):
        if index % stride:
            continue
        if max_steps is not None and taken >= max_steps:
            return
        taken += 1
        yield name, image if resize is None else image.resize(resize, Image.Resampling.BICUBIC)


def step_inputs(
    processor: Any, instruction: str, template: str, history: list[Image.Image], image: Image.Image, size: dict
) -> Any:
    """Processor inputs for one step: the prompt with ``history`` frames, then the current one."""
    messages = navigation_messages(instruction, template, n_history=len(history))
    text = processor.apply_chat_template(messages, add_generation_prompt=True)
    return processor(text=[text], images=[*history, image], return_tensors="pt", **size)


def prepare(options: RunOptions, log: Callable[[str], None]) -> Prepared:
    """Open the frame source and load the model, raising RunError / FrameSourceError early."""
    if options.history and options.prompt_template != "internvla-n1":
        raise RunError("--history needs --prompt-template internvla-n1")
    source = open_source(options.source, log)
    log(f"input: {source.description}")
    if options.save_masks is not None and options.strategy == NO_STRATEGY:
        raise RunError("--save-masks needs a cache strategy other than none")
    model, processor, _ = load_model(options, log)
    if options.save_masks is not None:
        options.save_masks.mkdir(parents=True, exist_ok=True)
    return Prepared(options, source, model, processor)


def run(prepared: Prepared, log: Callable[[str], None]) -> Iterator[dict[str, Any]]:
    """Yield one step record per frame (see README, "JSON records"); the caller builds the
    summary with :func:`summarise`."""
    options, source, model, processor = prepared.options, prepared.source, prepared.model, prepared.processor
    controller = getattr(model, "freqcache", None)
    size = {}
    if options.min_pixels or options.max_pixels:
        size = {
            "size": {
                "shortest_edge": options.min_pixels or 56 * 56,
                "longest_edge": options.max_pixels or 28 * 28 * 1280,
            }
        }
    gen = {"max_new_tokens": options.max_new_tokens, "do_sample": False}
    device = model.device

    stock_generate = controller.stock_generate if controller else model.generate
    produced = False
    past: list[Image.Image] = []  # every step's frame, for history sampling
    for step, (name, image) in enumerate(select_frames(source, options.stride, options.max_steps, options.resize)):
        history = [past[i] for i in sample_history(step, options.history)]
        inputs = step_inputs(processor, options.instruction, options.prompt_template, history, image, size).to(device)
        if options.history:
            past.append(image)
        prompt_length = inputs["input_ids"].shape[1]
        output, total_ms = timed_call(lambda inputs=inputs: model.generate(**inputs, **gen), device)
        answer = processor.decode(output[0, prompt_length:], skip_special_tokens=True)
        record = _step_record(step, name, options.strategy, controller, inputs, model, total_ms, answer)
        if options.compare:
            stock, stock_ms = timed_call(lambda inputs=inputs: stock_generate(**inputs, **gen), device)
            record["compare"] = {
                "stock_ms": stock_ms,
                "speedup": stock_ms / record["latency_ms"]["total"],
                "agree": bool(torch.equal(stock, output)),
                "stock_output": processor.decode(stock[0, prompt_length:], skip_special_tokens=True),
            }
        if options.save_masks is not None and controller is not None and controller.last_plan is not None:
            path = options.save_masks / f"step{step:04d}.png"
            mask_overlay(_as_image(controller.last_frame), record, controller.last_plan).save(path)
        produced = True
        yield record
    if not produced:
        raise RunError(f"no readable frame in {options.source}")


def _as_image(frame: torch.Tensor) -> Image.Image:
    """A ``(3, H, W)`` frame in [0, 1] as a PIL image."""
    array = (frame.permute(1, 2, 0).float().cpu().numpy() * 255).round().astype("uint8")
    return Image.fromarray(array)


def _images(controller: Any) -> list[dict[str, Any]] | None:
    if controller is None:
        return None
    return [
        {"role": image.role, "n_tokens": image.n_tokens, "n_reused": image.n_reused, "source": image.source,
         "vision_cached": image.vision_cached}
        for image in controller.last_step.images
    ]  # fmt: skip


def _step_record(
    step: int, frame: str, strategy: str, controller: Any, inputs: Any, model: Any, total_ms: float, answer: str
) -> dict[str, Any]:
    n_tokens = int((inputs["input_ids"] == model.config.image_token_id).sum())
    if controller is None:
        return {
            "type": "step", "step": step, "frame": frame, "strategy": strategy, "flushed": None, "shift": None,
            "sim_freq": None, "entropy": None, "alpha": None, "n_tokens": n_tokens, "n_candidates": None,
            "n_reused": 0, "reuse_ratio": 0.0, "n_recomputed": None, "full_recompute": None,
            "latency_ms": {"analysis": None, "vision": None, "prefill": None, "decode": None, "total": total_ms},
            "output": answer, "images": None,
        }  # fmt: skip
    last = controller.last_step
    return {
        "type": "step", "step": step, "frame": frame, "strategy": strategy, "flushed": last.flushed,
        "shift": list(last.shift) if last.shift is not None else None, "sim_freq": last.sim_freq,
        "entropy": last.entropy, "alpha": last.alpha, "n_tokens": last.n_tokens, "n_candidates": last.n_candidates,
        "n_reused": last.n_reused, "reuse_ratio": last.reuse_ratio, "n_recomputed": last.n_recomputed,
        "full_recompute": last.full_recompute, "latency_ms": dict(last.latency_ms), "output": answer,
        "images": _images(controller),
    }  # fmt: skip


def summarise(records: list[dict[str, Any]], strategy: str) -> dict[str, Any]:
    """The closing record: mean reuse, p50/p95 step latency and, when compared, the speedup."""
    totals = sorted(r["latency_ms"]["total"] for r in records)

    def percentile(q: float) -> float:
        return totals[min(len(totals) - 1, round(q * (len(totals) - 1)))]

    summary: dict[str, Any] = {
        "type": "summary",
        "strategy": strategy,
        "steps": len(records),
        "mean_reuse_ratio": statistics.mean(r["reuse_ratio"] for r in records),
        "flushes": sum(1 for r in records if r["flushed"]),
        "latency_ms": {"p50": percentile(0.5), "p95": percentile(0.95)},
    }
    compared = [r["compare"] for r in records if "compare" in r]
    if compared:
        summary["compare"] = {
            "median_speedup": statistics.median(c["speedup"] for c in compared),
            "agreement": sum(c["agree"] for c in compared) / len(compared),
            "stock_p50_ms": statistics.median(c["stock_ms"] for c in compared),
        }
    return summary
