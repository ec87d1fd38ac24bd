"""``freqcache eval``: closed-loop navigation episodes per strategy, on the same episodes and weights.

Every strategy drives the same episodes of a split (MiniWorld, ``freqcache_nav``) with the
same policy weights, one controller per strategy on one model (as ``freqcache bench`` does).
The policy is System 2 (``freqcache_nav.policy``: where the goal is in the view, generated under the
strategy) and a scripted System 1 (``freqcache_nav.pilot``: the action from that answer). At each step
of a strategy other than ``none`` the stock model also answers the strategy's own observation:
that gives the answer agreement and, timed around both calls in the same step, the latency
ratio. ``--system2 map`` reads the goal map's head instead of the generated answer (full compute
only: reused tokens have no hidden state). Episodes are split across processes with accelerate
(``split_between_processes``, ``gather_object``); each process has its own MiniWorld, as
MiniWorld allows one per process.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from freqcache_hf.cli.checks import (
    Arm,
    RunError,
    check_checkpoint,
    check_output_dir,
    check_output_file,
    parse_arms,
    parse_device,
)
from freqcache_hf.names import NO_STRATEGY
from freqcache_nav.bundled import DEFAULT_POLICY

SPLITS = ("train", "val", "test")
READERS = ("answer", "map")  # System 2's generated answer, or its goal map's head


def default_policy_dir() -> Path:
    """The policy trained by ``scripts/train_policy.py``, shipped in the package."""
    return DEFAULT_POLICY


@dataclass
class EvalOptions:
    """Everything ``freqcache eval`` was asked for."""

    model: Path | None = None
    strategies: list[str] = field(default_factory=lambda: [NO_STRATEGY, "freqcache"])
    episodes: int = 20
    split: str = "test"
    seed: int = 0  # the first episode's index in the split; episodes seed .. seed + episodes - 1
    max_steps: int = 120  # the expert needs up to 79 on 60 test episodes
    settings: dict[str, Any] = field(default_factory=dict)  # ``--set``: KEY or STRATEGY.KEY -> value
    blank: bool = False
    blank_current: bool = False  # the current view grey, history frames real
    history: int | None = None  # history frames per prompt; None: the most the policy was trained with
    level: int = 2
    system2: str = "answer"
    pilot: dict[str, Any] = field(default_factory=dict)  # System 1's settings (PilotSettings)
    threads: int = 1  # torch threads per process on a CPU
    json_file: Path | None = None
    out_dir: Path | None = None
    device: str = "cpu"

    @property
    def arms(self) -> dict[str, Arm]:
        """The arms by label, ``none`` first (the reference of ΔSR and of the speedup), each once,
        with their settings (``--set``, checked by ``check_eval_options``)."""
        return parse_arms([NO_STRATEGY, *self.strategies], self.settings)

    @property
    def names(self) -> list[str]:
        return list(self.arms)

    @property
    def model_dir(self) -> Path:
        return self.model if self.model is not None else default_policy_dir()

    @property
    def prompt(self) -> tuple[str, int]:
        """System 2's prompt and history frames: the policy's own prompt, ``history`` frames (by
        default the most it was trained with)."""
        from freqcache_nav.policy import policy_prompt

        prompt, trained = policy_prompt(self.model_dir)
        return prompt, trained if self.history is None else self.history


def check_eval_options(options: EvalOptions) -> None:
    """Every check that needs neither the model nor MiniWorld."""
    from freqcache_hf.errors import FreqCacheError
    from freqcache_nav.pilot import PilotSettings
    from freqcache_nav.task import LEVELS, SPLIT_SIZES

    if options.split not in SPLITS:
        raise RunError(f"unknown --split {options.split!r}; choose one of: {', '.join(SPLITS)}")
    if options.level not in LEVELS:
        raise RunError(f"unknown --level {options.level}; choose one of: {', '.join(map(str, LEVELS))}")
    if options.system2 not in READERS:
        raise RunError(f"unknown --system2 {options.system2!r}; choose one of: {', '.join(READERS)}")
    if options.system2 == "map" and len(options.names) > 1:
        raise RunError(
            "--system2 map reads hidden states that reused tokens do not have: run it with --strategies none"
        )
    if options.threads < 1:
        raise RunError(f"--threads must be at least 1, not {options.threads}")
    try:
        PilotSettings(**options.pilot)
    except TypeError:
        raise RunError(
            f"unknown --pilot setting in {options.pilot}; known: {', '.join(PilotSettings.__annotations__)}"
        ) from None
    except FreqCacheError as error:
        raise RunError(str(error)) from None
    if options.episodes < 1 or options.max_steps < 1 or options.seed < 0:
        raise RunError("--episodes and --max-steps must be at least 1, --seed at least 0")
    size = SPLIT_SIZES[options.split]
    if options.seed + options.episodes > size:  # make_episode refuses an index past the split's end
        last = options.seed + options.episodes - 1
        raise RunError(
            f"--seed {options.seed} --episodes {options.episodes} asks for episodes {options.seed}..{last}, but "
            f"split {options.split!r} has episodes 0..{size - 1}"
        )
    options.arms  # noqa: B018  (parsing the arms checks them)
    if options.model is None and not (default_policy_dir() / "config.json").is_file():
        raise RunError(f"the shipped policy is missing ({default_policy_dir()}); pass --model DIR")
    check_checkpoint(options.model_dir)
    check_history(options)
    if is_main_process():  # the only process that writes it (under accelerate, rank 0 holds its lock)
        check_output_file(options.json_file, "--json")
    check_output_dir(options.out_dir, "--out")
    options.device = parse_device(options.device)


def check_history(options: EvalOptions) -> None:
    """``--history`` within what the policy was trained with, and one blank control at a time."""
    from freqcache_nav.policy import policy_prompt

    if options.blank and options.blank_current:
        raise RunError("--blank greys every frame and --blank-current the current view only: give one")
    prompt, trained = policy_prompt(options.model_dir)
    if options.history is not None and options.history > trained:
        seen = "no history frames" if prompt == "goal" else f"up to {trained} history frames"
        raise RunError(f"--history {options.history}: the policy in {options.model_dir} was trained with {seen}")
    if options.blank_current and options.prompt[1] == 0:
        raise RunError("--blank-current needs history frames (--history 1 or more): without them it is --blank")


@dataclass
class Loaded:
    """The model, its processor, one controller per strategy, System 2 (its step inputs and its
    answer) and, for ``--system2 map``, the map head's reader."""

    model: Any
    processor: Any
    controllers: dict[str, Any]
    system2: Any
    map_reader: Any = None


