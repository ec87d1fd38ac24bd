"""The ``freqcache`` command line: ``run`` (instruction-plus-video inference with per-step reuse
and latency), ``bench`` (strategies side by side), ``strategies`` and ``tiny-model``.

Data goes to stdout (the table, or JSON lines with ``--format json``); notes and warnings go to
stderr. Bad input — a usage error included — is one line ``error: …`` on stderr and exit code 2.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import sys
import textwrap
import warnings
from enum import Enum
from pathlib import Path
from typing import IO, Annotated, Any

import typer
from typer.exceptions import TyperException

from freqcache_hf.bundled import DEMO_FRAMES
from freqcache_hf.cli.checks import RunError, parse_settings, parse_size
from freqcache_hf.cli.runner import DEFAULT_RESIZE
from freqcache_hf.cli.table import SPEEDUP_NOTE, plural

app = typer.Typer(
    help="FreqCache for Qwen2.5-VL navigation models.", pretty_exceptions_enable=False,
    rich_markup_mode=None, add_completion=False,
)  # fmt: skip

USAGE_ERROR = 2
RESIZE = "x".join(map(str, DEFAULT_RESIZE))  # InternVLA-N1's frame size, 384x384
INTERRUPTED = 130  # the shell's code for a run ended by Ctrl-C (SIGINT)
DEMO_INSTRUCTION = "Walk along the corridor and stop at the second door on the left."
AGREEMENT_NOTE = (
    "agree: the answer equals the stock model's on the same prompt; with random weights this says whether reuse "
    "flips an untrained network's greedy tokens, not whether a trained robot would still steer right"
)


class OutputFormat(str, Enum):
    table = "table"
    json = "json"


class PromptTemplate(str, Enum):
    internnav = "internnav"
    internvla_n1 = "internvla-n1"
    qwen = "qwen"


class DType(str, Enum):
    float32 = "float32"
    bfloat16 = "bfloat16"
    float16 = "float16"


class Split(str, Enum):
    train = "train"
    val = "val"
    test = "test"


class Size(str, Enum):
    tiny = "tiny"
    mini = "mini"
    policy = "policy"


_NOTES_SAID: set[str] = set()  # the library's notes (FreqCacheWarning) printed by this command
_OTHER_WARNINGS: list[Any] = [warnings.showwarning]  # how the other warnings are shown


def print_note(message: Any, category: type, filename: str, lineno: int, file: Any = None, line: Any = None) -> None:
    """``warnings.showwarning`` for the command line: the library's notes as one ``note:`` line on
    stderr, each once per command; any other warning as Python prints it."""
    from freqcache_hf.errors import FreqCacheWarning

    if not issubclass(category, FreqCacheWarning):
        _OTHER_WARNINGS[0](message, category, filename, lineno, file, line)
        return
    if str(message) not in _NOTES_SAID:
        _NOTES_SAID.add(str(message))
        log(f"note: {message}")


@app.callback()
def start() -> None:
    """Every command: the library's notes said once each, as ``note:`` lines."""
    from freqcache_hf.errors import FreqCacheWarning

    _NOTES_SAID.clear()
    warnings.simplefilter("always", FreqCacheWarning)  # the command says each once, whatever said it before
    if warnings.showwarning is not print_note:
        _OTHER_WARNINGS[0], warnings.showwarning = warnings.showwarning, print_note


def fail(message: str) -> None:
    """One line on stderr, exit code 2."""
    print(f"error: {message}", file=sys.stderr)
    raise typer.Exit(USAGE_ERROR)


def log(message: str) -> None:
    print(message, file=sys.stderr)


def line_width() -> int:
    """The terminal's width, or ``$COLUMNS``, or 100 for a pipe or a file."""
    if sys.stdout.isatty():
        return shutil.get_terminal_size((100, 24)).columns
    columns = os.environ.get("COLUMNS", "")
    return int(columns) if columns.isdigit() else 100


def print_strategies(out: IO[str]) -> None:
    from freqcache_hf.selection import strategy_names

    for name in strategy_names():
        print(name, file=out)


