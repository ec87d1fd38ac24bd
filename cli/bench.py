"""``freqcache bench``: strategies side by side against full compute, on the same frames and weights.

Each step computes the stock (full) reference once — it is also the ``none`` strategy's timed run
— then every other strategy from its own session on the same model (one controller each, see
``freqcache_hf.make_controller``), interleaved. Fidelity is measured against
the reference: KL divergence of the first generated token's distribution and agreement of the
generated tokens (no hidden states are asked for: a call that asks for them decodes undrafted),
and each strategy's tokens decoded per decode pass. The prefill FLOPs of
each strategy are counted (torch's FLOP counter) on a replay of the first ``flops_steps`` steps
(all by default), outside the timed runs.
"""

from __future__ import annotations

import csv
import json
import statistics
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from freqcache_cli.checks import Arm, RunError, check_output_dir, parse_arms
from freqcache_cli.runner import (
    DEFAULT_RESIZE,
    RunOptions,
    check_options,
    load_model,
    processor_inputs,
    select_frames,
)
from freqcache_hf.errors import FreqCacheError
from freqcache_hf.names import NO_STRATEGY


@dataclass
class BenchOptions:
    source: Path
    strategies: list[str]
    instruction: str
    model: Path | None = None
    stride: int = 1
    max_steps: int | None = None
    repeat: int = 1
    max_new_tokens: int = 4
    flops_steps: int | None = None  # steps replayed under the FLOP counter; None: all
    resize: tuple[int, int] | None = DEFAULT_RESIZE
    prompt_template: str = "internnav"
    history: int | None = None  # None: 8 with history-capable templates, 0 with qwen
    device: str = "auto"
    out_dir: Path | None = None  # None: the table only, no files
    settings: dict[str, Any] = field(default_factory=dict)  # ``--set``: KEY or STRATEGY.KEY -> value

    def run_options(self) -> RunOptions:
        """The model, input and prompt part, checked as ``freqcache run`` checks them."""
        return RunOptions(source=self.source, instruction=self.instruction, model=self.model, strategy=NO_STRATEGY,
                          max_new_tokens=self.max_new_tokens, device=self.device, resize=self.resize,
                          prompt_template=self.prompt_template, history=self.history)  # fmt: skip

    def check(self) -> tuple[RunOptions, dict[str, Arm]]:
        """Every check that needs no model; returns the checked run options and the arms (none
        first)."""
        arms = parse_arms([NO_STRATEGY, *self.strategies], self.settings)
        check_output_dir(self.out_dir, "--out")
        run_options = self.run_options()
        check_options(run_options)
        return run_options, arms


def fidelity(reference: Any, output: Any, prompt_length: int) -> dict[str, float]:
    """KL(reference || output) of the first generated token, and token agreement. (No hidden
    states are asked for: a call that asks for them decodes undrafted.)"""
    import torch

    log_p = torch.log_softmax(reference.logits[0][0].double(), dim=-1)
    log_q = torch.log_softmax(output.logits[0][0].double(), dim=-1)
    kl = float((log_p.exp() * (log_p - log_q)).sum())
    ref_tokens = reference.sequences[0, prompt_length:]
    out_tokens = output.sequences[0, prompt_length:]
    n = min(len(ref_tokens), len(out_tokens))
    agreement = float((ref_tokens[:n] == out_tokens[:n]).float().mean()) if n else 1.0
    return {"kl": max(kl, 0.0), "agreement": agreement}


@dataclass
class Prepared:
    """A bench whose frames, model and arms are ready: the arms (``none`` first), the frames'
    names and each step's processor inputs, one controller per arm but ``none`` (the stock model
    itself), the generate settings."""

    arms: dict[str, Arm]
    frames: list[str]
    inputs: list[Any]
    model: Any
    checkpoint: Path
    controllers: dict[str, Any]
    gen: dict[str, Any]


