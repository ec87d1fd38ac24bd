"""The ``freqcache`` command line: ``run`` (instruction-plus-video inference with per-step reuse
and latency) and ``tiny-model`` (write the embedded random checkpoints).

Data goes to stdout (the table, or JSON lines with ``--format json``); progress, notes and
warnings go to stderr. Bad input is one line on stderr and exit code 2.
"""

from __future__ import annotations

import json
import sys
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.live import Live
from rich.table import Table

app = typer.Typer(
    help="FreqCache for Qwen2.5-VL navigation models.", no_args_is_help=True, pretty_exceptions_enable=False
)
# A pipe or a file gets the whole table rather than one squeezed to 80 columns.
stdout = Console(width=None if sys.stdout.isatty() else 200)
stderr = Console(stderr=True, width=None if sys.stderr.isatty() else 200)

USAGE_ERROR = 2


class OutputFormat(str, Enum):
    table = "table"
    json = "json"


class PromptTemplate(str, Enum):
    qwen = "qwen"
    internvla_n1 = "internvla-n1"


def fail(message: str) -> None:
    """One line on stderr, exit code 2."""
    stderr.print(f"error: {message}", markup=False, highlight=False)
    raise typer.Exit(USAGE_ERROR)


def log(message: str) -> None:
    stderr.print(message, markup=False, highlight=False)


def parse_overrides(values: list[str]) -> dict[str, Any]:
    """``--set key=value`` pairs, values read as JSON where they parse (numbers, true, null).
    The strategy validates the keys: FrequencyConfig fields for the FreqCache family, constructor
    arguments (e.g. ``threshold``, ``top_k``) for the baselines."""
    overrides: dict[str, Any] = {}
    for item in values:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            fail(f"--set expects key=value, got {item!r}")
        try:
            overrides[key] = json.loads(raw)
        except json.JSONDecodeError:
            overrides[key] = raw
    return overrides


def parse_size(value: str | None) -> tuple[int, int] | None:
    if value is None:
        return None
    width, sep, height = value.lower().partition("x")
    if not sep or not width.isdigit() or not height.isdigit() or int(width) < 28 or int(height) < 28:
        fail(f"--resize expects WIDTHxHEIGHT of at least 28x28, got {value!r}")
    return int(width), int(height)


def _fmt(value: Any, spec: str = "") -> str:
    if value is None:
        return "–"
    return format(value, spec)


def step_row(record: dict[str, Any]) -> list[str]:
    latency = record["latency_ms"]
    reused = f"{record['n_reused']}/{record['n_tokens']} ({100 * record['reuse_ratio']:.0f}%)"
    flush = "layout" if record.get("full_recompute") == "layout changed" else ("yes" if record["flushed"] else "")
    row = [
        str(record["step"]), record["frame"], flush,
        "–" if record["shift"] is None else f"{record['shift'][0]},{record['shift'][1]}",
        _fmt(record["sim_freq"], ".3f"), _fmt(record["entropy"], ".2f"), _fmt(record["alpha"], ".3f"),
        _fmt(record["n_candidates"]), reused, _fmt(latency["analysis"], ".1f"), _fmt(latency["prefill"], ".1f"),
        _fmt(latency["decode"], ".1f"), f"{latency['total']:.1f}",
    ]  # fmt: skip
    if "compare" in record:
        compare = record["compare"]
        row += [f"{compare['speedup']:.2f}x", "yes" if compare["agree"] else "NO"]
    row.append(record["output"].replace("\n", " ")[:40])
    return row


def make_table(compare: bool) -> Table:
    table = Table(title="freqcache run", show_lines=False)
    for name in ("step", "frame", "flush", "shift", "Sim_freq", "entropy", "α_t", "cand.", "reused/N",
                 "analysis ms", "prefill ms", "decode ms", "total ms"):  # fmt: skip
        table.add_column(name, justify="left" if name == "frame" else "right", no_wrap=True)
    if compare:
        table.add_column("speedup", justify="right")
        table.add_column("agree", justify="center")
    table.add_column("output", no_wrap=True)
    return table