@app.command()
def run(
    path: Annotated[
        Path | None,
        typer.Argument(
            metavar="PATH", help="A folder of frames, a video file or a dataset saved with `datasets` (or --demo)."
        ),
    ] = None,
    demo: Annotated[
        bool, typer.Option("--demo", help="Run on the 12 bundled demo frames of an office walk instead of a PATH.")
    ] = False,
    instruction: Annotated[
        str,
        typer.Option(
            "--instruction", "-i", metavar="TEXT", help="The navigation instruction (with --demo: a corridor walk)."
        ),
    ] = "",
    model: Annotated[
        Path | None, typer.Option(metavar="DIR", help="Checkpoint folder (default: the embedded mini model).")
    ] = None,
    strategy: Annotated[str, typer.Option(metavar="NAME", help="Cache strategy (see `freqcache strategies`).")] = (
        "freqcache"
    ),
    list_strategies: Annotated[bool, typer.Option("--list-strategies", help="Print the strategies and exit.")] = False,
    settings: Annotated[
        list[str] | None, typer.Option("--set", metavar="KEY=VALUE", help="A setting of the strategy.")
    ] = None,
    alpha_max: Annotated[float | None, typer.Option(metavar="X", help="Upper bound of the reuse budget α_t.")] = None,
    alpha_min: Annotated[float | None, typer.Option(metavar="X", help="Lower bound of the reuse budget α_t.")] = None,
    stride: Annotated[int, typer.Option(min=1, metavar="N", help="Use every N-th frame.")] = 1,
    max_steps: Annotated[int | None, typer.Option(min=1, metavar="N", help="Stop after this many steps.")] = None,
    max_new_tokens: Annotated[int, typer.Option(min=1, metavar="N", help="Answer length limit.")] = 8,
    device: Annotated[str, typer.Option(metavar="DEVICE", help="auto, cpu, cuda or cuda:N.")] = "auto",
    dtype: Annotated[DType, typer.Option(help="Model dtype.")] = DType.float32,
    resize: Annotated[
        str, typer.Option(metavar="WxH", help="Resize frames first (InternVLA-N1: 384x384), or none.")
    ] = RESIZE,
    min_pixels: Annotated[int | None, typer.Option(metavar="N", help="Image processor's lower pixel bound.")] = None,
    max_pixels: Annotated[int | None, typer.Option(metavar="N", help="Image processor's upper pixel bound.")] = None,
    prompt_template: Annotated[
        PromptTemplate, typer.Option(help="Prompt built each step (internnav: as InternNav's System 2 does).")
    ] = PromptTemplate.internnav,
    history: Annotated[
        int | None, typer.Option(min=0, metavar="N", help="History frames per prompt (default 8; none with qwen).")
    ] = None,
    json_file: Annotated[
        Path | None,
        typer.Option("--json", metavar="FILE", help="Also write JSON records here, one per line (-: stdout)."),
    ] = None,
    output_format: Annotated[OutputFormat, typer.Option("--format", help="stdout: a table or JSON lines.")] = (
        OutputFormat.table
    ),
    compare: Annotated[bool, typer.Option(help="Also run the stock model each step: speedup and agreement.")] = False,
    save_masks: Annotated[
        Path | None, typer.Option(metavar="DIR", help="Write one PNG per step: reused, recomputed, edge tokens.")
    ] = None,
) -> None:
    """Run instruction-plus-video inference and print each step's reuse and latency."""
    if list_strategies:
        print_strategies(sys.stdout)
        return
    if path is not None and demo:
        fail("give PATH or --demo, not both")
    if path is None and not demo:
        fail("missing PATH: a folder of frames, a video file or a saved dataset (or --demo for the bundled frames)")
    if demo:
        path = DEMO_FRAMES
        instruction = instruction or DEMO_INSTRUCTION
    from freqcache_hf.cli.jsonl import STDOUT
    from freqcache_hf.cli.runner import RunOptions, prepare

    to_stdout = json_file == STDOUT
    try:
        overrides = parse_settings(settings or [])
        overrides.update({k: v for k, v in (("alpha_max", alpha_max), ("alpha_min", alpha_min)) if v is not None})
        options = RunOptions(
            source=path, instruction=instruction, model=model, strategy=strategy,
            settings=overrides, stride=stride, max_steps=max_steps,
            max_new_tokens=max_new_tokens, device=device, dtype=dtype.value, resize=parse_size(resize),
            min_pixels=min_pixels, max_pixels=max_pixels, prompt_template=prompt_template.value, history=history,
            compare=compare, save_masks=save_masks, json_file=None if to_stdout else json_file,
        )  # fmt: skip
        prepared = prepare(options, log)
    except RunError as error:
        fail(str(error))
    except OSError as error:  # the model cache folder, a checkpoint file that cannot be read, ...
        fail(f"{error.strerror or error} ({error.filename or ''})")
    # --json -: the JSON lines are stdout, and the table, if any, goes to stderr
    table_out = None if output_format == OutputFormat.json else sys.stderr if to_stdout else sys.stdout
    run_steps(prepared, table_out, json_lines=to_stdout or output_format == OutputFormat.json)