def prepare(options: BenchOptions, log: Callable[[str], None]) -> Prepared:
    """Check the options, read the frames, load the model and build the arms, raising RunError."""
    from freqcache_cli.frames import open_source
    from freqcache_hf.prompts import step_prompts

    run_options, arms = options.check()
    source = open_source(options.source, log)
    log(f"input: {source.description}")
    frames = list(select_frames(source, options.stride, options.max_steps, options.resize))
    if not frames:
        raise RunError(f"no readable frame in {options.source}")
    model, processor, checkpoint = load_model(run_options, log)
    try:
        controllers = {name: arm.controller(model, checkpoint) for name, arm in arms.items() if name != NO_STRATEGY}
    except FreqCacheError as error:
        raise RunError(str(error)) from error
    gen = {"max_new_tokens": options.max_new_tokens, "min_new_tokens": options.max_new_tokens, "do_sample": False,
           "output_logits": True, "return_dict_in_generate": True}  # fmt: skip
    prompts = step_prompts(options.prompt_template, options.instruction, run_options.num_history)
    inputs = [processor_inputs(processor, *prompts.step(image), {}).to(model.device) for _, image in frames]
    return Prepared(arms, [name for name, _ in frames], inputs, model, checkpoint, controllers, gen)


def run_bench(options: BenchOptions, log: Callable[[str], None]) -> dict[str, Any]:
    """Run the benchmark and write JSON, CSV and PNG into ``options.out_dir``; return the results.
    Ctrl-C ends it early: the results cover the steps every arm finished (``interrupted``), and
    the prefill FLOPs are left uncounted (None) unless their replay was done."""
    bench = prepare(options, log)
    warm_up(bench)
    rows, interrupted = timed_steps(bench, options.repeat, log)
    flops = None
    if rows and not interrupted:
        replay = {name: bench.arms[name].controller(bench.model, bench.checkpoint) for name in bench.controllers}
        try:
            flops = count_prefill_flops(bench.model, bench.checkpoint, replay, bench.inputs[: options.flops_steps],
                                        bench.gen, log)  # fmt: skip
        except KeyboardInterrupt:
            interrupted = True
    results = summarise_bench(list(bench.arms), rows, flops, interrupted)
    if options.out_dir is not None and rows:
        write_outputs(options.out_dir, results, rows)
    return results


def warm_up(bench: Prepared) -> None:
    """One untimed call of every arm on the first step's prompt, then forgotten: otherwise the first
    arm timed pays for what the process does once (allocations, kernel and dispatch caches) and
    every other arm reads as faster than it is."""
    bench.model.generate(**bench.inputs[0], **bench.gen)
    for controller in bench.controllers.values():
        controller.generate(**bench.inputs[0], **bench.gen)
        controller.reset()


def timed_steps(bench: Prepared, repeat: int, log: Callable[[str], None]) -> tuple[list[dict[str, Any]], bool]:
    """Every arm on every step, ``repeat`` times: the rows of the first run, each with its step's
    median latency over the runs, and whether Ctrl-C cut it short (a step cut short gives
    nothing, so the rows cover the steps every arm finished in the first run)."""
    latency: dict[tuple[str, int], list[float]] = {}
    rows: list[dict[str, Any]] = []
    interrupted = False
    try:
        for run in range(repeat):
            for controller in bench.controllers.values():
                controller.reset()
            for step in range(len(bench.inputs)):
                step_rows, step_latency = one_step(bench, step)  # a step Ctrl-C cuts gives nothing
                rows += step_rows if run == 0 else []
                for key, ms in step_latency.items():
                    latency.setdefault(key, []).append(ms)
                log(f"step {step} ({bench.frames[step]}) done")
    except KeyboardInterrupt:
        interrupted = True
    for row in rows:
        row["latency_ms"] = statistics.median(latency[row["strategy"], row["step"]])
    return rows, interrupted


