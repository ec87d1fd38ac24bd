"""Defects new users hit in the command line: `run --demo`, a light import, write errors, the
eval seed range, one speedup for bench and eval, bench progress and figure, a locked --json file,
broken symlinks, a one-frame bench and step 0's mask."""

from __future__ import annotations

import json
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import one_line_error
from PIL import Image
from typer.testing import CliRunner

from freqcache_cli.app import app
from freqcache_hf.bundled import DEMO_FRAMES


@pytest.fixture()
def runner() -> CliRunner:
    return CliRunner()


def json_records(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def frames_folder(tmp_path: Path, count: int, name: str = "frames") -> Path:
    folder = tmp_path / name
    folder.mkdir()
    for index in range(count):
        with Image.open(DEMO_FRAMES / f"{3 * index:04d}.jpg") as image:
            image.convert("RGB").resize((196, 140)).save(folder / f"frame{index}.png")
    return folder


# --- 1. run --demo ------------------------------------------------------------------------------


def test_run_demo_uses_the_bundled_frames(runner, tiny_model_dir):
    # No PATH and no --instruction: the demo brings both.
    result = runner.invoke(app, ["run", "--demo", "--model", tiny_model_dir, "--max-steps", "2",
                                 "--max-new-tokens", "1", "--format", "json"])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    steps = [r for r in json_records(result.stdout) if r["type"] == "step"]
    assert [r["frame"] for r in steps] == ["0000.jpg", "0003.jpg"]
    assert str(DEMO_FRAMES) in result.stderr  # the input note names the bundled folder


@pytest.mark.parametrize(
    ("args", "fragment"),
    [([], "missing PATH"), (["--demo", str(DEMO_FRAMES)], "give PATH or --demo, not both")],
)
def test_run_needs_exactly_one_of_path_and_demo(runner, no_model_loading, args, fragment):
    one_line_error(runner.invoke(app, ["run", *args, "-i", "Go."]), fragment)


# --- 2. a light import --------------------------------------------------------------------------

LIGHT_CHECK = """
import sys
HEAVY = ("torch", "transformers", "numpy", "PIL", "av", "datasets", "accelerate")
from typer.testing import CliRunner
from freqcache_cli.app import app

runner = CliRunner()
version = runner.invoke(app, ["version"])
missing = runner.invoke(app, ["run", "/no/such/dir", "-i", "x"])
print(json.dumps({"version": [version.exit_code, version.stdout], "missing": [missing.exit_code, missing.stderr],
                  "heavy": sorted(m for m in HEAVY if m in sys.modules)}))
"""


def test_version_and_a_missing_path_import_nothing_heavy():
    # Holds once `import freqcache_hf` itself is light (no torch or Transformers in the package's
    # __init__); the CLI's own modules import them only inside the commands that need them.
    done = subprocess.run([sys.executable, "-c", "import json\n" + LIGHT_CHECK], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["version"][0] == 0 and report["version"][1].strip()
    assert report["missing"][0] == 2 and "error: /no/such/dir does not exist" in report["missing"][1]
    assert report["heavy"] == [], report


# --- 3. a write error is one line ---------------------------------------------------------------

needs_dev_full = pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")


@needs_dev_full
def test_run_json_to_a_full_disk_is_one_line(runner, tiny_model_dir, tmp_path):
    result = runner.invoke(app, ["run", str(frames_folder(tmp_path, 2)), "-i", "Go.", "--model", tiny_model_dir,
                                 "--max-new-tokens", "1", "--json", "/dev/full"])  # fmt: skip
    one_line_error(result, "cannot write --json /dev/full: No space left on device")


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


# --- 4. the eval seed range ---------------------------------------------------------------------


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


# --- 5. one speedup -----------------------------------------------------------------------------


def test_bench_and_eval_print_the_same_speedup(fake_eval, runner):
    from freqcache_cli.bench import summarise_bench
    from freqcache_cli.evaluate import summarise

    # Stock 100 ms, strategy 50 ms: both say 2.00x under "speedup", and so does their JSON.
    rows = [{"strategy": name, "step": step, "latency_ms": ms, "reuse_ratio": 0.0, "kl": 0.0, "agreement": 1.0,
             "hidden_cosine": 1.0, "analysis_ms": 0.0, "flushed": False}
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


def test_bench_prints_speedup_and_flops_progress(runner, tiny_model_dir, tmp_path):
    result = runner.invoke(app, ["bench", str(frames_folder(tmp_path, 3)), "--model", tiny_model_dir,
                                 "--strategies", "none,freqcache", "--max-new-tokens", "1", "--out",
                                 str(tmp_path / "out")])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    lines = result.stdout.splitlines()
    assert "means over steps 1..2" in lines[0]
    assert "speedup: stock latency ÷ the strategy's, higher is faster" in lines[1]
    header = lines[2].split()
    assert "speedup" in header and "latency" not in header
    data = json.loads((tmp_path / "out" / "bench.json").read_text())
    rows = [r for r in data["steps"] if r["step"] > 0]
    none = {r["step"]: r["latency_ms"] for r in rows if r["strategy"] == "none"}
    mine = {r["step"]: r["latency_ms"] for r in rows if r["strategy"] == "freqcache"}
    speedup = data["summary"]["strategies"]["freqcache"]["speedup"]
    assert speedup == pytest.approx(statistics.median(none[s] / mine[s] for s in none))
    assert f"{speedup:.2f}x" in next(line for line in lines[3:] if line.split()[0] == "freqcache")
    # The FLOP counter's replay reports each step on stderr.
    assert "counting prefill FLOPs" in result.stderr
    assert "FLOPs replay: step 3/3 done" in result.stderr


# --- 6. the bench figure ------------------------------------------------------------------------


def test_labels_of_coinciding_points_do_not_overlap():
    from PIL import ImageDraw, ImageFont

    from freqcache_hf.plotting import overlaps, place_labels

    draw = ImageDraw.Draw(Image.new("RGB", (640, 420)))
    names = ["freqcache", "freqcache-paper", "freqcache-no-migration", "freqcache-no-edge",
             "freqcache-fixed-budget", "visual"]  # fmt: skip
    bounds = (80.0, 48.0, 620.0, 360.0)
    boxes = place_labels(draw, [(150.0, 200.0)] * 6, names, ImageFont.load_default(), bounds)
    for k, box in enumerate(boxes):
        assert bounds[0] <= box[0] and box[2] <= bounds[2] and bounds[1] <= box[1] and box[3] <= bounds[3]
        assert not any(overlaps(box, other) for other in boxes[k + 1 :]), (k, boxes)


@pytest.mark.parametrize("values", [[0.0, 6.9e-4, 1.3e-3, 3.3e-4, 1.2e-2, 1.5e-3], [0.0, 0.0], [2e-5, 3e-1]])
def test_kl_ticks_are_whole_decades(values):
    from freqcache_cli.figures import log_kl_axis

    logs, (low, high), ticks = log_kl_axis(values)
    assert all(re.fullmatch(r"1e-?\d+", label) for _, label in ticks), ticks
    assert all(low <= value <= high for value, _ in ticks) and all(low <= y <= high for y in logs if y is not None)
    assert [y is None for y in logs] == [v < 1e-9 for v in values]  # exact values are drawn apart, not as a decade
    assert 2 <= len(ticks) <= 7


def test_bench_figure_draws_coinciding_strategies(tmp_path):
    from freqcache_cli.figures import bench_figure

    names = ["none", "freqcache", "freqcache-paper", "freqcache-no-edge", "visual", "naive-freq"]
    values = {"median_latency_ms": 12.0, "speedup": 1.0}
    results = {"steps": 3, "measured_steps": [1, 2],
               "strategies": {name: {"mean_reuse": 0.0 if name == "none" else 0.1, "kl_mean": 0.0 if name == "none"
                                     else 1e-3, **values} for name in names}}  # fmt: skip
    rows = [{"strategy": name, "step": step, "latency_ms": 10.0 + step} for name in names for step in range(3)]
    assert bench_figure(results, rows).size == (1280, 420)


# --- 7. one --json file, one writer -------------------------------------------------------------


def test_a_json_file_takes_one_writer(tmp_path):
    from freqcache_cli.checks import RunError
    from freqcache_cli.jsonl import JsonSink

    path = tmp_path / "run.jsonl"
    first, second = JsonSink(path), JsonSink(path)
    first.write({"step": 0})
    with pytest.raises(RunError, match="is being written by another freqcache process"):
        second.write({"step": 99})
    first.write({"step": 1})
    first.close()
    assert json_records(path.read_text()) == [{"step": 0}, {"step": 1}]
    second.write({"step": 0})  # free again: a new run starts the file afresh
    second.close()
    assert json_records(path.read_text()) == [{"step": 0}]


def test_a_sink_that_never_wrote_leaves_no_file(tmp_path):
    from freqcache_cli.jsonl import JsonSink

    sink = JsonSink(tmp_path / "new.jsonl")
    sink.acquire()
    sink.close()
    assert not (tmp_path / "new.jsonl").exists()


def test_run_refuses_a_json_file_another_run_holds(runner, tmp_path, no_model_loading):
    import fcntl

    path = tmp_path / "run.jsonl"
    path.write_text('{"step": 0}\n')
    with path.open("a") as holder:
        fcntl.flock(holder.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        result = runner.invoke(app, ["run", str(DEMO_FRAMES), "-i", "Go.", "--json", str(path)])
    one_line_error(result, f"--json {path} is being written by another freqcache process")
    assert path.read_text() == '{"step": 0}\n'


# --- 8. broken symlinks -------------------------------------------------------------------------


def test_symlinks_that_dangle_or_loop_are_warned_about(runner, tiny_model_dir, tmp_path):
    folder = frames_folder(tmp_path, 2)
    (folder / "frame1a.jpg").symlink_to(tmp_path / "nowhere.jpg")
    (folder / "frame1b.jpg").symlink_to(folder / "frame1b.jpg")  # a loop
    result = runner.invoke(app, ["run", str(folder), "-i", "Go.", "--model", tiny_model_dir, "--max-new-tokens",
                                 "1", "--format", "json"])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    for name in ("frame1a.jpg", "frame1b.jpg"):
        assert f"warning: skipping {name}: not a readable image" in result.stderr, result.stderr
    assert "4 image files" in result.stderr
    assert [r["frame"] for r in json_records(result.stdout) if r["type"] == "step"] == ["frame0.png", "frame1.png"]


# --- 9. a one-frame bench -----------------------------------------------------------------------


def test_bench_on_one_frame_says_it_is_step_0(runner, tiny_model_dir, tmp_path):
    result = runner.invoke(app, ["bench", str(frames_folder(tmp_path, 1)), "--model", tiny_model_dir,
                                 "--strategies", "none,freqcache", "--max-new-tokens", "1", "--out",
                                 str(tmp_path / "out")])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    first = result.stdout.splitlines()[0]
    assert first.startswith("freqcache bench: 1 step, step 0 only") and "1..N" not in result.stdout, first
    assert json.loads((tmp_path / "out" / "bench.json").read_text())["summary"]["measured_steps"] == [0, 0]


# --- 10. a mask for every step ------------------------------------------------------------------


def test_save_masks_writes_step_0_all_recomputed(runner, tiny_model_dir, tmp_path):
    masks = tmp_path / "masks"
    result = runner.invoke(app, ["run", str(frames_folder(tmp_path, 2)), "-i", "Go.", "--model", tiny_model_dir,
                                 "--max-new-tokens", "1", "--prompt-template", "qwen", "--save-masks",
                                 str(masks)])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    assert sorted(p.name for p in masks.iterdir()) == ["step0000.png", "step0001.png"]
    import numpy as np

    from freqcache_hf.plotting import mask_overlay

    plain = Image.new("RGB", (56, 28), (100, 100, 100))
    red = np.asarray(mask_overlay(plain, None), dtype=int)
    assert (red[..., 0] > red[..., 1]).all() and (red[..., 0] > red[..., 2]).all()  # every token red


# --- a checkpoint whose files are there but damaged -----------------------------------------------


def test_a_damaged_checkpoint_is_one_line(runner, tiny_model_dir, tmp_path):
    import shutil

    damaged = tmp_path / "damaged"
    shutil.copytree(tiny_model_dir, damaged)
    weights = damaged / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])  # truncated
    result = runner.invoke(app, ["run", "--demo", "--model", str(damaged), "--max-steps", "1"])
    one_line_error(result, f"cannot load the checkpoint {damaged}")
