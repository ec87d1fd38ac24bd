"""The ``freqcache`` command line: it routes each command to the module that does its work.

``run`` (:mod:`freqcache_cli.runner`: instruction-plus-video inference with per-step reuse and
latency), ``bench`` (:mod:`freqcache_cli.bench`: strategies side by side), ``eval``
(:mod:`freqcache_cli.evaluate`: closed-loop navigation), ``strategies``, ``tiny-model`` and
``version``. Data goes to stdout (the table, or JSON lines); notes and warnings go to stderr. Bad
input, a usage error included, is one line ``error: …`` on stderr and exit code 2
(:mod:`freqcache_cli.errors`).
"""

from __future__ import annotations

import sys

import typer
from typer.exceptions import TyperException

from freqcache_cli import options as o
from freqcache_cli.checks import parse_settings, parse_size
from freqcache_cli.errors import INTERRUPTED, USAGE_ERROR, fail, log, one_line_errors, say_notes_once
from freqcache_cli.runner import DEFAULT_RESIZE
from freqcache_hf.bundled import DEMO_FRAMES

app = typer.Typer(
    help="FreqCache for Qwen2.5-VL navigation models.", pretty_exceptions_enable=False,
    rich_markup_mode=None, add_completion=False,
)  # fmt: skip

RESIZE = "x".join(map(str, DEFAULT_RESIZE))  # InternVLA-N1's frame size, 384x384
DEMO_INSTRUCTION = "Walk along the corridor and stop at the second door on the left."


@app.callback()
def start() -> None:
    """Every command: the library's notes said once each, as ``note:`` lines."""
    say_notes_once()


def print_strategies() -> None:
    from freqcache_hf.selection import strategy_names

    for name in strategy_names():
        print(name)


@app.command()
def run(
    path: o.OptionalFramesPath = None, demo: o.Demo = False, instruction: o.Instruction = "",
    model: o.Checkpoint = None, strategy: o.Strategy = "freqcache", list_strategies: o.ListStrategies = False,
    settings: o.Sets = None, alpha_max: o.AlphaMax = None, alpha_min: o.AlphaMin = None, stride: o.Stride = 1,
    max_steps: o.MaxSteps = None, max_new_tokens: o.AnswerLength = 8, device: o.Device = "auto",
    dtype: o.Dtype = o.DType.float32, resize: o.Resize = RESIZE, min_pixels: o.MinPixels = None,
    max_pixels: o.MaxPixels = None, prompt_template: o.Template = o.PromptTemplate.internnav,
    history: o.History = None, json_file: o.Json = None, output_format: o.Format = o.OutputFormat.table,
    compare: o.Compare = False, save_masks: o.Masks = None,
) -> None:  # fmt: skip
    """Run instruction-plus-video inference and print each step's reuse and latency (with --demo:
    the 12 bundled frames of an office walk, and a corridor instruction)."""
    if list_strategies:
        print_strategies()
        return
    if path is not None and demo:
        fail("give PATH or --demo, not both")
    if path is None and not demo:
        fail("missing PATH: a folder of frames, a video file or a saved dataset (or --demo for the bundled frames)")
    from freqcache_cli.jsonl import STDOUT
    from freqcache_cli.runner import RunOptions, prepare, run_steps

    to_stdout = json_file == STDOUT
    with one_line_errors():  # the model cache folder, a checkpoint file that cannot be read, ...
        overrides = parse_settings(settings or [])
        overrides.update({k: v for k, v in (("alpha_max", alpha_max), ("alpha_min", alpha_min)) if v is not None})
        options = RunOptions(
            source=DEMO_FRAMES if demo else path, instruction=instruction or (DEMO_INSTRUCTION if demo else ""),
            model=model, strategy=strategy, settings=overrides, stride=stride, max_steps=max_steps,
            max_new_tokens=max_new_tokens, device=device, dtype=dtype.value, resize=parse_size(resize),
            min_pixels=min_pixels, max_pixels=max_pixels, prompt_template=prompt_template.value, history=history,
            compare=compare, save_masks=save_masks, json_file=None if to_stdout else json_file,
        )  # fmt: skip
        prepared = prepare(options, log)
    # --json -: the JSON lines are stdout, and the table, if any, goes to stderr
    table_out = None if output_format == o.OutputFormat.json else sys.stderr if to_stdout else sys.stdout
    run_steps(prepared, table_out, json_lines=to_stdout or output_format == o.OutputFormat.json)


@app.command()
def strategies() -> None:
    """Print the valid cache strategies, one a line."""
    print_strategies()


@app.command()
def bench(
    path: o.FramesPath, strategies: o.Strategies = "", model: o.Checkpoint = None,
    instruction: o.Instruction = DEMO_INSTRUCTION, stride: o.Stride = 1, max_steps: o.MaxSteps = None,
    repeat: o.Repeat = 1, max_new_tokens: o.AnswerLength = 4, flops_steps: o.FlopSteps = None,
    settings: o.Sets = None, resize: o.Resize = RESIZE, prompt_template: o.Template = o.PromptTemplate.internnav,
    history: o.History = None, device: o.Device = "auto", out: o.BenchOut = None,
) -> None:  # fmt: skip
    """Compare strategies against full compute (default: all registered): reuse, speedup (none's
    step latency ÷ the strategy's, higher is faster), prefill FLOPs and fidelity per strategy."""
    if not path.exists():  # answered before the seconds of torch's import
        fail(f"{path} does not exist")
    with one_line_errors():
        from freqcache_cli.bench import BenchOptions, print_bench, run_bench
        from freqcache_hf.selection import STRATEGIES

        names = [name.strip() for name in strategies.split(",") if name.strip()] or ["none", *STRATEGIES]
        options = BenchOptions(
            source=path, strategies=names, instruction=instruction, model=model, stride=stride, max_steps=max_steps,
            repeat=repeat, max_new_tokens=max_new_tokens, flops_steps=flops_steps, resize=parse_size(resize),
            prompt_template=prompt_template.value, history=history, device=device, out_dir=out,
            settings=parse_settings(settings or []),
        )  # fmt: skip
        results = run_bench(options, log)
    print_bench(results, out)
    if results["interrupted"]:
        raise typer.Exit(INTERRUPTED)