@app.command()
def run(
    path: Annotated[Path, typer.Argument(help="A folder of frames, a video file or a dataset saved with `datasets`.")],
    instruction: Annotated[str, typer.Option("--instruction", "-i", help="The navigation instruction.")] = "",
    model: Annotated[Path | None, typer.Option(help="Checkpoint folder (default: the embedded tiny model).")] = None,
    strategy: Annotated[str, typer.Option(help="Cache strategy (see --list-strategies).")] = "freqcache",
    list_strategies: Annotated[bool, typer.Option("--list-strategies", help="Print the strategies and exit.")] = False,
    preset: Annotated[str, typer.Option(help="FreqCache preset: default or paper.")] = "default",
    settings: Annotated[
        list[str] | None, typer.Option("--set", help="Override a FreqCache setting: key=value.")
    ] = None,
    alpha_max: Annotated[float | None, typer.Option(help="Upper bound of the reuse budget α_t.")] = None,
    alpha_min: Annotated[float | None, typer.Option(help="Lower bound of the reuse budget α_t.")] = None,
    stride: Annotated[int, typer.Option(min=1, help="Use every N-th frame.")] = 1,
    max_steps: Annotated[int | None, typer.Option(min=1, help="Stop after this many steps.")] = None,
    max_new_tokens: Annotated[int, typer.Option(min=1, help="Answer length limit.")] = 8,
    device: Annotated[str, typer.Option(help="auto, cpu, cuda or cuda:N.")] = "auto",
    dtype: Annotated[str, typer.Option(help="float32, bfloat16 or float16.")] = "float32",
    resize: Annotated[
        str | None, typer.Option(help="Resize frames to WIDTHxHEIGHT first (InternVLA-N1: 384x384).")
    ] = None,
    min_pixels: Annotated[int | None, typer.Option(help="Image processor's lower pixel bound.")] = None,
    max_pixels: Annotated[int | None, typer.Option(help="Image processor's upper pixel bound.")] = None,
    prompt_template: Annotated[PromptTemplate, typer.Option(help="Prompt layout.")] = PromptTemplate.qwen,
    history: Annotated[int, typer.Option(min=0, help="History frames per prompt (internvla-n1; InternVLA-N1: 8).")] = 0,
    json_file: Annotated[Path | None, typer.Option("--json", help="Write JSON records here, one per line.")] = None,
    output_format: Annotated[
        OutputFormat, typer.Option("--format", help="table or json (stdout).")
    ] = OutputFormat.table,
    compare: Annotated[
        bool, typer.Option(help="Also run the stock model each step; report speedup and agreement.")
    ] = False,
    save_masks: Annotated[
        Path | None, typer.Option(help="Write one PNG per step: reused, recomputed, edge tokens.")
    ] = None,
) -> None:
    """Run instruction-plus-video inference and print each step's reuse and latency."""
    from freqcache_hf.selection import strategy_names

    if list_strategies:
        for name in strategy_names():
            stdout.print(name, markup=False, highlight=False)
        return
    if not instruction.strip():
        fail("--instruction is required")
    if strategy not in strategy_names():
        fail(f"unknown strategy {strategy!r}; valid: {', '.join(strategy_names())}")

    from cli.frames import FrameSourceError
    from cli.runner import RunError, RunOptions, prepare, summarise
    from cli.runner import run as run_steps
    from freqcache_hf import FreqCacheError

    overrides = parse_overrides(settings or [])
    for key, value in (("alpha_max", alpha_max), ("alpha_min", alpha_min)):
        if value is not None:
            overrides[key] = value
    options = RunOptions(
        source=path, instruction=instruction, model=model, strategy=strategy, preset=preset, overrides=overrides,
        stride=stride, max_steps=max_steps, max_new_tokens=max_new_tokens, device=device, dtype=dtype,
        resize=parse_size(resize), min_pixels=min_pixels, max_pixels=max_pixels,
        prompt_template=prompt_template.value, history=history, compare=compare, save_masks=save_masks,
    )  # fmt: skip

    try:
        prepared = prepare(options, log)
    except (RunError, FrameSourceError, FreqCacheError) as error:
        fail(str(error))
    records: list[dict[str, Any]] = []
    sink = json_file.open("w") if json_file is not None else None
    table = make_table(compare)
    live = Live(table, console=stdout, auto_refresh=False) if output_format == OutputFormat.table else None
    if live is not None:
        live.start()
    try:
        for record in run_steps(prepared, log):
            records.append(record)
            if sink is not None:
                sink.write(json.dumps(record) + "\n")
            if live is not None:
                table.add_row(*step_row(record))
                live.refresh()
            else:
                stdout.file.write(json.dumps(record) + "\n")
            log(f"step {record['step']} ({record['frame']}): {record['latency_ms']['total']:.0f} ms")
        summary = summarise(records, strategy)
        if sink is not None:
            sink.write(json.dumps(summary) + "\n")
    except (RunError, FrameSourceError, FreqCacheError) as error:
        fail(str(error))
    finally:
        if live is not None:
            live.stop()
        if sink is not None:
            sink.close()
    if live is None:
        stdout.file.write(json.dumps(summary) + "\n")
    else:
        stdout.print()
        print_summary(summary)


def print_summary(summary: dict[str, Any]) -> None:
    latency = summary["latency_ms"]
    line = (
        f"{summary['steps']} steps, strategy {summary['strategy']}: "
        f"mean reuse {100 * summary['mean_reuse_ratio']:.1f}%, "
        f"{summary['flushes']} flushes, latency p50 {latency['p50']:.1f} ms, p95 {latency['p95']:.1f} ms"
    )
    if "compare" in summary:
        compare = summary["compare"]
        line += (
            f"; vs stock: median speedup {compare['median_speedup']:.2f}x, "
            f"outputs agree on {100 * compare['agreement']:.0f}% of steps"
        )
    stdout.print(line, markup=False, highlight=False)