def one_step(bench: Prepared, step: int) -> tuple[list[dict[str, Any]], dict[tuple[str, int], float]]:
    """Step ``step`` by every arm, none first (its output is the reference of the others'
    fidelity): the arms' rows and their latencies."""
    from freqcache_hf.timing import timed_call

    inputs, model, device = bench.inputs[step], bench.model, bench.model.device
    prompt_length = inputs["input_ids"].shape[1]
    reference, ms = timed_call(lambda: model.generate(**inputs, **bench.gen), device)
    latency = {(NO_STRATEGY, step): ms}
    n_tokens = int((inputs["input_ids"] == model.config.image_token_id).sum())  # every image
    n_answer = int(reference.sequences.shape[1] - prompt_length)
    rows = [{"strategy": NO_STRATEGY, "step": step, "frame": bench.frames[step], "n_tokens": n_tokens, "n_reused": 0,
             "reuse_ratio": 0.0, "n_recomputed": None, "flushed": False, "analysis_ms": 0.0,
             "n_answer": n_answer, "n_decoded": n_answer, "decode_passes": n_answer, "n_drafted": 0, "n_accepted": 0,
             **fidelity(reference, reference, prompt_length)}]  # fmt: skip
    for name, controller in bench.controllers.items():
        output, latency[name, step] = timed_call(lambda c=controller: c.generate(**inputs, **bench.gen), device)
        record = controller.last_step
        rows.append({
            "strategy": name, "step": step, "frame": bench.frames[step], "n_tokens": record.n_tokens,
            "n_reused": record.n_reused, "reuse_ratio": record.reuse_ratio, "n_recomputed": record.n_recomputed,
            "flushed": record.flushed, "analysis_ms": record.latency_ms["analysis"], "n_answer": record.n_answer,
            "n_decoded": record.n_decoded, "decode_passes": record.decode_passes, "n_drafted": record.n_drafted,
            "n_accepted": record.n_accepted,
            **fidelity(reference, output, prompt_length),
        })  # fmt: skip
    return rows, latency


def count_prefill_flops(
    model: Any,
    checkpoint: Path,
    replay: dict[str, Any],
    steps: list[Any],
    gen: dict,
    log: Callable[[str], None] = lambda _: None,
) -> dict[str, float]:
    """Mean over ``steps`` (the first, a full recompute, left out) of each strategy's prefill
    FLOPs divided by a full prefill's; ``replay`` holds a fresh controller per strategy. The
    counter makes a step several times slower, so each replayed step is logged."""
    from contextlib import ExitStack

    from freqcache_hf import make_controller
    from freqcache_hf.config import Settings

    full = make_controller(model, Settings.parse("freqcache"), checkpoint)
    ratios: dict[str, list[float]] = {name: [] for name in replay}
    log(f"counting prefill FLOPs: replaying {len(steps)} step(s) for {len(replay) + 1} runs each (untimed)")
    with ExitStack() as counting:
        for controller in [full, *replay.values()]:
            counting.enter_context(controller.counting_flops())
        for step, inputs in enumerate(steps):
            full.reset()
            full.generate(**inputs, **gen)
            for name, controller in replay.items():
                controller.generate(**inputs, **gen)
                ratios[name].append(controller.last_step.prefill_flops / full.last_step.prefill_flops)
            log(f"FLOPs replay: step {step + 1}/{len(steps)} done")
    # The stock prefill is the full one (the engine's full prefill is the reference of the ratio).
    return {NO_STRATEGY: 1.0, **{name: statistics.mean(values[1:] or values) for name, values in ratios.items()}}


