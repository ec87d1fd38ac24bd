"""``freqcache eval``: the options, their checks, the table and the figures; the loop itself (every
arm on the same episodes and weights, the records and their summaries) is the navigation
harness's, ``freqcache_nav.evaluate``.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from freqcache_cli.checks import (
    Arm,
    RunError,
    check_checkpoint,
    check_output_dir,
    check_output_file,
    parse_arms,
    parse_device,
)
from freqcache_cli.jsonl import STDOUT
from freqcache_hf.names import NO_STRATEGY
from freqcache_nav.bundled import DEFAULT_POLICY
from freqcache_nav.evaluate import EvalRun, summarise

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
    server: str | None = None  # a ``freqcache serve`` URL: the arm it serves runs through it
    server_token: str | None = None  # its bearer token, if it asks for one

    @property
    def arms(self) -> dict[str, Arm]:
        """The arms by label, ``none`` first (the reference of ΔSR and of the speedup), each once,
        with their settings (``--set``, checked by ``check_eval_options``)."""
        return parse_arms([NO_STRATEGY, *self.strategies], self.settings)

    @property
    def names(self) -> list[str]:
        return list(self.arms)

    def run(self) -> EvalRun:
        """The harness's settings of this evaluation (once ``check_eval_options`` passed)."""
        arms = {label: arm.settings for label, arm in self.arms.items()}
        prompt, history = self.prompt
        return EvalRun(model_dir=self.model_dir, arms=arms, split=self.split, seed=self.seed, episodes=self.episodes,
                       level=self.level, max_steps=self.max_steps, pilot=dict(self.pilot), system2=self.system2,
                       prompt=prompt, history=history, blank=self.blank, blank_current=self.blank_current,
                       threads=self.threads, device=self.device, server=self.server,
                       server_token=self.server_token)  # fmt: skip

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
    from freqcache_nav.errors import NavError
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
    if options.server is not None:
        from freqcache_nav.remote import check_url

        try:
            options.server = check_url(options.server)
        except NavError as error:
            raise RunError(str(error)) from error
        if options.system2 == "map":
            raise RunError("--server answers through the chat route: --system2 map reads the model's hidden states")
    if options.threads < 1:
        raise RunError(f"--threads must be at least 1, not {options.threads}")
    try:
        PilotSettings(**options.pilot)
    except TypeError:
        raise RunError(
            f"unknown --pilot setting in {options.pilot}; known: {', '.join(PilotSettings.__annotations__)}"
        ) from None
    except NavError as error:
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
    check_policy_tokenizer(options.model_dir)
    check_history(options)
    if options.json_file != STDOUT:
        check_output_file(options.json_file, "--json")
    check_output_dir(options.out_dir, "--out")
    options.device = parse_device(options.device)


def check_policy_tokenizer(path: Path) -> None:
    """A navigation policy's tokenizer holds each word of its answers as one token (read from its
    ``tokenizer.json`` before any weights load): a plain Qwen2.5-VL checkpoint is refused here."""
    from tokenizers import Tokenizer

    from freqcache_nav.sighting import answer_words
    from freqcache_nav.world import TOKEN_GRID

    if not (path / "tokenizer.json").is_file():
        return  # the slow tokenizer's files: the same check runs when the model loads
    tokenizer = Tokenizer.from_file(str(path / "tokenizer.json"))
    words = answer_words(TOKEN_GRID)
    for word in words:
        pieces = len(tokenizer.encode(word, add_special_tokens=False).ids)
        if pieces != 1:
            raise RunError(
                f"{path} is not a navigation-policy checkpoint: its tokenizer splits the answer word {word!r} into "
                f"{pieces} tokens, where a policy's holds each of {', '.join(map(repr, words))} as one (leave out "
                "--model for the shipped policy; `freqcache tiny-model DIR --size policy` writes an untrained one)"
            )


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


def run_episodes(options: EvalOptions, processes: int, on_episode: Callable[[list[dict[str, Any]]], None]) -> None:
    """The harness's episodes for these options, in this process or in ``processes`` workers
    (``freqcache_nav.parallel``), each finished episode handed to ``on_episode``; its errors as
    the command line's."""
    from freqcache_hf.errors import FreqCacheError
    from freqcache_nav.errors import NavError
    from freqcache_nav.evaluate import run_episodes as run_here
    from freqcache_nav.parallel import run_in_processes

    try:
        if processes > 1:
            run_in_processes(options.run(), processes, on_episode)
        else:
            run_here(options.run(), on_episode)
    except (FreqCacheError, NavError) as error:
        raise RunError(str(error)) from error


def evaluate(options: EvalOptions, processes: int = 1) -> bool:
    """Run, writing each episode's records to ``--json`` as it finishes, then print the table,
    write the summaries and draw the figures. Ctrl-C stops the run: the episodes finished by then
    get their table, summaries (marked interrupted) and figures. Returns whether it was cut short."""
    from rich.console import Console
    from rich.progress import Progress

    from freqcache_cli.jsonl import JsonSink
    from freqcache_nav.evaluate import in_episode_order
    from freqcache_nav.world import world

    world()  # MiniWorld's start-up errors before the model loads
    sink = JsonSink(options.json_file)
    records: list[dict[str, Any]] = []
    interrupted = False
    try:
        sink.acquire()
        with Progress(console=Console(stderr=True), transient=True) as bar:
            task = bar.add_task("episodes", total=options.episodes)

            def on_episode(episode: list[dict[str, Any]]) -> None:
                records.extend(episode)
                for record in episode:
                    sink.write(record)
                bar.advance(task)

            try:
                run_episodes(options, processes, on_episode)
            except KeyboardInterrupt:
                interrupted = True
        out = sys.stderr if options.json_file == STDOUT else sys.stdout  # the JSON lines own stdout
        if not records:
            print("interrupted before the first episode finished: nothing to summarise", file=out)
            return interrupted
        records = in_episode_order(records, options.names)
        summaries = [{**s, "interrupted": interrupted} for s in summarise(records, options.names)]
        print_table(summaries, options, out)
        for summary in summaries:
            sink.write(summary)
    finally:
        sink.close()
    if options.out_dir is not None:
        write_figures(records, summaries, options)
    return interrupted


