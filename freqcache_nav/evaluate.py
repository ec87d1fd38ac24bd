"""``freqcache eval``'s loop: every arm drives the same episodes of a split with the same policy
weights, one controller per arm on one model, and the episodes' records are summed up per arm.

The policy is System 2 (``freqcache_nav.policy``: where the goal is in the view, generated under
the arm's strategy) and a scripted System 1 (``freqcache_nav.pilot``: the action from that
answer). At each step of an arm other than ``none`` the stock model also answers the arm's own
observation: that gives the answer agreement, where answers first changed, and, timed around
both calls in the same step, the speedup. ``system2="map"`` reads the goal map's head instead of
the generated answer (full compute only: reused tokens have no hidden state). Episodes are split
across worker processes by ``freqcache_nav.parallel``; each process has its own MiniWorld, as
MiniWorld allows one per process. The command line
(``freqcache_cli.evaluate``) checks the options, prints the table and draws the figures.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from freqcache_hf.names import NO_STRATEGY

# Step record fields, summed per episode.
DECODE_COUNTS = ("n_answer", "n_decoded", "decode_passes", "n_drafted", "n_accepted")

if TYPE_CHECKING:
    from freqcache_hf.config import Settings


@dataclass(frozen=True)
class EvalRun:
    """What one evaluation runs: the policy, the arms (label -> the arm's parsed settings,
    ``freqcache_hf.config.Settings``, or None for ``none``, which comes first), the episodes and
    System 2's prompt and controls."""

    model_dir: Path
    arms: dict[str, Settings | None] = field(default_factory=lambda: {NO_STRATEGY: None})
    split: str = "test"
    seed: int = 0
    episodes: int = 20
    level: int = 2
    max_steps: int = 120
    pilot: dict[str, Any] = field(default_factory=dict)  # System 1's settings (PilotSettings)
    system2: str = "answer"  # the generated answer, or "map": the map head
    prompt: str = "goal"  # System 2's prompt (policy.PROMPTS)
    history: int = 0
    blank: bool = False
    blank_current: bool = False
    threads: int = 1
    device: str = "cpu"
    server: str | None = None  # a ``freqcache serve`` URL: the arm whose settings it serves runs there
    server_token: str | None = None  # its bearer token, if it asks for one

    @property
    def names(self) -> list[str]:
        return list(self.arms)


@dataclass
class Loaded:
    """The model, its processor, one controller per strategy, System 2 (its step inputs and its
    answer) and, for ``--system2 map``, the map head's reader."""

    model: Any
    processor: Any
    controllers: dict[str, Any]
    system2: Any
    map_reader: Any = None
    remote: Any = None  # freqcache_nav.remote.RemoteSystem2, for the arm ``remote_arm``
    remote_arm: str | None = None


def load(run: EvalRun) -> Loaded:
    from transformers import AutoModelForImageTextToText, AutoProcessor

    from freqcache_hf import make_controller
    from freqcache_hf.errors import FreqCacheError, checkpoint_error
    from freqcache_nav.errors import NavError
    from freqcache_nav.policy import MapHeadReader, System2, answer_token_ids, load_map_head
    from freqcache_nav.remote import RemoteSystem2
    from freqcache_nav.world import TOKEN_GRID

    path = run.model_dir
    try:
        model = AutoModelForImageTextToText.from_pretrained(path).to(run.device).eval()
        processor = AutoProcessor.from_pretrained(path)
        answer_token_ids(processor.tokenizer, TOKEN_GRID)  # a policy's answers, before any step
        controllers = {
            name: make_controller(model, settings, path)
            for name, settings in run.arms.items() if settings is not None
        }  # fmt: skip
        map_reader = None
        if run.system2 == "map":
            head = load_map_head(path, model.config.get_text_config().hidden_size)
            image_token = processor.tokenizer.convert_tokens_to_ids(processor.image_token)
            map_reader = MapHeadReader(model, head, image_token)
    except (FreqCacheError, NavError):
        raise
    except Exception as error:  # files present but damaged: Transformers' or safetensors' own error
        raise checkpoint_error(path, error) from error
    system2 = System2(model, processor, run.blank, run.prompt, run.history, run.blank_current)
    loaded = Loaded(model, processor, controllers, system2, map_reader)
    if run.server is not None:
        loaded.remote = RemoteSystem2(run.server, TOKEN_GRID, run.server_token)
        loaded.remote_arm = served_arm(loaded.remote, controllers)
    return loaded


def served_arm(remote: Any, controllers: dict[str, Any]) -> str:
    """The one arm whose settings the server (a ``RemoteSystem2``) serves (checked, not assumed)."""
    from freqcache_nav.errors import NavError

    served = remote.health()["settings"]
    matching = [name for name, controller in controllers.items() if controller.settings() == served]
    if len(matching) != 1:
        found = "no arm" if not matching else "more than one arm"
        raise NavError(f"the server at {remote.url} serves {served['cache_strategy']} with settings {served}; "
                       f"{found} of --strategies ({', '.join(controllers) or 'none alone'}) has them")  # fmt: skip
    return matching[0]