def summarise_bench(
    names: list[str], rows: list[dict[str, Any]], flops: dict[str, float] | None, interrupted: bool = False
) -> dict[str, Any]:
    """Per strategy: reuse, latency ratio against none, FLOPs ratio (None: not counted), fidelity
    and analysis cost. Step 0 (a full recompute for every strategy) is left out of the means."""
    by_step = {(row["strategy"], row["step"]): row for row in rows}
    steps = sorted({row["step"] for row in rows})
    if not steps:  # cut short before every arm finished one step
        return {"steps": 0, "measured_steps": None, "strategies": {}, "interrupted": interrupted}
    measured = steps[1:] or steps  # one step only: step 0 is all there is
    summary: dict[str, Any] = {"steps": len(steps), "measured_steps": [measured[0], measured[-1]], "strategies": {},
                               "interrupted": interrupted}  # fmt: skip
    for name in names:
        mine = [by_step[(name, step)] for step in measured]
        none = [by_step[(NO_STRATEGY, step)] for step in measured]
        speedup = statistics.median(n["latency_ms"] / r["latency_ms"] for n, r in zip(none, mine, strict=True))
        summary["strategies"][name] = {
            "mean_reuse": statistics.mean(r["reuse_ratio"] for r in mine),
            "speedup": speedup,  # none's latency ÷ the strategy's, as eval's and run --compare's speedup
            "median_latency_ms": statistics.median(r["latency_ms"] for r in mine),
            "prefill_flops_ratio": None if flops is None else flops[name],
            "kl_mean": statistics.mean(r["kl"] for r in mine),
            "kl_max": max(r["kl"] for r in mine),
            "token_agreement": statistics.mean(r["agreement"] for r in mine),
            "analysis_ms": statistics.median(r["analysis_ms"] for r in mine),
            "tokens_per_pass": sum(r["n_decoded"] for r in mine) / max(1, sum(r["decode_passes"] for r in mine)),
            "flushes": sum(1 for r in mine if r["flushed"]),
        }
    return summary


def write_outputs(out_dir: Path, results: dict[str, Any], rows: list[dict[str, Any]]) -> None:
    from freqcache_cli.figures import bench_figure

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "bench.json").write_text(json.dumps({"summary": results, "steps": rows}, indent=1))
    with (out_dir / "bench.csv").open("w", newline="") as handle:
        fields = ["strategy", *next(iter(results["strategies"].values())).keys()]
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        for name, values in results["strategies"].items():
            writer.writerow({"strategy": name, **values})
    with (out_dir / "steps.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0].keys()))
        writer.writeheader()
        writer.writerows(rows)
    bench_figure(results, rows).save(out_dir / "bench.png")


def print_bench(results: dict[str, Any], out_dir: Path | None) -> None:
    """``freqcache bench``'s table, a row per strategy (FLOPs ``–`` where they were not counted),
    and on stderr which files it wrote and whether Ctrl-C cut it short."""
    from freqcache_cli.errors import log
    from freqcache_cli.table import SPEEDUP_NOTE, means_caption, plural

    if not results["steps"]:
        print("freqcache bench: 0 steps (interrupted)")
        log("interrupted before every strategy finished a step: nothing to compare, no files written")
        return
    columns = ("strategy", "reuse", "speedup", "FLOPs", "KL mean", "KL max", "agree", "analysis",
               "tok/pass", "flush")  # fmt: skip
    cut = " (interrupted)" if results["interrupted"] else ""
    print(f"freqcache bench: {plural(results['steps'], 'step')}{cut}, {means_caption(results)}")
    print(f"({SPEEDUP_NOTE}, median over the steps; FLOPs: prefill FLOPs ÷ full compute's; analysis: ms; "
          "tok/pass: tokens decoded per decode pass, above 1 where drafts were kept)")  # fmt: skip
    print(" ".join(f"{name:>10}" if k else f"{name:<22}" for k, name in enumerate(columns)))
    for name, values in results["strategies"].items():
        flops = values["prefill_flops_ratio"]
        cells = [
            f"{values['mean_reuse']:.3f}", f"{values['speedup']:.2f}x", "–" if flops is None else f"{flops:.3f}",
            f"{values['kl_mean']:.2e}", f"{values['kl_max']:.2e}", f"{values['token_agreement']:.3f}",
            f"{values['analysis_ms']:.2f}", f"{values['tokens_per_pass']:.2f}",
            str(values["flushes"]),
        ]  # fmt: skip
        print(" ".join([f"{name:<22}", *(f"{cell:>10}" for cell in cells)]))
    if out_dir is None:
        log("no files written (--out DIR keeps bench.json, bench.csv, steps.csv and bench.png)")
    else:
        log(
            f"wrote {out_dir / 'bench.json'}, {out_dir / 'bench.csv'}, {out_dir / 'steps.csv'}, {out_dir / 'bench.png'}"
        )
    if results["interrupted"]:
        log(f"interrupted after {plural(results['steps'], 'step')}: the table covers those")