def run_steps(prepared: Any, table_out: IO[str] | None, json_lines: bool) -> None:
    """``freqcache run``'s loop: each step's record to the ``--json`` file, as a table row to
    ``table_out`` and, with ``json_lines``, as a JSON line on stdout; then the summary. Ctrl-C
    ends the loop and still writes the summary of the steps done (exit code 130)."""
    from freqcache_hf.cli.jsonl import JsonSink
    from freqcache_hf.cli.runner import run as run_frames
    from freqcache_hf.cli.runner import summarise
    from freqcache_hf.cli.table import StepTable
    from freqcache_hf.errors import FreqCacheError
    from freqcache_hf.random_weights import has_random_weights

    options = prepared.options
    random_weights = has_random_weights(prepared.model.config)
    sink = JsonSink(options.json_file)
    try:
        sink.acquire()  # held for the whole run: a second run on the same file is refused
    except RunError as error:
        fail(str(error))
    table = None
    if table_out is not None:
        write = functools.partial(print, file=table_out, flush=True)
        table = StepTable(write, line_width(), options.compare, show_output=not random_weights)
        note = ", answers not shown (random weights)" if random_weights else ""
        write(f"freqcache run: strategy {options.strategy}, latency in ms{note}")
        table.header()
    records: list[dict[str, Any]] = []
    interrupted = False
    try:
        try:
            for record in run_frames(prepared, log):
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
    except (RunError, FreqCacheError) as error:
        fail(str(error))
    except OSError as error:  # a --save-masks folder that went away or filled up, ...
        fail(f"cannot write: {error.strerror or error} ({error.filename or ''})")
    finally:
        sink.close()
    if json_lines:
        print(json.dumps(summary), flush=True)
    if table_out is not None:
        print_summary(summary, random_weights, table_out)
    if interrupted:
        log(f"interrupted after {plural(len(records), 'step')}: the summary covers those")
        raise typer.Exit(INTERRUPTED)


def print_summary(summary: dict[str, Any], random_weights: bool, out: IO[str]) -> None:
    write = functools.partial(print, file=out)
    if not summary["steps"]:
        write(f"0 steps, strategy {summary['strategy']}" + (" (interrupted)" if summary.get("interrupted") else ""))
        return
    latency = summary["latency_ms"]
    write(
        f"{plural(summary['steps'], 'step')}, strategy {summary['strategy']}: mean reuse "
        f"{100 * summary['mean_reuse_ratio']:.1f}% of visual tokens, {summary['flushes']} flushes, "
        f"{summary['restarts']} restarts"
    )
    line = f"latency p50 {latency['p50']:.1f} ms, p95 {latency['p95']:.1f} ms"
    if "compare" in summary:
        compare = summary["compare"]
        line += (
            f"; vs stock: median speedup {compare['median_speedup']:.2f}x, "
            f"answers agree on {100 * compare['agreement']:.0f}% of steps"
        )
    write(line)
    if "compare" in summary and random_weights:
        write(textwrap.fill(f"({AGREEMENT_NOTE})", width=min(line_width(), 100)))