@dataclass
class ArmReader:
    """One arm's System 2 in one episode: in-process (the arm's controller; the model for
    ``none``; the map head) or, in ``session``, the server's."""

    loaded: Loaded
    controller: Any
    session: str | None = None

    def read(self, generate: Any, inputs: Any) -> Any:
        if self.loaded.map_reader is not None:
            return self.loaded.map_reader.answer(inputs)
        return self.loaded.system2.answer(generate, inputs)

    def answer(self, prompt: tuple[list[dict], list], inputs: Any) -> tuple[Any, Any]:
        """The arm's answer for the step (``prompt``: its messages and images, ``inputs`` their
        tensors), and its step record (None for ``none``)."""
        from freqcache_hf.session import StepRecord

        if self.session is not None:
            reading, served = self.loaded.remote.answer(*prompt, self.session)
            return reading, StepRecord.from_dict(served)
        if self.controller is None:
            return self.read(self.loaded.model.generate, inputs), None
        return self.read(self.controller.generate, inputs), self.controller.last_step


def run_strategy_episode(loaded: Loaded, name: str, index: int, run: EvalRun) -> dict[str, Any]:
    """One episode driven by strategy ``name``: its record (see docs/navigation.md)."""
    from freqcache_hf.timing import timed_call
    from freqcache_nav.pilot import Pilot, PilotSettings
    from freqcache_nav.rollout import goal_fields, run_episode, score
    from freqcache_nav.task import make_episode
    from freqcache_nav.world import TOKEN_GRID, world

    episode = make_episode(run.split, index, run.level)
    controller = loaded.controllers.get(name)
    if controller is not None:
        controller.reset()
    pilot = Pilot(episode.goal_names, TOKEN_GRID, PilotSettings(**run.pilot))
    system2, device = loaded.system2, loaded.model.device
    system2.reset(episode.seed)  # every strategy draws the same phrases on the same steps
    steps: list[dict[str, float]] = []
    first_change: dict[str, Any] = {}  # where the strategy's answer first differed from stock's
    served = name == loaded.remote_arm
    reader = ArmReader(loaded, controller, loaded.remote.open_session() if served else None)

    def policy(state: Any) -> int:
        prompt = system2.messages(state.frames, pilot.goal_name)  # once a step: it draws the step's phrase
        inputs = system2.processor_inputs(*prompt)
        (reading, record), ms = timed_call(lambda: reader.answer(prompt, inputs), device)
        if controller is None:
            steps.append({"ms": ms, "stock_ms": ms, "reuse": 0.0, "current_reuse": 0.0, "blended": 0.0, "agree": 1.0,
                          "fired": 0.0, "sighting": reading.sighting})  # fmt: skip
            return pilot.act(reading, state.frames[-1])
        stock_reading, stock_ms = timed_call(lambda: reader.read(controller.stock_generate, inputs), device)
        steps.append({"ms": ms, "stock_ms": stock_ms, "agree": float(reading.sighting == stock_reading.sighting),
                      "sighting": reading.sighting, **decision_figures(record)})  # fmt: skip
        if reading.sighting != stock_reading.sighting and not first_change:
            first_change.update(where_changed(record, len(steps) - 1))
        return pilot.act(reading, state.frames[-1])

    fields = goal_fields(episode)
    try:
        trajectory = run_episode(world(), episode, policy, run.max_steps, fields)
    finally:
        if reader.session is not None:
            loaded.remote.close_session(reader.session)
    metrics = score(episode, trajectory.poses, trajectory.stopped, fields)
    return {
        "type": "episode", "strategy": name, "split": run.split, "level": run.level, "index": index,
        "seed": episode.seed, "instruction": episode.instruction, "two_step": len(episode.goals) > 1,
        "success": metrics["success"], "spl": metrics["spl"], "ne": metrics["ne"], "os": metrics["os"],
        "steps": metrics["steps"], "stopped": trajectory.stopped, **decision_means(steps, controller is not None),
        "path": [[round(x, 4), round(z, 4)] for x, z, _ in trajectory.poses],
        "history": system2.history, "first_change": first_change or None,
        "answers": [step["sighting"] for step in steps],  # each decision's sighting: [row, column] or null
    }  # fmt: skip


def decision_figures(record: Any) -> dict[str, float]:
    """What a strategy's step record says of one decision: reuse (all images, the current view),
    the blend's share, whether the margin check ran it again, each section's time."""
    from freqcache_hf.selection.checks import LOW_MARGIN
    from freqcache_hf.timing import SECTIONS

    current = record.images[-1]  # the current frame: the tokens the strategy plans
    return {"reuse": record.reuse_ratio, "current_reuse": current.n_reused / current.n_tokens,
            "blended": sum(image.n_blended for image in record.images) / record.n_tokens,
            "fired": float(LOW_MARGIN in record.recomputed),  # the margin check ran it again
            **{f"{name}_ms": record.latency_ms[name] for name in SECTIONS},
            **{name: getattr(record, name) for name in DECODE_COUNTS}}  # fmt: skip