def load(options: EvalOptions) -> Loaded:
    from transformers import AutoModelForImageTextToText, AutoProcessor

    from freqcache_hf.cli.runner import load_error
    from freqcache_hf.errors import FreqCacheError
    from freqcache_nav.policy import MapHeadReader, System2, answer_token_ids, load_map_head
    from freqcache_nav.world import TOKEN_GRID

    path = options.model_dir
    try:
        model = AutoModelForImageTextToText.from_pretrained(path).to(options.device).eval()
        processor = AutoProcessor.from_pretrained(path)
        answer_token_ids(processor.tokenizer, TOKEN_GRID)  # a policy's answers, before any step
        controllers = {name: arm.controller(model, path) for name, arm in options.arms.items() if name != NO_STRATEGY}
        map_reader = None
        if options.system2 == "map":
            head = load_map_head(path, model.config.get_text_config().hidden_size)
            image_token = processor.tokenizer.convert_tokens_to_ids(processor.image_token)
            map_reader = MapHeadReader(model, head, image_token)
    except FreqCacheError as error:
        raise RunError(str(error)) from error
    except Exception as error:  # files present but damaged: Transformers' or safetensors' own error
        raise RunError(load_error(path, error)) from error
    prompt, history = options.prompt
    system2 = System2(model, processor, options.blank, prompt, history, options.blank_current)
    return Loaded(model, processor, controllers, system2, map_reader)