@app.command()
def strategies() -> None:
    """Print the valid cache strategies, one a line."""
    print_strategies(sys.stdout)


@app.command()
def bench(
    path: Annotated[Path, typer.Argument(metavar="PATH", help="A folder of frames, a video file or a saved dataset.")],
    strategies: Annotated[
        str, typer.Option(metavar="A,B,...", help="Comma-separated strategies (default: all registered).")
    ] = "",
    model: Annotated[
        Path | None, typer.Option(metavar="DIR", help="Checkpoint folder (default: the embedded mini model).")
    ] = None,
    instruction: Annotated[
        str, typer.Option("--instruction", "-i", metavar="TEXT", help="The navigation instruction.")
    ] = DEMO_INSTRUCTION,
    stride: Annotated[int, typer.Option(min=1, metavar="N", help="Use every N-th frame.")] = 1,
    max_steps: Annotated[int | None, typer.Option(min=1, metavar="N", help="Stop after this many steps.")] = None,
    repeat: Annotated[
        int, typer.Option(min=1, metavar="N", help="Run the episode N times; latency is the median.")
    ] = 1,
    max_new_tokens: Annotated[
        int, typer.Option(min=1, metavar="N", help="Tokens generated per step (fixed length).")
    ] = 4,
    flops_steps: Annotated[
        int | None, typer.Option(min=2, metavar="N", help="Steps replayed under the FLOP counter (default: all).")
    ] = None,
    settings: Annotated[
        list[str] | None, typer.Option("--set", metavar="KEY=VALUE", help="A setting of the FreqCache strategies.")
    ] = None,
    resize: Annotated[str, typer.Option(metavar="WxH", help="Resize frames first, or none.")] = RESIZE,
    prompt_template: Annotated[PromptTemplate, typer.Option(help="Prompt built each step.")] = (
        PromptTemplate.internnav
    ),
    history: Annotated[
        int | None, typer.Option(min=0, metavar="N", help="History frames per prompt (default 8; none with qwen).")
    ] = None,
    device: Annotated[str, typer.Option(metavar="DEVICE", help="auto, cpu, cuda or cuda:N.")] = "auto",
    out: Annotated[
        Path | None,
        typer.Option(metavar="DIR", help="Write bench.json, bench.csv, steps.csv and bench.png here (default: none)."),
    ] = None,
) -> None:
    """Compare strategies against full compute: reuse, speedup (none's step latency ÷ the strategy's,
    higher is faster), prefill FLOPs and fidelity per strategy."""
    if not path.exists():  # answered before the seconds of torch's import
        fail(f"{path} does not exist")
    from freqcache_hf.errors import FreqCacheError

    try:
        from freqcache_hf.cli.bench import BenchOptions, run_bench
        from freqcache_hf.selection import STRATEGIES

        names = [name.strip() for name in strategies.split(",") if name.strip()] or ["none", *STRATEGIES]
        options = BenchOptions(
            source=path, strategies=names, instruction=instruction, model=model, stride=stride, max_steps=max_steps,
            repeat=repeat, max_new_tokens=max_new_tokens, flops_steps=flops_steps, resize=parse_size(resize),
            prompt_template=prompt_template.value, history=history, device=device, out_dir=out,
            settings=parse_settings(settings or []),
        )  # fmt: skip
        results = run_bench(options, log)
    except (RunError, FreqCacheError) as error:
        fail(str(error))
    except OSError as error:
        fail(f"{error.strerror or error} ({error.filename or ''})")
    print_bench(results)
    if not results["steps"]:
        log("interrupted before every strategy finished a step: nothing to compare, no files written")
    elif out is None:
        log("no files written (--out DIR keeps bench.json, bench.csv, steps.csv and bench.png)")
    else:
        log(f"wrote {out / 'bench.json'}, {out / 'bench.csv'}, {out / 'steps.csv'}, {out / 'bench.png'}")
    if results["interrupted"]:
        log(f"interrupted after {plural(results['steps'], 'step')}: the table covers those")
        raise typer.Exit(INTERRUPTED)