@app.command()
def bench(
    path: Annotated[Path, typer.Argument(help="A folder of frames, a video file or a saved dataset.")],
    strategies: Annotated[str, typer.Option(help="Comma-separated strategies (default: all registered).")] = "",
    model: Annotated[Path | None, typer.Option(help="Checkpoint folder (default: the embedded tiny model).")] = None,
    instruction: Annotated[str, typer.Option("--instruction", "-i", help="The navigation instruction.")] = (
        "Walk along the corridor and stop at the second door on the left."
    ),
    stride: Annotated[int, typer.Option(min=1, help="Use every N-th frame.")] = 1,
    max_steps: Annotated[int | None, typer.Option(min=1, help="Stop after this many steps.")] = None,
    repeat: Annotated[int, typer.Option(min=1, help="Run the episode N times; latency is the median.")] = 1,
    max_new_tokens: Annotated[int, typer.Option(min=1, help="Tokens generated per step (fixed length).")] = 4,
    flops_steps: Annotated[
        int | None, typer.Option(min=2, help="Steps replayed under the FLOP counter (default: all).")
    ] = None,
    settings: Annotated[
        list[str] | None, typer.Option("--set", help="FreqCache setting for the FreqCache family: key=value.")
    ] = None,
    resize: Annotated[str | None, typer.Option(help="Resize frames to WIDTHxHEIGHT first.")] = None,
    prompt_template: Annotated[PromptTemplate, typer.Option(help="Prompt layout.")] = PromptTemplate.qwen,
    history: Annotated[int, typer.Option(min=0, help="History frames per prompt (internvla-n1).")] = 0,
    device: Annotated[str, typer.Option(help="auto, cpu, cuda or cuda:N.")] = "auto",
    out: Annotated[Path, typer.Option(help="Folder for bench.json, bench.csv, steps.csv, bench.png.")] = Path(
        "freqcache-bench"
    ),
) -> None:
    """Compare strategies against full compute: reuse, latency, FLOPs and fidelity per strategy."""
    from cli.bench import BenchOptions, run_bench
    from cli.frames import FrameSourceError
    from cli.runner import RunError
    from freqcache_hf import FreqCacheError
    from freqcache_hf.selection import STRATEGIES

    names = [name.strip() for name in strategies.split(",") if name.strip()] or ["none", *STRATEGIES]
    options = BenchOptions(
        source=path, strategies=names, instruction=instruction, model=model, stride=stride, max_steps=max_steps,
        repeat=repeat, max_new_tokens=max_new_tokens, flops_steps=flops_steps, resize=parse_size(resize),
        prompt_template=prompt_template.value, history=history, device=device, out_dir=out,
        settings=parse_overrides(settings or []) or None,
    )  # fmt: skip
    try:
        results = run_bench(options, log)
    except (RunError, FrameSourceError, FreqCacheError) as error:
        fail(str(error))
    table = Table(title=f"freqcache bench: {results['steps']} steps (means over steps 1..N)")
    for column in ("strategy", "reuse", "latency ratio", "FLOPs ratio", "KL (mean)", "KL (max)", "agreement",
                   "hidden cos", "analysis ms", "flushes"):  # fmt: skip
        table.add_column(column, justify="left" if column == "strategy" else "right", no_wrap=True)
    for name, values in results["strategies"].items():
        table.add_row(
            name, f"{values['mean_reuse']:.3f}", f"{values['latency_ratio']:.2f}x",
            f"{values['prefill_flops_ratio']:.3f}", f"{values['kl_mean']:.2e}", f"{values['kl_max']:.2e}",
            f"{values['token_agreement']:.3f}", f"{values['hidden_cosine']:.4f}", f"{values['analysis_ms']:.2f}",
            str(values["flushes"]),
        )  # fmt: skip
    stdout.print(table)
    log(f"wrote {out / 'bench.json'}, {out / 'bench.csv'}, {out / 'steps.csv'}, {out / 'bench.png'}")


@app.command("tiny-model")
def tiny_model(
    directory: Annotated[Path, typer.Argument(help="Where to write the checkpoint folder.")],
    size: Annotated[str, typer.Option(help="tiny (tests) or mini (benchmarks).")] = "tiny",
    seed: Annotated[int, typer.Option(help="Weight seed.")] = 0,
) -> None:
    """Write an embedded random Qwen2.5-VL checkpoint (config, weights, tokenizer, processor)."""
    from freqcache_hf.testing import save_tiny_model

    if size not in ("tiny", "mini"):
        fail(f"unknown size {size!r}; choose tiny or mini")
    if directory.exists() and any(directory.iterdir()):
        fail(f"{directory} exists and is not empty")
    path = save_tiny_model(directory, size=size, seed=seed)
    stdout.print(str(path), markup=False, highlight=False)


@app.command()
def version() -> None:
    """Print the installed freqcache-hf version."""
    from freqcache_hf import __version__

    stdout.print(__version__, markup=False, highlight=False)


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