def run_strategy_episode(loaded: Loaded, name: str, index: int, options: EvalOptions) -> dict[str, Any]:
    """One episode driven by strategy ``name``: its record (see docs/navigation.md)."""
    from freqcache_hf.timing import timed_call
    from freqcache_nav.pilot import Pilot, PilotSettings
    from freqcache_nav.rollout import goal_fields, run_episode, score
    from freqcache_nav.task import make_episode
    from freqcache_nav.world import TOKEN_GRID, world

    episode = make_episode(options.split, index, options.level)
    controller = loaded.controllers.get(name)
    if controller is not None:
        controller.reset()
    pilot = Pilot(episode.goal_names, TOKEN_GRID, PilotSettings(**options.pilot))
    system2, device = loaded.system2, loaded.model.device
    system2.reset(episode.seed)  # every strategy draws the same phrases on the same steps
    steps: list[dict[str, float]] = []
    first_change: dict[str, Any] = {}  # where the strategy's answer first differed from stock's

    def answer(generate: Any, inputs: Any) -> Any:
        if loaded.map_reader is not None:
            return loaded.map_reader.answer(inputs)
        return system2.answer(generate, inputs)

    def policy(state: Any) -> int:
        inputs = system2.inputs(state.frames, pilot.goal_name)
        generate = controller.generate if controller is not None else loaded.model.generate
        reading, ms = timed_call(lambda: answer(generate, inputs), device)
        if controller is None:
            steps.append({"ms": ms, "stock_ms": ms, "reuse": 0.0, "current_reuse": 0.0, "agree": 1.0})
            return pilot.act(reading, state.frames[-1])
        stock_reading, stock_ms = timed_call(lambda: answer(controller.stock_generate, inputs), device)
        record = controller.last_step
        current = record.images[-1]  # the current frame: the tokens the strategy plans
        steps.append({"ms": ms, "stock_ms": stock_ms, "reuse": record.reuse_ratio,
                      "current_reuse": current.n_reused / current.n_tokens,
                      "agree": float(reading.sighting == stock_reading.sighting)})  # fmt: skip
        if reading.sighting != stock_reading.sighting and not first_change:
            first_change.update(where_changed(record, len(steps) - 1))
        return pilot.act(reading, state.frames[-1])

    fields = goal_fields(episode)
    trajectory = run_episode(world(), episode, policy, options.max_steps, fields)
    metrics = score(episode, trajectory.poses, trajectory.stopped, fields)
    return {
        "type": "episode", "strategy": name, "split": options.split, "level": options.level, "index": index,
        "seed": episode.seed, "instruction": episode.instruction, "two_step": len(episode.goals) > 1,
        "success": metrics["success"], "spl": metrics["spl"], "ne": metrics["ne"], "os": metrics["os"],
        "steps": metrics["steps"], "stopped": trajectory.stopped,
        "mean_reuse": statistics.mean(s["reuse"] for s in steps),
        "current_reuse": statistics.mean(s["current_reuse"] for s in steps),
        "agreement": statistics.mean(s["agree"] for s in steps),
        "step_ms": sum(s["ms"] for s in steps), "stock_ms": sum(s["stock_ms"] for s in steps),
        "decisions": len(steps), "path": [[round(x, 4), round(z, 4)] for x, z, _ in trajectory.poses],
        "history": system2.history, "first_change": first_change or None,
    }  # fmt: skip


def where_changed(record: Any, decision: int) -> dict[str, Any]:
    """Where an answer that differs from stock's came from: the decision's index, the deepest
    approximation among the prompt's K/V, and the reused tokens by source (``exact``, ``last
    prompt``, ``store``, ``strategy``: the current view) with the current view's depth."""
    reused: dict[str, int] = {}
    for image in record.images:
        if image.n_reused:
            reused[image.source] = reused.get(image.source, 0) + image.n_reused
    current = record.images[-1]
    return {"decision": decision, "depth": max(image.depth for image in record.images), "reused": reused,
            "current_reused": current.n_reused, "current_depth": current.depth}  # fmt: skip


def run_episodes(
    options: EvalOptions, progress: Callable[[int, int], None] | None = None
) -> list[dict[str, Any]] | None:
    """Every (episode, strategy) record, gathered from all processes in episode order; None on
    processes other than the main one."""
    import torch
    from accelerate import PartialState
    from accelerate.utils import gather_object

    state = PartialState(cpu=options.device == "cpu")
    if state.num_processes > 1 and options.device != "cpu":
        options.device = str(state.device)  # one accelerator per process
    if options.device == "cpu":
        torch.set_num_threads(options.threads)  # one per process ran 3-5x faster on a 2-core machine
    loaded = load(options)
    records = []
    indices = list(range(options.seed, options.seed + options.episodes))
    try:
        with torch.no_grad(), state.split_between_processes(indices) as mine:
            for done, index in enumerate(mine):
                for name in options.names:
                    records.append(run_strategy_episode(loaded, name, index, options))
                if progress is not None and state.is_main_process:
                    progress(done + 1, len(mine))
        gathered = gather_object(records) if state.num_processes > 1 else records
    finally:
        # A gloo group left for interpreter exit can abort the process ("terminate called without
        # an active exception"): 4 of 15 two-process runs here, none of 20 after this.
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    if not state.is_main_process:
        return None
    order = {name: k for k, name in enumerate(options.names)}
    return sorted(gathered, key=lambda r: (r["index"], order[r["strategy"]]))


