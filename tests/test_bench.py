"""`freqcache bench`: outputs, and fidelity that is exact where the design promises it."""

from __future__ import annotations

import csv
import json
import statistics
from pathlib import Path

import pytest
import torch
from cli_helpers import frames_folder
from PIL import Image
from typer.testing import CliRunner

from freqcache_cli.app import app
from freqcache_cli.bench import BenchOptions, run_bench
from freqcache_hf.bundled import DEMO_FRAMES

EXAMPLES = DEMO_FRAMES


def repeated_frame(tmp_path: Path, count: int = 3) -> Path:
    folder = tmp_path / "same"
    folder.mkdir()
    with Image.open(EXAMPLES / "0003.jpg") as image:
        frame = image.convert("RGB").resize((196, 140))
    for index in range(count):
        frame.save(folder / f"{index}.png")
    return folder


def quiet(_: str) -> None:
    pass


def test_bench_writes_its_outputs_for_every_strategy(tiny_model_dir, tmp_path):
    runner = CliRunner()
    args = ["bench", str(EXAMPLES), "--model", tiny_model_dir, "--max-steps", "3", "--max-new-tokens", "2",
            "--flops-steps", "3", "--out", str(tmp_path / "out")]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.stderr
    assert "freqcache bench" in result.stdout and "means over steps 1..2" in result.stdout
    assert "speedup" in result.stdout.splitlines()[2] and "higher is faster" in result.stdout
    data = json.loads((tmp_path / "out" / "bench.json").read_text())
    names = set(data["summary"]["strategies"])
    assert {"none", "freqcache", "freqcache-paper", "visual", "naive-freq", "freqcache-no-edge"} <= names
    for values in data["summary"]["strategies"].values():
        assert values["speedup"] > 0.0 and "latency_ratio" not in values  # one name, one meaning
        # At most twice stock's FLOPs: the margin check (on random weights it fires) runs a step twice.
        assert 0.0 <= values["mean_reuse"] <= 1.0 and 0.0 < values["prefill_flops_ratio"] <= 2.0
        assert values["kl_mean"] >= 0.0 and 0.0 <= values["token_agreement"] <= 1.0
    with (tmp_path / "out" / "bench.csv").open() as handle:
        assert {row["strategy"] for row in csv.DictReader(handle)} == names
    assert Image.open(tmp_path / "out" / "bench.png").size == (1280, 420)


def test_fidelity_tells_an_equal_output_from_a_changed_one():
    from types import SimpleNamespace

    from freqcache_cli.bench import fidelity

    logits = torch.tensor([[2.0, 0.5, -1.0, 0.0]])

    def output(first_logits, tokens):
        return SimpleNamespace(logits=[first_logits], sequences=torch.tensor([[7, 8, *tokens]]))

    reference = output(logits, [1, 2])
    same = fidelity(reference, output(logits.clone(), [1, 2]), prompt_length=2)
    assert same == {"kl": 0.0, "agreement": 1.0}
    changed = fidelity(reference, output(logits.flip(-1), [1, 3]), prompt_length=2)
    assert changed["kl"] > 0.5 and changed["agreement"] == 0.5


EDGE_READERS = ("freqcache", "freqcache-paper", "freqcache-no-migration")  # freqcache-no-edge has no edge_lambda


@pytest.mark.parametrize(
    "settings",
    [
        {"alpha_min": 0.0, "alpha_max": 0.0},
        {"alpha_min": 1.0, "alpha_max": 1.0, **{f"{name}.edge_lambda": 1e9 for name in EDGE_READERS}},
    ],
    ids=["nothing reused", "everything reused"],
)
def test_identical_frames_are_exact_for_the_freqcache_family(tiny_model_dir, tmp_path, settings):
    # Identical frames in the same (qwen) prompt: the whole prompt is the exact prefix of the last one,
    # so every token is reused exactly, whatever the strategy's settings, and the answer is the
    # full-compute answer.
    strategies = ["freqcache", "freqcache-paper", "freqcache-no-migration", "freqcache-no-edge"]
    options = BenchOptions(source=repeated_frame(tmp_path), strategies=strategies, instruction="Go.",
                           model=Path(tiny_model_dir), max_new_tokens=3, flops_steps=2, out_dir=tmp_path / "out",
                           settings=settings, prompt_template="qwen", resize=None)  # fmt: skip
    results = run_bench(options, quiet)["strategies"]
    for name in strategies:
        assert results[name]["kl_max"] < 1e-9, name
        assert results[name]["token_agreement"] == 1.0, name
        assert results[name]["mean_reuse"] == 1.0, name


def test_bench_rejects_an_unknown_strategy(tiny_model_dir, tmp_path):
    result = CliRunner().invoke(app, ["bench", str(EXAMPLES), "--model", tiny_model_dir, "--strategies", "none,fast"])
    assert result.exit_code == 2 and "unknown strategy 'fast'" in result.stderr


def test_bench_with_history_frames(tiny_model_dir, tmp_path):
    # Random weights tie on nearly every answer token: the margin check off, so the reuse shows.
    options = BenchOptions(source=EXAMPLES, strategies=["none", "freqcache"], instruction="Go.",
                           model=Path(tiny_model_dir), max_steps=4, max_new_tokens=2, prompt_template="internvla-n1",
                           history=8, resize=None, out_dir=tmp_path / "out",
                           settings={"min_answer_margin": None})  # fmt: skip
    run_bench(options, quiet)
    rows = [row for row in json.loads((tmp_path / "out" / "bench.json").read_text())["steps"]
            if row["strategy"] == "freqcache"]  # fmt: skip
    assert [row["n_tokens"] // 247 for row in rows] == [1, 2, 3, 4]  # 540x360 frames: 247 tokens each
    assert rows[-1]["n_reused"] >= 2 * 247  # the history frames moved from the last prompt


# --- bench's output on few steps ------------------------------------------------------------------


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


def test_bench_on_one_frame_says_it_is_step_0(runner, tiny_model_dir, tmp_path):
    result = runner.invoke(app, ["bench", str(frames_folder(tmp_path, 1)), "--model", tiny_model_dir,
                                 "--strategies", "none,freqcache", "--max-new-tokens", "1", "--out",
                                 str(tmp_path / "out")])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    first = result.stdout.splitlines()[0]
    assert first.startswith("freqcache bench: 1 step, step 0 only") and "1..N" not in result.stdout, first
    assert json.loads((tmp_path / "out" / "bench.json").read_text())["summary"]["measured_steps"] == [0, 0]