def print_table(summaries: list[dict[str, Any]], options: EvalOptions, out: IO[str] | None = None) -> None:
    """The paired table of the strategies (and the blend's, the margin check's and the stages'
    lines) on ``out`` (default stdout); a run cut short says how many episodes it covers."""
    from rich.console import Console
    from rich.table import Table

    from freqcache_cli.table import SPEEDUP_NOTE, plural

    out = out or sys.stdout
    done = summaries[0]["episodes"] if summaries else options.episodes
    cut = f" (interrupted: {done} of {options.episodes} done)" if summaries and summaries[0].get("interrupted") else ""
    title = (f"{plural(options.episodes, options.split + ' episode')}{cut} from #{options.seed} at level "
             f"{options.level}, max {plural(options.max_steps, 'step')}, System 2: {options.system2}")  # fmt: skip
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
    Console(file=out, width=170).print(table)
    for s in summaries:
        if s["blended"]:
            print(
                f"{s['strategy']}: of the {s['mean_reuse']:.3f} reused, {s['blended']:.3f} of the visual tokens had "
                "their first two layers' K/V recomputed by the blend",
                file=out,
            )
        if s["margin_fired"]:
            print(f"{s['strategy']}: the margin check ran {s['margin_fired']:.3f} of the decisions again", file=out)
    print_stages(summaries, out)


def print_stages(summaries: list[dict[str, Any]], out: IO[str]) -> None:
    """Each strategy's System-2 time per decision by section, beside stock's on the same prompts:
    where a strategy's own work goes (``other``: its bookkeeping after the decode), and its
    decode's tokens per forward pass (drafting: more than 1) with the draft tokens' share
    it accepted."""
    from rich.console import Console
    from rich.table import Table

    from freqcache_hf.timing import SECTIONS

    timed = [s for s in summaries if s["stage_ms"] is not None]
    if not timed:
        return
    table = Table(title="System 2, ms per decision (mean)")
    for column in ("strategy", "stock", "strategy total", *SECTIONS, "other", "tokens/pass", "accepted"):
        table.add_column(column, justify="left" if column == "strategy" else "right")
    for s in timed:
        stages = s["stage_ms"]
        other = s["step_ms"] - sum(stages.values())
        table.add_row(s["strategy"], f"{s['stock_ms']:.1f}", f"{s['step_ms']:.1f}",
                      *(f"{stages[name]:.1f}" for name in SECTIONS), f"{other:.1f}",
                      number(s.get("tokens_per_pass"), ".2f"), number(s.get("accepted_share"), ".2f"))  # fmt: skip
    Console(file=out, width=170).print(table)


def number(value: float | None, spec: str) -> str:
    return "–" if value is None else format(value, spec)


def change_cell(summary: dict[str, Any]) -> str:
    """``episodes changed: median decision of the first change, its median depth``."""
    if not summary["changed_episodes"]:
        return "0"
    return (f"{summary['changed_episodes']}: {summary['first_change_decision']:g}, "
            f"{summary['first_change_depth']:g}")  # fmt: skip


def write_figures(records: list[dict[str, Any]], summaries: list[dict[str, Any]], options: EvalOptions) -> None:
    """``eval.png`` (SR and reuse per strategy) and ``trajectory.png``: the first episode where a
    strategy's outcome differs from none's (else the first), every strategy's path."""
    from freqcache_nav.figures import eval_figure, trajectory_figure
    from freqcache_nav.task import make_episode

    eval_figure(summaries, figure_title(summaries, options)).save(options.out_dir / "eval.png")
    indices = sorted({r["index"] for r in records})
    outcome = {(r["index"], r["strategy"]): (r["success"], r["steps"]) for r in records}
    differs = [i for i in indices if len({outcome[i, name] for name in options.names}) > 1]
    chosen = (differs or indices)[0]
    shown = [r for r in records if r["index"] == chosen]
    paths = {r["strategy"]: r["path"] for r in shown}
    outcomes = {r["strategy"]: outcome_words(r) for r in shown}
    trajectory_figure(make_episode(options.split, chosen), paths, outcomes).save(options.out_dir / "trajectory.png")


def figure_title(summaries: list[dict[str, Any]], options: EvalOptions) -> str:
    """What ``eval.png`` shows: the episodes, their split and level, and a blind control by name."""
    from freqcache_cli.table import plural

    done = summaries[0]["episodes"]
    cut = f" (interrupted: {done} of {options.episodes})" if summaries[0].get("interrupted") else ""
    control = (" - CONTROL: every frame grey" if options.blank
               else " - CONTROL: current view grey, history real" if options.blank_current else "")  # fmt: skip
    return (f"{plural(done, options.split + ' episode')}{cut} from #{options.seed}, level {options.level}, "
            f"{plural(options.prompt[1], 'history frame')}{control}")  # fmt: skip


def outcome_words(record: dict[str, Any]) -> str:
    """How an episode ended, in words for the trajectory's legend."""
    if record["success"]:
        return "success"
    if record["stopped"]:
        return f"failure: stopped {record['ne']:.1f} m from the goal"
    return "failure: ran out of steps"