def summarise(records: Iterable[dict[str, Any]], names: list[str]) -> list[dict[str, Any]]:
    """One summary record per strategy: SR, SPL, NE, OS (overall and by instruction kind), mean
    reuse and agreement over all decisions, latency ratio, ΔSR against ``none`` with its paired
    95 % bootstrap interval."""
    from freqcache_nav.stats import mcnemar_exact_p, paired_bootstrap_ci

    by_name = {name: [r for r in records if r["strategy"] == name] for name in names}
    reference = [float(r["success"]) for r in by_name[NO_STRATEGY]]
    summaries = []
    for name, rows in by_name.items():
        decisions = sum(r["decisions"] for r in rows)
        success = [float(r["success"]) for r in rows]
        single = [float(r["success"]) for r in rows if not r["two_step"]]
        double = [float(r["success"]) for r in rows if r["two_step"]]
        summaries.append({
            "type": "summary", "strategy": name, "episodes": len(rows),
            "sr": statistics.mean(success), "spl": statistics.mean(r["spl"] for r in rows),
            "ne": statistics.mean(r["ne"] for r in rows), "os": statistics.mean(float(r["os"]) for r in rows),
            "sr_single": statistics.mean(single) if single else None,
            "sr_two_step": statistics.mean(double) if double else None,
            "mean_reuse": sum(r["mean_reuse"] * r["decisions"] for r in rows) / decisions,
            "current_reuse": sum(r["current_reuse"] * r["decisions"] for r in rows) / decisions,
            "agreement": sum(r["agreement"] * r["decisions"] for r in rows) / decisions,
            # speedup: stock time ÷ the strategy's (higher is faster), as bench's and run --compare's.
            "speedup": sum(r["stock_ms"] for r in rows) / sum(r["step_ms"] for r in rows),
            "delta_sr": statistics.mean(success) - statistics.mean(reference),
            "delta_sr_ci": list(paired_bootstrap_ci(success, reference)),
            "mcnemar_p": mcnemar_exact_p(success, reference),
            **first_changes(rows),
        })  # fmt: skip
    return summaries