def print_bench(results: dict[str, Any]) -> None:
    """``freqcache bench``'s table: a row per strategy (FLOPs ``–`` where they were not counted)."""
    from freqcache_hf.cli.table import means_caption

    if not results["steps"]:
        print("freqcache bench: 0 steps (interrupted)")
        return
    columns = ("strategy", "reuse", "speedup", "FLOPs", "KL mean", "KL max", "agree", "hidden cos", "analysis", "flush")
    cut = " (interrupted)" if results["interrupted"] else ""
    print(f"freqcache bench: {plural(results['steps'], 'step')}{cut}, {means_caption(results)}")
    print(f"({SPEEDUP_NOTE}, median over the steps; FLOPs: prefill FLOPs ÷ full compute's; analysis: ms)")
    print(" ".join(f"{name:>10}" if k else f"{name:<22}" for k, name in enumerate(columns)))
    for name, values in results["strategies"].items():
        flops = values["prefill_flops_ratio"]
        cells = [
            f"{values['mean_reuse']:.3f}", f"{values['speedup']:.2f}x", "–" if flops is None else f"{flops:.3f}",
            f"{values['kl_mean']:.2e}", f"{values['kl_max']:.2e}", f"{values['token_agreement']:.3f}",
            f"{values['hidden_cosine']:.4f}", f"{values['analysis_ms']:.2f}", str(values["flushes"]),
        ]  # fmt: skip
        print(" ".join([f"{name:<22}", *(f"{cell:>10}" for cell in cells)]))


@app.command("eval")
def eval_command(
    model: Annotated[
        Path | None, typer.Option(metavar="DIR", help="Policy checkpoint (default: the shipped policy).")
    ] = None,
    strategies: Annotated[
        str, typer.Option(metavar="A,B,...", help="Comma-separated strategies; none is always run first.")
    ] = "none,freqcache",
    episodes: Annotated[int, typer.Option(min=1, metavar="N", help="Episodes per strategy.")] = 20,
    split: Annotated[Split, typer.Option(help="Episode split (disjoint seeds).")] = "test",
    seed: Annotated[int, typer.Option(min=0, metavar="S", help="Index of the first episode in the split.")] = 0,
    max_steps: Annotated[int, typer.Option(min=1, metavar="N", help="Actions per episode before it ends.")] = 120,
    settings: Annotated[
        list[str] | None, typer.Option("--set", metavar="KEY=VALUE", help="A setting of the FreqCache strategies.")
    ] = None,
    blank: Annotated[bool, typer.Option(help="Show the policy grey frames (the control: vision must matter).")] = False,
    blank_current: Annotated[
        bool, typer.Option(help="Grey current view, real history frames (the control: history must not answer).")
    ] = False,
    history: Annotated[
        int | None,
        typer.Option(min=0, metavar="N", help="History frames per prompt (default: what the policy was trained with)."),
    ] = None,
    level: Annotated[
        int, typer.Option(metavar="L", help="0: goal alone; 1: distractors sharing neither colour nor kind; 2: both.")
    ] = 2,
    system2: Annotated[
        str, typer.Option(metavar="READER", help="answer (generated) or map (the map head; --strategies none only).")
    ] = "answer",
    pilot: Annotated[
        list[str] | None,
        typer.Option("--pilot", metavar="KEY=VALUE", help="A setting of System 1 (docs/navigation.md)."),
    ] = None,
    threads: Annotated[int, typer.Option(min=1, metavar="N", help="torch threads per process on a CPU.")] = 1,
    processes: Annotated[int, typer.Option(min=1, metavar="K", help="Split episodes across K processes.")] = 1,
    device: Annotated[
        str, typer.Option(metavar="DEVICE", help="cpu (default), auto (cuda if any), cuda or cuda:N.")
    ] = "cpu",
    json_file: Annotated[
        Path | None,
        typer.Option("--json", metavar="FILE", help="JSON lines: per episode, then per strategy (-: stdout)."),
    ] = None,
    out: Annotated[Path | None, typer.Option(metavar="DIR", help="Folder for eval.png and trajectory.png.")] = None,
) -> None:
    """Closed-loop navigation episodes in MiniWorld per strategy: SR, SPL, NE, OS, reuse, speedup
    (stock generate time ÷ the strategy's, higher is faster), System 2's answer agreement with full
    compute and ΔSR against none with a paired 95 % bootstrap interval."""
    from freqcache_hf.cli.evaluate import EvalOptions, check_eval_options

    options = EvalOptions(
        model=model, strategies=[s.strip() for s in strategies.split(",") if s.strip()], episodes=episodes,
        split=str(getattr(split, "value", split)), seed=seed, max_steps=max_steps, blank=blank, level=level,
        blank_current=blank_current, history=history,
        system2=system2, threads=threads, json_file=json_file, out_dir=out, device=device,
    )  # fmt: skip
    try:
        options.settings = parse_settings(settings or [])
        options.pilot = parse_settings(pilot or [], "--pilot")
        check_eval_options(options)
    except RunError as error:
        fail(str(error))
    from freqcache_hf.cli.evaluate import evaluate
    from freqcache_hf.errors import FreqCacheError

    try:
        interrupted = evaluate(options, processes)
    except (RunError, FreqCacheError) as error:
        fail(str(error))
    except OSError as error:  # an --out folder that went away or filled up, ...
        fail(f"cannot write: {error.strerror or error} ({error.filename or ''})")
    if interrupted:
        log("interrupted: the table, the summaries and the figures cover the episodes finished")
        raise typer.Exit(INTERRUPTED)


