"""The work behind ``freqcache run``: check the input, load the model, walk the frames, one
record per step.

Kept apart from the Typer app so that it can be driven (and tested) without a terminal.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import statistics
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import typer

from freqcache_cli.checks import (
    RunError,
    check_answer_length,
    check_checkpoint,
    check_output_dir,
    check_output_file,
    parse_arms,
    parse_device,
    pixel_range,
)
from freqcache_cli.frames import open_source
from freqcache_cli.options import DType
from freqcache_hf.names import NO_STRATEGY

if TYPE_CHECKING:  # PIL, torch and Transformers load when a run starts, not when the CLI does
    from PIL import Image

    from freqcache_hf.config import Settings

DTYPES = tuple(dtype.value for dtype in DType)
DEFAULT_RESIZE = (384, 384)  # InternVLA-N1 resizes its frames to this before the processor
DEFAULT_SIZE = "mini"  # the embedded default: a language model that dominates the step, as in real checkpoints


def default_model_dir(size: str = DEFAULT_SIZE) -> Path:
    """The embedded random checkpoint, built on first use into ``$FREQCACHE_HOME`` (default
    ``~/.cache/freqcache-hf``) without any network; one built by a release whose config did not
    yet say its weights are random is built again (the same weights)."""
    import shutil

    from freqcache_hf.checkpoints import save_tiny_model
    from freqcache_hf.random_weights import has_random_weights

    home = Path(os.environ.get("FREQCACHE_HOME", Path.home() / ".cache" / "freqcache-hf"))
    target = home / f"{size}-seed0"
    config = target / "config.json"
    if not config.is_file() or not has_random_weights(json.loads(config.read_text())):
        home.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=home, prefix=f".{size}-"))
        save_tiny_model(staging / "model", size=size, seed=0)
        shutil.rmtree(target, ignore_errors=True)
        (staging / "model").replace(target)
        staging.rmdir()
    return target


@dataclass
class RunOptions:
    """Everything ``freqcache run`` was asked for (defaults: InternVLA-N1's prompt shape)."""

    source: Path
    instruction: str
    model: Path | None = None
    strategy: str = "freqcache"
    settings: dict[str, Any] = field(default_factory=dict)  # ``--set``: the strategy's and the cache's
    parsed: Settings | None = None  # the strategy's Settings, once check_options parsed them (None: none)
    stride: int = 1
    max_steps: int | None = None
    max_new_tokens: int = 8
    device: str = "auto"
    dtype: str = "float32"
    resize: tuple[int, int] | None = DEFAULT_RESIZE
    min_pixels: int | None = None
    max_pixels: int | None = None
    prompt_template: str = "internnav"
    history: int | None = None  # None: 8 with history-capable templates, 0 with qwen
    compare: bool = False
    save_masks: Path | None = None
    json_file: Path | None = None

    @property
    def num_history(self) -> int:
        if self.history is not None:
            return self.history
        return 0 if self.prompt_template == "qwen" else 8


def check_options(options: RunOptions) -> None:
    """Every check that needs no model, cheapest first (see ``freqcache_cli.checks``)."""
    if not options.source.exists():
        raise RunError(f"{options.source} does not exist")
    if not options.instruction.strip():
        raise RunError("--instruction is required")
    check_output_file(options.json_file, "--json")
    check_output_dir(options.save_masks, "--save-masks")
    pixel_range(options.min_pixels, options.max_pixels)
    if options.num_history and options.prompt_template == "qwen":
        raise RunError("--history needs --prompt-template internnav or internvla-n1")
    if options.dtype not in DTYPES:
        raise RunError(f"unknown dtype {options.dtype!r}; choose one of: {', '.join(DTYPES)}")
    options.parsed = parse_arms([options.strategy], options.settings)[options.strategy].settings
    if options.save_masks is not None and options.strategy == NO_STRATEGY:
        raise RunError("--save-masks needs a cache strategy other than none")
    if options.model is not None:
        check_checkpoint(options.model)
    options.device = parse_device(options.device)


def load_model(options: RunOptions, log: Callable[[str], None]) -> tuple[Any, Any, Path]:
    """Model and processor, once ``check_options`` passed."""
    path = checkpoint_path(options.model, log)
    check_answer_length(path, options.max_new_tokens)
    model, processor = load_checkpoint(path, options.parsed, options.dtype, options.device)
    return model, processor, path


def checkpoint_path(model: Path | None, log: Callable[[str], None]) -> Path:
    """``model``, or the embedded default (built on first use) when None."""
    if model is not None:
        return model
    path = default_model_dir()
    log(f"model: the embedded {DEFAULT_SIZE} random Qwen2.5-VL checkpoint ({path})")
    return path


def load_checkpoint(
    path: Path, settings: Settings | None, dtype: str, device: str, stock_controller: bool = False
) -> tuple[Any, Any]:
    """Model (in ``dtype`` on ``device``, with the cache strategy of ``settings``; None: stock, with
    ``model.freqcache``'s stock controller if ``stock_controller``) and processor, any failure as a
    RunError."""
    import torch
    from transformers import AutoModelForImageTextToText, AutoProcessor

    from freqcache_hf.errors import FreqCacheError, checkpoint_error
    from freqcache_hf.models.backends import backend

    strategy = {"cache_strategy": NO_STRATEGY} if stock_controller else {}
    if settings is not None:
        strategy = {"cache_strategy": settings.name, "freqcache_config": settings}
    try:
        dtypes = {backend().dtype_keyword: getattr(torch, dtype)}  # torch_dtype= in 4.51, dtype= in 5.27
        model = AutoModelForImageTextToText.from_pretrained(path, **dtypes, **strategy)
        processor = AutoProcessor.from_pretrained(path)
    except FreqCacheError as error:
        raise RunError(str(error)) from error
    except Exception as error:  # files present but damaged: Transformers' or safetensors' own error
        raise RunError(str(checkpoint_error(path, error))) from error
    return model.to(device).eval(), processor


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
    from PIL import Image

    taken = 0
    for index, (name, image) in enumerate(source.frames()):
        if index % stride:
            continue
        if max_steps is not None and taken >= max_steps:
            return
        taken += 1
        yield name, image if resize is None else image.resize(resize, Image.Resampling.BICUBIC)


def processor_inputs(processor: Any, messages: list[dict], images: list[Image.Image], size: dict) -> Any:
    """Processor inputs for one step's messages and images."""
    text = processor.apply_chat_template(messages, add_generation_prompt=True)
    return processor(text=[text], images=images, return_tensors="pt", **size)


def pixel_bounds(options: RunOptions) -> dict:
    """The processor's size keywords for ``--min-pixels`` / ``--max-pixels`` (none: its own)."""
    if not (options.min_pixels or options.max_pixels):
        return {}
    shortest, longest = pixel_range(options.min_pixels, options.max_pixels)
    return {"size": {"shortest_edge": shortest, "longest_edge": longest}}


def prepare(options: RunOptions, log: Callable[[str], None]) -> Prepared:
    """Check the options, open the frame source and load the model, raising RunError early."""
    check_options(options)
    source = open_source(options.source, log)
    log(f"input: {source.description}")
    check_readable(source, options)
    model, processor, _ = load_model(options, log)
    return Prepared(options, source, model, processor)


def check_readable(source: Any, options: RunOptions) -> None:
    """At least one frame of ``source`` decodes, found before the model loads and the table
    starts (a folder of damaged images fails here, each skipped one warned of)."""
    if next(select_frames(source, options.stride, 1, None), None) is None:
        raise RunError(f"no readable frame in {options.source}")


def run(prepared: Prepared, log: Callable[[str], None]) -> Iterator[dict[str, Any]]:
    """Yield one step record per frame (see docs/reference.md, "JSON records"); the caller builds the
    summary with :func:`summarise`."""
    import torch

    from freqcache_hf.plotting import mask_figure
    from freqcache_hf.prompts import step_prompts
    from freqcache_hf.session import StepRecord
    from freqcache_hf.timing import timed_call

    options, source, model, processor = prepared.options, prepared.source, prepared.model, prepared.processor
    controller = getattr(model, "freqcache", None)
    stock_generate = controller.stock_generate if controller else model.generate
    gen = {"max_new_tokens": options.max_new_tokens, "do_sample": False}
    size = pixel_bounds(options)
    prompts = step_prompts(options.prompt_template, options.instruction, options.num_history)
    produced = False
    frames = select_frames(source, options.stride, options.max_steps, options.resize)
    for step, (name, image) in enumerate(frames):
        inputs = processor_inputs(processor, *prompts.step(image), size).to(model.device)
        prompt_length = inputs["input_ids"].shape[1]
        output, total_ms = timed_call(lambda inputs=inputs: model.generate(**inputs, **gen), model.device)
        if controller is not None:
            record = controller.last_step
        else:
            n_tokens = int((inputs["input_ids"] == model.config.image_token_id).sum())
            record = StepRecord.stock(step, n_tokens, prompt_length, total_ms)
        answer = processor.decode(output[0, prompt_length:], skip_special_tokens=True)
        row = {"type": "step", "frame": name, **record.to_dict(), "output": answer}
        if options.compare:
            stock, stock_ms = timed_call(lambda inputs=inputs: stock_generate(**inputs, **gen), model.device)
            row["compare"] = {
                "stock_ms": stock_ms,
                "speedup": stock_ms / total_ms,  # both timed the same way, around the whole call
                "agree": bool(torch.equal(stock, output)),
                "stock_output": processor.decode(stock[0, prompt_length:], skip_special_tokens=True),
            }
        if options.save_masks is not None and controller.last_frame is not None:
            # One PNG per step: without a plan (step 0, a full recompute) every token is red.
            image = _as_image(controller.last_frame)
            figure = mask_figure(image, controller.last_plan, step, options.resize, token_size(model),
                                 mask_counts(record))  # fmt: skip
            figure.save(options.save_masks / f"step{step:04d}.png")
        produced = True
        yield row
    if not produced:
        raise RunError(f"no readable frame in {options.source}")


def mask_counts(record: Any) -> str:
    """The mask's caption: this frame's reuse beside the whole prompt's (history frames included),
    so that a mostly red frame and a high reuse figure read together."""
    current = record.images[-1]
    if len(record.images) == 1:
        return f"this frame: {current.n_reused} of {current.n_tokens} tokens reused"
    return (f"this frame: {current.n_reused} of {current.n_tokens} reused; the prompt: {record.n_reused} of "
            f"{record.n_tokens} visual tokens ({len(record.images) - 1} history frames included)")  # fmt: skip


def token_size(model: Any) -> int:
    """Pixels a side of one of the model's visual tokens (patch size times the merge)."""
    vision = model.config.vision_config
    return vision.patch_size * vision.spatial_merge_size


def _as_image(frame: Any) -> Image.Image:
    """A ``(3, H, W)`` frame in [0, 1] as a PIL image."""
    from PIL import Image

    array = (frame.permute(1, 2, 0).float().cpu().numpy() * 255).round().astype("uint8")
    return Image.fromarray(array)


DECODE_FIELDS = ("n_answer", "n_decoded", "decode_passes", "n_drafted", "n_accepted")  # step record fields, summed


def summarise(records: list[dict[str, Any]], strategy: str, interrupted: bool = False) -> dict[str, Any]:
    """The closing record: mean reuse, flushes and restarts, p50/p95 step latency and, when
    compared, the speedup; ``interrupted`` marks a run stopped before its last frame (Ctrl-C),
    whose figures cover the steps it finished."""
    if not records:
        return {"type": "summary", "strategy": strategy, "steps": 0, "interrupted": interrupted}
    totals = sorted(r["latency_ms"]["total"] for r in records)

    def percentile(q: float) -> float:
        return totals[min(len(totals) - 1, round(q * (len(totals) - 1)))]

    summary: dict[str, Any] = {
        "type": "summary",
        "strategy": strategy,
        "steps": len(records),
        "mean_reuse_ratio": statistics.mean(r["reuse_ratio"] for r in records),
        "flushes": sum(1 for r in records if r["flushed"]),
        "restarts": sum(1 for r in records if r["full_recompute"] == "text changed"),
        "latency_ms": {"p50": percentile(0.5), "p95": percentile(0.95)},
        "decode": {name: sum(r[name] or 0 for r in records) for name in DECODE_FIELDS},
        "interrupted": interrupted,
    }
    compared = [r["compare"] for r in records if "compare" in r]
    if compared:
        summary["compare"] = {
            "median_speedup": statistics.median(c["speedup"] for c in compared),
            "agreement": sum(c["agree"] for c in compared) / len(compared),
            "stock_p50_ms": statistics.median(c["stock_ms"] for c in compared),
        }
    return summary


def run_steps(prepared: Any, table_out: IO[str] | None, json_lines: bool) -> None:
    """``freqcache run``'s loop: each step's record to the ``--json`` file, as a table row to
    ``table_out`` and, with ``json_lines``, as a JSON line on stdout; then the summary. Ctrl-C
    ends the loop and still writes the summary of the steps done (exit code 130)."""
    from freqcache_cli.errors import INTERRUPTED, log, one_line_errors
    from freqcache_cli.jsonl import JsonSink
    from freqcache_cli.table import StepTable, line_width, plural, print_summary
    from freqcache_hf.random_weights import has_random_weights

    options = prepared.options
    random_weights = has_random_weights(prepared.model.config)
    sink = JsonSink(options.json_file)
    with one_line_errors():
        sink.acquire()  # held for the whole run: a second run on the same file is refused
    table = None
    if table_out is not None:
        write = functools.partial(print, file=table_out, flush=True)
        table = StepTable(write, line_width(), options.compare, show_output=not random_weights)
        note = ", answers not shown (random weights)" if random_weights else ""
        write(f"freqcache run: strategy {options.strategy}, latency in ms{note}")
        table.header()
    records: list[dict[str, Any]] = []
    interrupted = False
    with one_line_errors("cannot write: "), contextlib.closing(sink):  # a --save-masks folder that filled up, ...
        try:
            for record in run(prepared, log):
                records.append(record)
                sink.write(record)
                if table is not None:
                    table.row(record)
                if json_lines:
                    print(json.dumps(record), flush=True)
        except KeyboardInterrupt:  # Ctrl-C: the steps so far still get their summary
            interrupted = True
        summary = summarise(records, options.strategy, interrupted)
        sink.write(summary)
    if json_lines:
        print(json.dumps(summary), flush=True)
    if table_out is not None:
        print_summary(summary, random_weights, table_out)
    if interrupted:
        log(f"interrupted after {plural(len(records), 'step')}: the summary covers those")
        raise typer.Exit(INTERRUPTED)