def first_changes(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Over a strategy's episodes: how many had an answer differ from stock's, the median decision
    of the first such answer, and the sources its reused tokens came from (episodes each)."""
    firsts = [r["first_change"] for r in rows if r.get("first_change")]
    sources: dict[str, int] = {}
    for first in firsts:
        for source in first["reused"]:
            sources[source] = sources.get(source, 0) + 1
    return {
        "changed_episodes": len(firsts),
        "first_change_decision": statistics.median(f["decision"] for f in firsts) if firsts else None,
        "first_change_depth": statistics.median(f["depth"] for f in firsts) if firsts else None,
        "first_change_sources": sources,
    }


def evaluate(options: EvalOptions) -> list[dict[str, Any]] | None:
    """Run, then (main process only) print the table and write the JSON lines and figures.
    The ``--json`` file is locked from the start (a second eval on it is refused) and written
    at the end."""
    from rich.console import Console
    from rich.progress import Progress

    from freqcache_hf.cli.jsonl import JsonSink
    from freqcache_nav.world import world

    world()  # MiniWorld's start-up errors before the model loads
    sink = JsonSink(options.json_file)
    try:
        if is_main_process():
            sink.acquire()
        with Progress(console=Console(stderr=True), transient=True) as bar:
            task = bar.add_task("episodes", total=None)

            def progress(done: int, total: int) -> None:
                bar.update(task, completed=done, total=total)

            records = run_episodes(options, progress)
        if records is None:
            return None
        summaries = summarise(records, options.names)
        print_table(summaries, options)
        for record in [*records, *summaries]:
            sink.write(record)
    finally:
        sink.close()
    if options.out_dir is not None:
        write_figures(records, summaries, options)
    return summaries


def is_main_process() -> bool:
    """Rank 0 of an ``accelerate launch`` (torchrun sets ``RANK``), or a single process."""
    import os

    return os.environ.get("RANK", "0") == "0"


def print_table(summaries: list[dict[str, Any]], options: EvalOptions) -> None:
    from rich.console import Console
    from rich.table import Table

    from freqcache_hf.cli.table import SPEEDUP_NOTE, plural

    title = (f"{plural(options.episodes, options.split + ' episode')} from #{options.seed} at level {options.level}, "
             f"max {plural(options.max_steps, 'step')}, System 2: {options.system2}")  # fmt: skip
    caption = f"{SPEEDUP_NOTE} (generate time, summed over the decisions)"
    controls = ", blank frames" if options.blank else ", current view blank" if options.blank_current else ""
    table = Table(title=f"{title}, {plural(options.prompt[1], 'history frame')}{controls}", caption=caption)
    columns = ("strategy", "SR", "1-goal", "2-step", "SPL", "NE m", "OS", "reuse", "current", "speedup", "agree",
               "ΔSR [95% CI]", "McNemar p", "changed: at, depth")  # fmt: skip
    for column in columns:
        table.add_column(column, justify="left" if column == "strategy" else "right")
    for s in summaries:
        low, high = s["delta_sr_ci"]
        by_kind = [f"{s[key]:.2f}" if s[key] is not None else "-" for key in ("sr_single", "sr_two_step")]
        table.add_row(s["strategy"], f"{s['sr']:.2f}", *by_kind, f"{s['spl']:.2f}", f"{s['ne']:.2f}", f"{s['os']:.2f}",
                      f"{s['mean_reuse']:.3f}", f"{s['current_reuse']:.3f}", f"{s['speedup']:.2f}x",
                      f"{s['agreement']:.3f}",
                      f"{s['delta_sr']:+.2f} [{low:+.2f}, {high:+.2f}]", f"{s['mcnemar_p']:.2f}",
                      change_cell(s))  # fmt: skip
    Console(width=170).print(table)


def change_cell(summary: dict[str, Any]) -> str:
    """``episodes changed: median decision of the first change, its median depth``."""
    if not summary["changed_episodes"]:
        return "0"
    return (f"{summary['changed_episodes']}: {summary['first_change_decision']:g}, "
            f"{summary['first_change_depth']:g}")  # fmt: skip


def write_figures(records: list[dict[str, Any]], summaries: list[dict[str, Any]], options: EvalOptions) -> None:
    """``eval.png`` (SR and reuse per strategy) and ``trajectory.png``: the first episode where a
    strategy's outcome differs from none's (else the first), every strategy's path."""
    from freqcache_hf.cli.plot import eval_figure, trajectory_figure
    from freqcache_nav.task import make_episode

    eval_figure(summaries).save(options.out_dir / "eval.png")
    indices = sorted({r["index"] for r in records})
    outcome = {(r["index"], r["strategy"]): (r["success"], r["steps"]) for r in records}
    differs = [i for i in indices if len({outcome[i, name] for name in options.names}) > 1]
    chosen = (differs or indices)[0]
    shown = [r for r in records if r["index"] == chosen]
    paths = {r["strategy"]: r["path"] for r in shown}
    outcomes = {r["strategy"]: outcome_words(r) for r in shown}
    trajectory_figure(make_episode(options.split, chosen), paths, outcomes).save(options.out_dir / "trajectory.png")


def outcome_words(record: dict[str, Any]) -> str:
    """How an episode ended, in words for the trajectory's legend."""
    if record["success"]:
        return "success"
    if record["stopped"]:
        return f"failure: stopped {record['ne']:.1f} m from the goal"
    return "failure: ran out of steps"


def relaunch(processes: int, argv: list[str]) -> int:
    """``--processes K``: the same command under ``accelerate launch`` with K processes (its
    torchrun launcher; on a CPU each process runs gloo), without ``--processes``."""
    import subprocess
    import sys

    args, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == "--processes":
            skip = True
        elif not arg.startswith("--processes="):
            args.append(arg)
    command = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", str(processes),
               "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no",
               "-m", "freqcache_hf.cli.app", *args]  # fmt: skip
    return subprocess.call(command)