@app.command("eval")
def eval_command(
    model: o.Policy = None, strategies: o.Strategies = "none,freqcache", episodes: o.Episodes = 20,
    split: o.EpisodeSplit = o.Split.test, seed: o.FirstEpisode = 0, max_steps: o.Actions = 120,
    settings: o.Sets = None, blank: o.Blank = False, blank_current: o.BlankCurrent = False,
    history: o.PolicyHistory = None, level: o.Level = 2, system2: o.Reader = "answer", pilot: o.Pilot = None,
    threads: o.Threads = 1, processes: o.Processes = 1, device: o.EvalDevice = "cpu", json_file: o.Json = None,
    out: o.EvalOut = None, server: o.Server = None, server_token_file: o.ServerTokenFile = None,
) -> None:  # fmt: skip
    """Closed-loop navigation episodes in MiniWorld per strategy (none is always run first): SR,
    SPL, NE, OS, reuse, speedup (stock generate time ÷ the strategy's, higher is faster), System
    2's answer agreement with full compute and ΔSR against none with a paired 95 % bootstrap interval."""
    from freqcache_cli.evaluate import EvalOptions, check_eval_options, evaluate

    options = EvalOptions(
        model=model, strategies=[s.strip() for s in strategies.split(",") if s.strip()], episodes=episodes,
        split=str(getattr(split, "value", split)), seed=seed, max_steps=max_steps, blank=blank, level=level,
        blank_current=blank_current, history=history,
        system2=system2, threads=threads, json_file=json_file, out_dir=out, device=device, server=server,
    )  # fmt: skip
    with one_line_errors():
        options.settings = parse_settings(settings or [])
        options.pilot = parse_settings(pilot or [], "--pilot")
        if server_token_file is not None:
            from freqcache_cli.checks import read_token

            options.server_token = read_token(server_token_file, "--server-token-file")
        check_eval_options(options)
    with one_line_errors("cannot write: "):  # an --out folder that went away or filled up, ...
        interrupted = evaluate(options, processes)
    if interrupted:
        log("interrupted: the table, the summaries and the figures cover the episodes finished")
        raise typer.Exit(INTERRUPTED)


@app.command()
def serve(
    model: o.ServeCheckpoint = None, strategy: o.Strategy = "freqcache", settings: o.Sets = None,
    host: o.Host = "127.0.0.1", port: o.Port = 8000, token_file: o.TokenFile = None, insecure: o.Insecure = False,
    memory_budget: o.MemoryBudget = "8GiB", max_sessions: o.MaxSessions = 256, queue_size: o.QueueSize = 32,
    timeout: o.Timeout = 60.0, max_body: o.MaxBody = "32MiB", max_images: o.MaxImages = 16,
    max_tokens: o.MaxTokens = 128, max_logprobs: o.MaxLogprobs = 20, model_name: o.ModelName = "freqcache",
    instruction: o.ServeInstruction = DEMO_INSTRUCTION, history: o.ServeHistory = 8, replica: o.Replica = None,
    device: o.Device = "auto",
    dtype: o.Dtype = o.DType.float32,
) -> None:  # fmt: skip
    """Serve the model to a fleet: OpenAI's POST /v1/chat/completions and InternNav's POST /eval_dual,
    one FreqCache session per robot, all within one memory budget (docs/serve.md)."""
    with one_line_errors():
        from freqcache_cli.checks import read_token
        from freqcache_cli.serve import ServedModel, parse_bytes
        from freqcache_cli.serve import serve as start
        from freqcache_serve.settings import ServeSettings

        served = ServedModel(model, strategy, parse_settings(settings or []), dtype.value, device)
        token = read_token(token_file, "--token-file") if token_file else None
        serve_settings = ServeSettings(
            host=host, port=port, token=token, insecure=insecure,
            memory_budget=parse_bytes(memory_budget, "--memory-budget"), max_sessions=max_sessions,
            queue_size=queue_size, timeout_s=timeout, max_body_bytes=parse_bytes(max_body, "--max-body"),
            max_images=max_images, max_tokens=max_tokens, max_logprobs=max_logprobs, model_name=model_name,
            instruction=instruction, num_history=history, replica=replica,
        )  # fmt: skip
        start(serve_settings, served, log)


@app.command("tiny-model")
def tiny_model(
    directory: o.Directory, size: o.ModelSize = o.Size.tiny, seed: o.Seed = 0, qwen_ids: o.QwenIds = False
) -> None:
    """Write an embedded random Qwen2.5-VL checkpoint (config, weights, tokenizer, processor); its
    config.json says the weights are random."""
    from freqcache_cli.checks import check_output_dir

    if qwen_ids and size == o.Size.policy:
        fail("--qwen-ids is for --size tiny or mini: a policy's tokenizer and its answer words are its own")
    with one_line_errors():
        check_output_dir(directory, "DIRECTORY")
    if directory.exists() and any(directory.iterdir()):
        fail(f"{directory} exists and is not empty")
    if size == o.Size.policy:  # the navigation harness's policy: its tokenizer knows the task's words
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
