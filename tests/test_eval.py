"""`freqcache eval` on the policy architecture with random weights: records, summaries, figures,
bad input, and the 2-process run equal to the 1-process run."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys

import pytest
from cli_helpers import json_records, one_line_error
from typer.testing import CliRunner

from freqcache_cli.app import app

pytestmark = pytest.mark.skipif(importlib.util.find_spec("miniworld") is None, reason="needs the sim extra")

EPISODE_FIELDS = {"type", "strategy", "split", "level", "index", "seed", "instruction", "two_step", "success", "spl",
                  "ne", "os", "steps", "stopped", "mean_reuse", "current_reuse", "blended", "agreement",
                  "margin_fired", "step_ms", "stock_ms", "decisions", "path", "history", "first_change",
                  "stage_ms", "decode", "answers"}  # fmt: skip
SUMMARY_FIELDS = {"type", "strategy", "episodes", "sr", "spl", "ne", "os", "sr_single", "sr_two_step", "mean_reuse",
                  "current_reuse", "blended", "agreement", "margin_fired", "speedup", "delta_sr", "delta_sr_ci",
                  "mcnemar_p", "changed_episodes", "first_change_decision", "first_change_depth",
                  "first_change_sources", "stock_ms", "step_ms", "stage_ms", "tokens_per_pass",
                  "accepted_share", "interrupted"}  # fmt: skip
TIMINGS = {"step_ms", "stock_ms", "speedup", "stage_ms"}


def records(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_eval_writes_episode_and_summary_records(policy_model_dir, tmp_path, rendering):
    out = tmp_path / "figures"
    # Random weights tie on nearly every answer token: the margin check off, so reuse shows.
    result = CliRunner().invoke(app, ["eval", "--model", policy_model_dir, "--episodes", "2", "--max-steps", "3",
                                      "--split", "val", "--seed", "5", "--json", str(tmp_path / "eval.jsonl"),
                                      "--out", str(out), "--set", "min_answer_margin=null"])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    rows = records(tmp_path / "eval.jsonl")
    episodes = [r for r in rows if r["type"] == "episode"]
    summaries = [r for r in rows if r["type"] == "summary"]
    order = [(r["index"], r["strategy"]) for r in episodes]
    assert order == [(5, "none"), (5, "freqcache"), (6, "none"), (6, "freqcache")]
    assert all(set(r) == EPISODE_FIELDS for r in episodes) and all(set(r) == SUMMARY_FIELDS for r in summaries)
    for r in episodes:
        assert r["split"] == "val" and 1 <= r["decisions"] <= 3 and len(r["path"]) == r["steps"] + 1
        assert len(r["answers"]) == r["decisions"]
        assert 0.0 <= r["mean_reuse"] <= 1.0 and 0.0 <= r["current_reuse"] <= 1.0 and 0.0 <= r["agreement"] <= 1.0
    none, freqcache = summaries
    assert none["strategy"] == "none" and none["mean_reuse"] == 0.0 and none["delta_sr"] == 0.0
    assert none["mcnemar_p"] == 1.0 and none["changed_episodes"] == 0
    mine = [e for e in episodes if e["strategy"] == "freqcache"]
    stock_ms, step_ms = sum(e["stock_ms"] for e in mine), sum(e["step_ms"] for e in mine)
    assert freqcache["speedup"] == pytest.approx(stock_ms / step_ms)
    decisions = sum(e["decisions"] for e in mine)
    assert freqcache["step_ms"] == pytest.approx(step_ms / decisions)
    # The sections of a step lie inside its timed call: together no longer than the step.
    assert none["stage_ms"] is None
    assert set(freqcache["stage_ms"]) == {"analysis", "vision", "checks", "prefill", "decode"}
    assert 0 < sum(freqcache["stage_ms"].values()) <= freqcache["step_ms"]
    assert all(e["stage_ms"] is None for e in episodes if e["strategy"] == "none")
    # A decode never takes more passes than answer tokens, nor keeps more draft tokens than it drafted.
    assert none["tokens_per_pass"] is None and freqcache["tokens_per_pass"] >= 1.0
    for e in mine:
        counts = e["decode"]
        assert counts["decode_passes"] <= counts["n_decoded"] and counts["n_accepted"] <= counts["n_drafted"]
    assert freqcache["mean_reuse"] > 0.0  # the second step onwards reuses the last frame
    assert none["margin_fired"] == freqcache["margin_fired"] == 0.0  # the check is off
    low, high = freqcache["delta_sr_ci"]
    assert low <= freqcache["delta_sr"] <= high
    assert (out / "eval.png").stat().st_size > 0 and (out / "trajectory.png").stat().st_size > 0
    assert "freqcache" in result.stdout and "ΔSR" in result.stdout and "speedup" in result.stdout
    assert "ms per decision" in result.stdout and "prefill" in result.stdout


def test_eval_counts_the_steps_the_margin_check_ran_again(policy_model_dir, tmp_path, rendering):
    result = CliRunner().invoke(app, ["eval", "--model", policy_model_dir, "--episodes", "2", "--max-steps", "3",
                                      "--split", "val", "--seed", "5", "--json", str(tmp_path / "eval.jsonl"),
                                      "--set", "min_answer_margin=1e9"])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    freqcache = next(r for r in records(tmp_path / "eval.jsonl") if r["type"] == "summary" and r["strategy"] != "none")
    # Every margin is below 1e9: each step that reused the last frame (as it does with the check
    # off, above) ran again from stock's K/V, so its answer is stock's and the current view is
    # recomputed.
    assert freqcache["margin_fired"] > 0.0
    assert freqcache["agreement"] == 1.0 and freqcache["current_reuse"] == 0.0
    assert "the margin check ran" in result.stdout


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--strategies", "none,fast"], "unknown strategy 'fast'"),
        (["--set", "max_reuse_age=0"], "max_reuse_age must be at least 1"),
        (["--json", "/nonexistent/folder/eval.jsonl"], "does not exist"),
        (["--level", "3"], "unknown --level 3"),
        (["--system2", "probe"], "unknown --system2 'probe'"),
        (["--system2", "map"], "run it with --strategies none"),
        (["--pilot", "approach=0"], "approach must be at least 1"),
        (["--pilot", "speed=2"], "unknown --pilot setting"),
        (["--pilot", "approach"], "--pilot expects key=value"),
    ],
)
def test_bad_input_is_one_line(policy_model_dir, args, fragment):
    one_line_error(CliRunner().invoke(app, ["eval", "--model", policy_model_dir, *args]), fragment)


@pytest.mark.parametrize(("args", "fragment"), [(["--split", "dev"], "'dev' is not one of"),
                                               (["--episodes", "0"], "--episodes")])  # fmt: skip
def test_usage_errors_are_one_line(args, fragment):
    done = subprocess.run([sys.executable, "-m", "freqcache_cli.app", "eval", *args], capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.count("error:") == 1 and fragment in done.stderr, done.stderr


def test_the_map_head_drives_at_every_level(policy_model_dir, tmp_path, rendering):
    """``--system2 map`` reads the head saved beside the weights; a policy without one is refused."""
    import shutil

    import torch
    from safetensors.torch import save_file

    from freqcache_nav.policy import MAP_HEAD_FILE

    one_line_error(CliRunner().invoke(app, ["eval", "--model", policy_model_dir, "--system2", "map",
                                            "--strategies", "none", "--episodes", "1"]), MAP_HEAD_FILE)  # fmt: skip
    model = tmp_path / "policy"
    shutil.copytree(policy_model_dir, model)
    head = torch.nn.Linear(256, 1)
    save_file({k: v.contiguous() for k, v in head.state_dict().items()}, str(model / MAP_HEAD_FILE))
    for level in ("0", "1"):
        result = CliRunner().invoke(app, ["eval", "--model", str(model), "--system2", "map", "--strategies", "none",
                                          "--episodes", "1", "--max-steps", "2", "--level", level,
                                          "--json", str(tmp_path / f"{level}.jsonl")])  # fmt: skip
        assert result.exit_code == 0, result.stderr
        (episode,) = [r for r in records(tmp_path / f"{level}.jsonl") if r["type"] == "episode"]
        assert episode["level"] == int(level) and 1 <= episode["decisions"] <= 2


def launch_failure(stderr: str) -> str:
    """A failed run's own lines (a worker's error sits above the rest), then the end."""
    marks = ("Error", "error:", "terminate", "Fatal", "Abort")
    return "\n".join(line for line in stderr.splitlines() if any(m in line for m in marks))[-3000:] + stderr[-800:]


def test_two_processes_give_the_one_process_records(policy_model_dir, tmp_path, rendering):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # the same arithmetic in both runs
    base = [sys.executable, "-m", "freqcache_cli.app", "eval", "--model", policy_model_dir, "--episodes", "3",
            "--max-steps", "3", "--strategies", "none,freqcache"]  # fmt: skip
    for name, extra in (("one", []), ("two", ["--processes", "2"])):
        done = subprocess.run([*base, *extra, "--json", str(tmp_path / f"{name}.jsonl")], env=env,
                              capture_output=True, text=True, timeout=600)  # fmt: skip
        assert done.returncode == 0, launch_failure(done.stderr)
    one, two = records(tmp_path / "one.jsonl"), records(tmp_path / "two.jsonl")

    def in_order(rows: list[dict]) -> list[dict]:  # episodes are written as they finish, in either process
        stripped = [{k: v for k, v in r.items() if k not in TIMINGS} for r in rows]
        return sorted(stripped, key=lambda r: (r["type"], r.get("index", -1), r["strategy"]))

    assert in_order(one) == in_order(two)
    assert len(one) == 3 * 2 + 2 and [r["type"] for r in two[-2:]] == ["summary", "summary"]


def test_the_shipped_policy_is_what_the_docs_five_train_policy_stages_make():
    """The bundled System 2 fits its budget, carries its map head, and records the five stages
    of docs/navigation.md's commands (4,000 batches with the kind loss from random weights, then three
    ``--init`` stages, the last two with look-alike repeats, on the ``goal`` prompt; then one on
    InternNav's prompt with 0-8 history frames, the goal head and the vision tower frozen), so
    ``scripts/train_policy.py`` reproduces it."""
    import dataclasses

    from freqcache_nav.bundled import DEFAULT_POLICY
    from freqcache_nav.policy import MAP_HEAD_FILE
    from freqcache_nav.training import TrainSettings

    assert sum(f.stat().st_size for f in DEFAULT_POLICY.iterdir()) <= 25 * 2**20
    assert (DEFAULT_POLICY / MAP_HEAD_FILE).is_file()
    first = dataclasses.replace(TrainSettings(), batches=4000, kind_weight=3.0)
    second = dataclasses.replace(first, batches=1500, warmup=100, lr=3e-4)
    lookalikes = dataclasses.replace(second, batches=750, warmup=50, lookalike_repeat=3, lookalike="either")
    internnav = dataclasses.replace(lookalikes, batches=1200, lr=5e-4, kind_weight=0.0, save_every=50,
                                    prompt="internnav", max_history=8, goal_weight=1.0, freeze_vision=True)  # fmt: skip
    stages = [first, second, lookalikes, lookalikes, internnav]
    record = json.loads((DEFAULT_POLICY / "training.json").read_text())
    for settings in reversed(stages):
        assert TrainSettings(**record["settings"]) == settings  # settings added since take their defaults
        record = record.get("init")
    assert record is None  # the first stage started from random weights


# --- eval's JSON lines, its episode range, its speedup (the episodes faked) ---------------------------

needs_dev_full = pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")


def fake_episodes(step_ms: float = 50.0, stock_ms: float = 100.0) -> list[dict]:
    """Two strategies on one episode, in the shape run_strategy_episode returns."""
    base = {"type": "episode", "split": "val", "index": 0, "seed": 2_000_000, "instruction": "go to the red box",
            "two_step": False, "success": False, "spl": 0.0, "ne": 2.0, "os": False, "steps": 3, "stopped": False,
            "decisions": 3, "path": [[1.0, 1.0]] * 4}  # fmt: skip
    none = {**base, "strategy": "none", "mean_reuse": 0.0, "current_reuse": 0.0, "agreement": 1.0,
            "step_ms": stock_ms, "stock_ms": stock_ms}  # fmt: skip
    cached = {**base, "strategy": "freqcache", "mean_reuse": 0.5, "current_reuse": 0.4, "agreement": 1.0,
              "step_ms": step_ms, "stock_ms": stock_ms}  # fmt: skip
    return [none, cached]


@pytest.fixture()
def fake_eval(monkeypatch):
    """`freqcache eval` with the episodes faked: no MiniWorld, no model."""
    import freqcache_cli.evaluate as evaluate_module
    import freqcache_nav.world as world_module

    monkeypatch.setattr(world_module, "world", lambda: None)
    monkeypatch.setattr(
        evaluate_module, "run_episodes", lambda options, processes, on_episode: on_episode(fake_episodes())
    )


@needs_dev_full
def test_eval_json_to_a_full_disk_is_one_line(runner, fake_eval):
    result = runner.invoke(app, ["eval", "--episodes", "1", "--split", "val", "--json", "/dev/full"])
    one_line_error(result, "cannot write --json /dev/full: No space left on device")


def test_eval_writes_its_json_lines(runner, fake_eval, tmp_path):
    out = tmp_path / "eval.jsonl"
    out.write_text("an earlier run\n")
    result = runner.invoke(app, ["eval", "--episodes", "1", "--split", "val", "--json", str(out)])
    assert result.exit_code == 0, result.stderr
    assert [r["type"] for r in json_records(out.read_text())] == ["episode", "episode", "summary", "summary"]


def test_eval_episodes_past_the_end_of_the_split_are_refused_up_front(runner, monkeypatch):
    import freqcache_cli.evaluate as evaluate_module

    started: list = []
    monkeypatch.setattr(evaluate_module, "evaluate", lambda options, processes: started.append(options))
    result = runner.invoke(app, ["eval", "--split", "val", "--seed", "999999", "--episodes", "2"])
    one_line_error(result, "asks for episodes 999999..1000000, but split 'val' has episodes 0..999999")
    assert not started
    # The split's last episode is fine.
    assert runner.invoke(app, ["eval", "--split", "val", "--seed", "999999", "--episodes", "1"]).exit_code == 0
    assert len(started) == 1


def test_bench_and_eval_print_the_same_speedup(fake_eval, runner):
    from freqcache_cli.bench import summarise_bench
    from freqcache_cli.evaluate import summarise

    # Stock 100 ms, strategy 50 ms: both say 2.00x under "speedup", and so does their JSON.
    rows = [{"strategy": name, "step": step, "latency_ms": ms, "reuse_ratio": 0.0, "kl": 0.0, "agreement": 1.0,
             "analysis_ms": 0.0, "flushed": False, "n_decoded": 2, "decode_passes": 2}
            for step in range(3) for name, ms in (("none", 100.0), ("freqcache", 50.0))]  # fmt: skip
    bench = summarise_bench(["none", "freqcache"], rows, {"none": 1.0, "freqcache": 0.5})["strategies"]
    eval_summary = {s["strategy"]: s for s in summarise(fake_episodes(50.0, 100.0), ["none", "freqcache"])}
    assert bench["freqcache"]["speedup"] == eval_summary["freqcache"]["speedup"] == 2.0
    assert bench["none"]["speedup"] == eval_summary["none"]["speedup"] == 1.0
    assert "latency_ratio" not in eval_summary["freqcache"] and "latency_ratio" not in bench["freqcache"]

    result = runner.invoke(app, ["eval", "--episodes", "1", "--split", "val"])
    assert result.exit_code == 0, result.stderr
    header = next(line for line in result.stdout.splitlines() if "SR" in line and "strategy" in line)
    assert "speedup" in header and "latency" not in header
    row = next(line for line in result.stdout.splitlines() if line.strip("│ ").startswith("freqcache"))
    assert "2.00x" in row and "higher is faster" in result.stdout


def test_decode_summary_of_records_before_n_decoded_is_none():
    from freqcache_nav.evaluate import decode_summary

    old = {"decode": {"n_answer": 2, "decode_passes": 3, "n_drafted": 1, "n_accepted": 1}}  # written by 249bf45
    assert decode_summary([old]) == {"tokens_per_pass": None, "accepted_share": None}
    new = {"decode": {**old["decode"], "n_decoded": 3}}
    assert decode_summary([new]) == {"tokens_per_pass": 1.0, "accepted_share": 1.0}