def decision_means(steps: list[dict[str, float]], timed: bool) -> dict[str, Any]:
    """An episode's figures over its decisions (``timed``: by section too; not for ``none``)."""
    from freqcache_hf.timing import SECTIONS

    means = {"mean_reuse": "reuse", "current_reuse": "current_reuse", "blended": "blended", "agreement": "agree",
             "margin_fired": "fired"}  # fmt: skip
    return {
        **{key: statistics.mean(s[name] for s in steps) for key, name in means.items()},
        "step_ms": sum(s["ms"] for s in steps), "stock_ms": sum(s["stock_ms"] for s in steps),
        "decisions": len(steps),
        "stage_ms": {name: sum(s[f"{name}_ms"] for s in steps) for name in SECTIONS} if timed else None,
        "decode": {name: sum(s[name] for s in steps) for name in DECODE_COUNTS} if timed else None,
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
    run: EvalRun, on_episode: Callable[[list[dict[str, Any]]], None], indices: Iterable[int] | None = None
) -> None:
    """Drive the episodes ``indices`` (default: the run's) in this process, every arm in turn,
    handing each episode's records (one per arm, in the run's order) to ``on_episode`` as soon as
    the episode is done; ``freqcache_nav.parallel`` splits them across processes."""
    import torch

    if run.device == "cpu":
        torch.set_num_threads(run.threads)  # one per process ran 3-5x faster on a 2-core machine
    loaded = load(run)
    with torch.no_grad():
        for index in range(run.seed, run.seed + run.episodes) if indices is None else indices:
            on_episode([run_strategy_episode(loaded, name, index, run) for name in run.names])


def in_episode_order(records: Iterable[dict[str, Any]], names: list[str]) -> list[dict[str, Any]]:
    """``records`` by episode, then in the arms' order (records arrive as episodes finish)."""
    order = {name: k for k, name in enumerate(names)}
    return sorted(records, key=lambda r: (r["index"], order[r["strategy"]]))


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
            # Episode records written before the blend (merge_eval reads old files) have no "blended".
            "blended": sum(r.get("blended", 0.0) * r["decisions"] for r in rows) / decisions,
            "agreement": sum(r["agreement"] * r["decisions"] for r in rows) / decisions,
            "margin_fired": margin_fired(rows, decisions),
            # speedup: stock time ÷ the strategy's (higher is faster), as bench's and run --compare's.
            "speedup": sum(r["stock_ms"] for r in rows) / sum(r["step_ms"] for r in rows),
            "stock_ms": sum(r["stock_ms"] for r in rows) / decisions,  # per decision, as the stages
            "step_ms": sum(r["step_ms"] for r in rows) / decisions,
            "stage_ms": stage_means(rows, decisions),
            **decode_summary(rows),
            "delta_sr": statistics.mean(success) - statistics.mean(reference),
            "delta_sr_ci": list(paired_bootstrap_ci(success, reference)),
            "mcnemar_p": mcnemar_exact_p(success, reference),
            **first_changes(rows),
        })  # fmt: skip
    return summaries


def stage_means(rows: list[dict[str, Any]], decisions: int) -> dict[str, float] | None:
    """A strategy's time per decision in each section of its steps (``freqcache_hf.timing.SECTIONS``:
    FreqCache's analysis, the vision tower, the checks, the prefill, the decode), None for ``none``."""
    from freqcache_hf.timing import SECTIONS

    if any(r.get("stage_ms") is None for r in rows):
        return None
    return {name: sum(r["stage_ms"][name] for r in rows) / decisions for name in SECTIONS}


def decode_summary(rows: list[dict[str, Any]]) -> dict[str, float | None]:
    """A strategy's decode over its decisions: tokens decoded per forward pass (1 undrafted,
    the margin check's second decodes included) and
    the share of draft tokens it accepted; None for ``none`` and for records older than the counts."""
    if not rows or any(r.get("decode") is None or "n_decoded" not in r["decode"] for r in rows):
        return {"tokens_per_pass": None, "accepted_share": None}
    total = {name: sum(r["decode"][name] for r in rows) for name in DECODE_COUNTS}
    drafted = total["n_drafted"]
    return {"tokens_per_pass": total["n_decoded"] / total["decode_passes"],
            "accepted_share": total["n_accepted"] / drafted if drafted else None}  # fmt: skip


def margin_fired(rows: list[dict[str, Any]], decisions: int) -> float | None:
    """The share of a strategy's decisions that the margin check ran again; None where an episode
    record predates the count (merge_eval reads old files)."""
    if any("margin_fired" not in r for r in rows):
        return None
    return sum(r["margin_fired"] * r["decisions"] for r in rows) / decisions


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