@app.command("tiny-model")
def tiny_model(
    directory: Annotated[Path, typer.Argument(help="Where to write the checkpoint folder.")],
    size: Annotated[Size, typer.Option(help="tiny (tests), mini (run's model), policy (untrained).")] = Size.tiny,
    seed: Annotated[int, typer.Option(metavar="S", help="Weight seed.")] = 0,
    qwen_ids: Annotated[
        bool,
        typer.Option(
            "--qwen-ids",
            help="Special tokens at Qwen2.5-VL's own ids (<|image_pad|> 151655, ...) and its 151,936-token "
            "vocabulary, for code that hard-codes them, as InternNav's does (tiny: 78 MB).",
        ),
    ] = False,
) -> None:
    """Write an embedded random Qwen2.5-VL checkpoint (config, weights, tokenizer, processor); its
    config.json says the weights are random."""
    from freqcache_hf.cli.checks import check_output_dir

    if qwen_ids and size == Size.policy:
        fail("--qwen-ids is for --size tiny or mini: a policy's tokenizer and its answer words are its own")
    try:
        check_output_dir(directory, "DIRECTORY")
    except RunError as error:
        fail(str(error))
    if directory.exists() and any(directory.iterdir()):
        fail(f"{directory} exists and is not empty")
    if size == Size.policy:  # the navigation harness's policy: its tokenizer knows the task's words
        from freqcache_nav.checkpoint import save_untrained_policy

        print(save_untrained_policy(directory, seed=seed))
        return
    from freqcache_hf.checkpoints import save_tiny_model

    print(save_tiny_model(directory, size=size.value, seed=seed, qwen_ids=qwen_ids))


@app.command()
def version() -> None:
    """Print the installed freqcache-hf version."""
    from freqcache_hf import __version__

    print(__version__)


def main() -> None:
    """Console-script entry point: usage errors too are one line ``error: …``, exit code 2."""
    command = typer.main.get_command(app)
    args = sys.argv[1:] or ["--help"]
    try:
        # Without standalone mode, a command's typer.Exit comes back as the return value.
        code = command.main(args, prog_name="freqcache", standalone_mode=False)
    except TyperException as error:  # Typer's usage errors (unknown option, bad value, ...)
        print(f"error: {error.format_message()}", file=sys.stderr)
        sys.exit(USAGE_ERROR)
    except typer.Exit as error:
        sys.exit(error.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        sys.exit(INTERRUPTED)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
