"""The command line on a new user's inputs: settings no strategy reads, lengths past the model,
damaged frames, an interrupted run, files nobody asked for, and the words of the summaries."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image
from typer.testing import CliRunner

import freqcache_hf.cli.bench  # noqa: F401  (bound to the real load_model before a test patches it)
from freqcache_hf.bundled import DEMO_FRAMES
from freqcache_hf.cli.app import app


@pytest.fixture()
def runner() -> CliRunner:
    return CliRunner()


def frames_folder(tmp_path: Path, count: int) -> Path:
    folder = tmp_path / "frames"
    folder.mkdir()
    for index in range(count):
        with Image.open(DEMO_FRAMES / f"{3 * index:04d}.jpg") as image:
            image.convert("RGB").resize((112, 112)).save(folder / f"frame{index}.png")
    return folder


# --- settings no strategy reads, values that can never pass ------------------------------------


@pytest.mark.parametrize(
    ("args", "fragment"),
    [(["--strategies", "none", "--set", "alpha_max=0.5"], "--set alpha_max=0.5: no arm here reads settings"),
     (["--strategies", "none,visual", "--set", "alpha_max=0.5"], "strategy 'visual' does not read 'alpha_max'"),
     (["--strategies", "none,visual,freqcache", "--set", "threshold=0.5"],
      "strategy 'freqcache' does not read 'threshold' (it reads: block_size"),
     (["--strategies", "visual", "--set", "threshold=1.5"], "1.5 would reuse nothing"),
     (["--strategies", "naive-freq", "--set", "threshold=2"], "2.0 would reuse nothing"),
     (["--strategies", "visual", "--set", "freqcache.alpha_max=0.5"], "'freqcache' is not an arm here"),
     (["--strategies", "freqcache-fixed-budget", "--set", "alpha_max=0.5"], "does not read alpha_max")],
)  # fmt: skip
@pytest.mark.parametrize("command", ["bench", "eval"])
def test_a_setting_that_would_go_unused_is_refused(runner, no_model_loading, tmp_path, command, args, fragment,
                                                   one_line_error):  # fmt: skip
    path = [str(frames_folder(tmp_path, 1))] if command == "bench" else []
    one_line_error(runner.invoke(app, [command, *path, *args]), fragment)


def test_a_setting_given_to_one_strategy_reaches_it(runner, tiny_model_dir, tmp_path):
    out = tmp_path / "out"
    result = runner.invoke(app, ["bench", str(frames_folder(tmp_path, 2)), "--model", tiny_model_dir,
                                 "--strategies", "none,visual,freqcache", "--set", "visual.threshold=0",
                                 "--set", "visual.top_k=1", "--max-new-tokens", "1", "--out", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    summary = json.loads((out / "bench.json").read_text())["summary"]["strategies"]
    assert summary["visual"]["mean_reuse"] == 1.0  # threshold 0 and top_k 1: every token reused


def test_run_refuses_a_setting_for_another_strategy(runner, no_model_loading, tmp_path, one_line_error):
    result = runner.invoke(app, ["run", str(frames_folder(tmp_path, 1)), "-i", "Go.", "--set", "visual.threshold=1"])
    one_line_error(result, "--set visual.threshold=1: 'visual' is not an arm here (arms: freqcache)")


@pytest.mark.parametrize("command", ["run", "bench"])
def test_an_answer_longer_than_the_models_positions_is_refused_before_loading(
    runner, tiny_model_dir, tmp_path, monkeypatch, command, one_line_error
):
    import transformers

    def refuse(*args, **kwargs):
        raise AssertionError("the weights were loaded before the error")

    monkeypatch.setattr(transformers.AutoModelForImageTextToText, "from_pretrained", refuse)
    args = [command, str(frames_folder(tmp_path, 1)), "--model", tiny_model_dir, "--max-new-tokens", "100000"]
    result = runner.invoke(app, args + (["-i", "Go."] if command == "run" else []))
    one_line_error(result, "--max-new-tokens 100000 passes the model's 4096 positions")


# --- input checked before anything heavy, damaged frames before the table ----------------------


def test_bench_answers_a_missing_path_before_importing_torch(tmp_path):
    code = (
        "import atexit, sys\n"
        "atexit.register(lambda: print('torch' in sys.modules, file=sys.stderr))\n"
        "from freqcache_hf.cli.app import main\n"
        f"sys.argv = ['freqcache', 'bench', {str(tmp_path / 'missing')!r}]\n"
        "main()\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "does not exist" in done.stderr
    assert done.stderr.strip().splitlines()[-1] == "False", done.stderr  # torch never imported


def test_a_folder_of_damaged_frames_fails_before_the_model_and_the_table(runner, tmp_path, monkeypatch,
                                                                          one_line_error):  # fmt: skip
    import freqcache_hf.cli.runner as runner_module

    def refuse(*args, **kwargs):
        raise AssertionError("the model was loaded before the error")

    monkeypatch.setattr(runner_module, "load_model", refuse)
    folder = tmp_path / "broken"
    folder.mkdir()
    for index in range(3):
        (folder / f"{index}.jpg").write_bytes(b"\xff\xd8\xff not a jpeg")
    result = runner.invoke(app, ["run", str(folder), "-i", "Go."])
    one_line_error(result, f"no readable frame in {folder}")
    assert result.stdout == ""  # no header before the error
    assert result.stderr.count("warning: skipping") == 3


def test_bench_without_out_writes_no_files(runner, tiny_model_dir, tmp_path, monkeypatch):
    frames = frames_folder(tmp_path, 2)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    result = runner.invoke(app, ["bench", str(frames), "--model", tiny_model_dir, "--strategies", "none,freqcache",
                                 "--max-new-tokens", "1"])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    assert list(work.iterdir()) == []
    assert "no files written (--out DIR keeps bench.json" in result.stderr


# --- an interrupted run still closes its JSON --------------------------------------------------


def test_ctrl_c_ends_the_json_with_a_summary_marked_interrupted(runner, tiny_model_dir, tmp_path, monkeypatch):
    import freqcache_hf.cli.runner as runner_module

    real_run = runner_module.run

    def interrupted_after_two(prepared, log):
        for count, record in enumerate(real_run(prepared, log)):
            yield record
            if count == 1:
                raise KeyboardInterrupt

    monkeypatch.setattr(runner_module, "run", interrupted_after_two)
    out = tmp_path / "run.jsonl"
    result = runner.invoke(app, ["run", str(frames_folder(tmp_path, 4)), "-i", "Go.", "--model", tiny_model_dir,
                                 "--max-new-tokens", "1", "--json", str(out)])  # fmt: skip
    assert result.exit_code == 130, result.stderr
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["type"] for r in records] == ["step", "step", "summary"]
    assert records[-1]["interrupted"] is True and records[-1]["steps"] == 2
    assert "2 steps, strategy freqcache: mean reuse" in result.stdout  # the partial summary is printed
    assert "interrupted after 2 steps" in result.stderr


def test_a_whole_run_is_not_marked_interrupted(runner, tiny_model_dir, tmp_path):
    result = runner.invoke(app, ["run", str(frames_folder(tmp_path, 1)), "-i", "Go.", "--model", tiny_model_dir,
                                 "--max-new-tokens", "1", "--format", "json"])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    records = [json.loads(line) for line in result.stdout.splitlines()]
    assert records[-1]["interrupted"] is False
    assert records[0]["recomputed"] == {"first step": records[0]["n_tokens"]}


# --- words ----------------------------------------------------------------------------------------


def test_one_step_and_one_episode_are_singular(runner, tiny_model_dir, tmp_path, capsys):
    result = runner.invoke(app, ["run", str(frames_folder(tmp_path, 1)), "-i", "Go.", "--model", tiny_model_dir,
                                 "--max-new-tokens", "1"])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    assert "\n1 step, strategy freqcache" in result.stdout
    from freqcache_hf.cli.evaluate import EvalOptions, print_table

    print_table([], EvalOptions(episodes=1, max_steps=1))
    printed = capsys.readouterr().out
    assert "1 test episode from #0" in printed and "max 1 step," in printed


def test_miniworld_says_nothing_about_multisampling(rendering):
    code = (
        "import os; os.environ['PYGLET_HEADLESS'] = 'True'\nfrom freqcache_nav.world import world\nworld(); world()\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "num_samples" not in done.stdout + done.stderr


# --- labelled arms: one strategy twice, cache settings per arm -----------------------------------


@pytest.mark.parametrize(
    ("entries", "settings", "fragment"),
    [(["none", "freqcache", "visual"], {"alpha_max": 0.6}, "strategy 'visual' does not read 'alpha_max'"),
     (["none", "a=freqcache", "a=visual"], {}, "two arms are labelled 'a'"),
     (["none", "d2=freqcache"], {"d2.max_depth": -1}, "max_depth must be at least 0"),
     (["none", "img=freqcache"], {"img.depth_action": "frame"}, "depth_action must be one of"),
     (["none", "b=freqcache"], {"b.blend_share": 2}, "blend_share must be between 0 and 1"),
     (["none", "x=fast"], {}, "unknown strategy 'fast'"),
     (["none", "stock=none"], {}, "the stock arm takes no label")],
)  # fmt: skip
def test_bad_arms_are_one_line(entries, settings, fragment):
    from freqcache_hf.cli.checks import RunError, parse_arms

    with pytest.raises(RunError, match=fragment):
        parse_arms(entries, settings)


def test_a_labelled_arm_gets_its_own_cache_settings():
    from freqcache_hf.cli.checks import parse_arms

    arms = parse_arms(["none", "freqcache", "store-off=freqcache", "d2=freqcache"],
                      {"store-off.max_bytes": 0, "d2.max_depth": 2, "alpha_max": 0.6})  # fmt: skip
    assert list(arms) == ["none", "freqcache", "store-off", "d2"]
    assert arms["store-off"].strategy == "freqcache" and arms["store-off"].cache == {"max_bytes": 0}
    assert arms["d2"].cache == {"max_depth": 2} and arms["freqcache"].cache == {}
    assert all(arms[name].settings == {"alpha_max": 0.6} for name in ("freqcache", "store-off", "d2"))
    assert arms["none"].settings == {} and arms["none"].cache == {}
