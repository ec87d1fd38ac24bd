"""The command line on a new user's inputs: settings no strategy reads, lengths past the model,
damaged frames, an interrupted run, files nobody asked for, and the words of the summaries."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import frames_folder as shared_frames_folder

import freqcache_cli.bench  # noqa: F401  (bound to the real load_model before a test patches it)
from freqcache_cli.app import app
from freqcache_hf.bundled import DEMO_FRAMES


def frames_folder(tmp_path: Path, count: int) -> Path:
    """``count`` bundled frames at 112x112: four tokens a side, the fewest a step costs."""
    return shared_frames_folder(tmp_path, count, size=(112, 112))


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
        "from freqcache_cli.app import main\n"
        f"sys.argv = ['freqcache', 'bench', {str(tmp_path / 'missing')!r}]\n"
        "main()\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "does not exist" in done.stderr
    assert done.stderr.strip().splitlines()[-1] == "False", done.stderr  # torch never imported


def test_a_folder_of_damaged_frames_fails_before_the_model_and_the_table(runner, tmp_path, monkeypatch,
                                                                          one_line_error):  # fmt: skip
    import freqcache_cli.runner as runner_module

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
    import freqcache_cli.runner as runner_module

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
    from freqcache_cli.evaluate import EvalOptions, print_table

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
    from freqcache_cli.checks import RunError, parse_arms

    with pytest.raises(RunError, match=fragment):
        parse_arms(entries, settings)


def test_a_labelled_arm_gets_its_own_cache_settings():
    from freqcache_cli.checks import parse_arms

    arms = parse_arms(["none", "freqcache", "store-off=freqcache", "d2=freqcache"],
                      {"store-off.max_bytes": 0, "d2.max_depth": 2, "alpha_max": 0.6})  # fmt: skip
    assert list(arms) == ["none", "freqcache", "store-off", "d2"]
    assert arms["store-off"].strategy == "freqcache" and arms["store-off"].settings.cache.max_bytes == 0
    assert arms["d2"].settings.given == {"alpha_max": 0.6, "max_depth": 2}
    assert arms["freqcache"].settings.given == {"alpha_max": 0.6} and arms["freqcache"].settings.cache.max_depth is None
    assert all(arms[name].settings.strategy.config.alpha_max == 0.6 for name in ("freqcache", "store-off", "d2"))
    assert arms["none"].settings is None and arms["none"].strategy == "none"


# --- random weights: every checkpoint this project writes says so, and is run as the embedded one --


def embedded_home(tmp_path: Path, tiny_model_dir: str, monkeypatch) -> Path:
    """A ``FREQCACHE_HOME`` whose embedded default is the tiny checkpoint (built in seconds, not the
    mini one's minute), so that the commands' default-model path runs as a new user's does."""
    import shutil

    home = tmp_path / "home"
    shutil.copytree(tiny_model_dir, home / "mini-seed0")
    monkeypatch.setenv("FREQCACHE_HOME", str(home))
    return home


def test_bench_runs_on_the_embedded_default_and_says_the_margin_check_is_off_once(runner, tiny_model_dir,
                                                                                 tmp_path, monkeypatch):  # fmt: skip
    embedded_home(tmp_path, tiny_model_dir, monkeypatch)
    result = runner.invoke(app, ["bench", str(frames_folder(tmp_path, 2)), "--strategies", "none,freqcache,a=freqcache",
                                 "--max-new-tokens", "1"])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    assert result.stderr.count("note: the margin check is off: this checkpoint has random weights") == 1
    assert "freqcache bench: 2 steps" in result.stdout


def test_a_tiny_model_checkpoint_is_run_as_the_embedded_one(runner, tiny_model_dir, tmp_path):
    import json as json_module

    assert json_module.loads((Path(tiny_model_dir) / "config.json").read_text())["freqcache_random_weights"] is True
    result = runner.invoke(app, ["run", str(frames_folder(tmp_path, 2)), "-i", "Go.", "--model", tiny_model_dir,
                                 "--max-new-tokens", "1", "--format", "json"])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    assert "note: the margin check is off" in result.stderr
    steps = [json.loads(line) for line in result.stdout.splitlines()][:-1]
    assert "low margin" not in steps[1]["recomputed"] and steps[1]["n_reused"] > 0


def test_an_embedded_checkpoint_built_before_the_mark_is_built_again(tiny_model_dir, tmp_path, monkeypatch):
    import shutil

    from freqcache_cli.runner import default_model_dir

    old = tmp_path / "home" / "tiny-seed0"
    shutil.copytree(tiny_model_dir, old)
    config = json.loads((old / "config.json").read_text())
    del config["freqcache_random_weights"]
    (old / "config.json").write_text(json.dumps(config))
    monkeypatch.setenv("FREQCACHE_HOME", str(tmp_path / "home"))
    assert default_model_dir("tiny") == old
    assert json.loads((old / "config.json").read_text())["freqcache_random_weights"] is True
    assert [p.name for p in (tmp_path / "home").iterdir()] == ["tiny-seed0"]  # no staging left behind


def test_a_trained_checkpoint_keeps_the_margin_check():
    from freqcache_nav.bundled import DEFAULT_POLICY

    assert "freqcache_random_weights" not in json.loads((DEFAULT_POLICY / "config.json").read_text())


# --- Ctrl-C: a long command keeps what it finished ------------------------------------------------


def test_ctrl_c_in_bench_keeps_the_steps_every_arm_finished(runner, tiny_model_dir, tmp_path, monkeypatch):
    import freqcache_cli.bench as bench_module

    real_step = bench_module.one_step

    def cut_at_step_2(bench, step):
        if step == 2:
            raise KeyboardInterrupt
        return real_step(bench, step)

    monkeypatch.setattr(bench_module, "one_step", cut_at_step_2)
    out = tmp_path / "out"
    result = runner.invoke(app, ["bench", str(frames_folder(tmp_path, 4)), "--model", tiny_model_dir, "--strategies",
                                 "none,freqcache", "--max-new-tokens", "1", "--out", str(out)])  # fmt: skip
    assert result.exit_code == 130, result.stderr
    assert "freqcache bench: 2 steps (interrupted)" in result.stdout and "interrupted after 2 steps" in result.stderr
    data = json.loads((out / "bench.json").read_text())
    assert data["summary"]["interrupted"] is True and {row["step"] for row in data["steps"]} == {0, 1}
    assert data["summary"]["strategies"]["freqcache"]["prefill_flops_ratio"] is None  # the replay never ran
    assert (out / "bench.png").is_file()


def test_ctrl_c_in_eval_keeps_the_episodes_finished(runner, policy_model_dir, tmp_path, monkeypatch, rendering):
    import freqcache_nav.evaluate as harness

    real_episode, calls = harness.run_strategy_episode, []

    def cut_in_the_second_episode(loaded, name, index, run):
        calls.append(index)
        if len(calls) == 3:  # episode 1's first arm: episode 0 is done
            raise KeyboardInterrupt
        return real_episode(loaded, name, index, run)

    monkeypatch.setattr(harness, "run_strategy_episode", cut_in_the_second_episode)
    json_path, out = tmp_path / "eval.jsonl", tmp_path / "figures"
    result = runner.invoke(app, ["eval", "--model", policy_model_dir, "--episodes", "3", "--max-steps", "2",
                                 "--json", str(json_path), "--out", str(out)])  # fmt: skip
    assert result.exit_code == 130, result.stderr
    rows = [json.loads(line) for line in json_path.read_text().splitlines()]
    assert [(r["type"], r["strategy"]) for r in rows] == [("episode", "none"), ("episode", "freqcache"),
                                                          ("summary", "none"), ("summary", "freqcache")]  # fmt: skip
    assert all(r["interrupted"] and r["episodes"] == 1 for r in rows if r["type"] == "summary")
    assert "interrupted: 1 of 3 done" in result.stdout and (out / "eval.png").is_file()


@pytest.mark.slow
def test_ctrl_c_ends_a_two_process_eval_with_what_it_finished(policy_model_dir, tmp_path, rendering):
    """A real SIGINT to the process group, as a terminal's Ctrl-C sends it to the parent and its workers."""
    import os
    import signal
    import time

    json_path = tmp_path / "eval.jsonl"
    command = [sys.executable, "-m", "freqcache_cli.app", "eval", "--model", policy_model_dir, "--episodes", "8",
               "--max-steps", "30", "--processes", "2", "--json", str(json_path)]  # fmt: skip

    def interruptible() -> None:  # a shell's background job starts with Ctrl-C ignored; a terminal's does not
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True, preexec_fn=interruptible)  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and process.poll() is None:
            if json_path.is_file() and len(json_path.read_text().splitlines()) >= 2:
                break
            time.sleep(0.5)
        assert process.poll() is None, process.communicate()[1][-2000:]
        os.killpg(process.pid, signal.SIGINT)
        stdout, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode == 130, stderr[-2000:]
    rows = [json.loads(line) for line in json_path.read_text().splitlines()]
    summaries = [r for r in rows if r["type"] == "summary"]
    assert len(summaries) == 2 and all(s["interrupted"] and 1 <= s["episodes"] < 8 for s in summaries)
    assert "interrupted" in stdout and "Traceback" not in stderr


# --- --json -: JSON lines on stdout ---------------------------------------------------------------


def test_run_json_dash_writes_json_lines_on_stdout_and_the_table_on_stderr(runner, tiny_model_dir, tmp_path,
                                                                           monkeypatch):  # fmt: skip
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["run", str(frames_folder(tmp_path, 2)), "-i", "Go.", "--model", tiny_model_dir,
                                 "--max-new-tokens", "1", "--json", "-"])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    records = [json.loads(line) for line in result.stdout.splitlines()]  # every line of stdout is JSON
    assert [r["type"] for r in records] == ["step", "step", "summary"]
    assert "freqcache run: strategy freqcache" in result.stderr and not (tmp_path / "-").exists()


def test_eval_json_dash_writes_json_lines_on_stdout(runner, policy_model_dir, tmp_path, monkeypatch, rendering):
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["eval", "--model", policy_model_dir, "--episodes", "1", "--max-steps", "2",
                                 "--json", "-"])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    assert [json.loads(line)["type"] for line in result.stdout.splitlines()] == ["episode"] * 2 + ["summary"] * 2
    assert "SR" in result.stderr and not (tmp_path / "-").exists()


# --- bench's timings are warm ---------------------------------------------------------------------


def test_bench_times_every_arm_warm(runner, tiny_model_dir, tmp_path, monkeypatch):
    """A fake clock on which the process's first generate is slow (as the first call pays for what a
    process does once): one frame, every arm the same computation, so every speedup is 1."""
    from transformers import Qwen2_5_VLForConditionalGeneration

    import freqcache_hf.timing as timing

    calls = [0]
    real_generate = Qwen2_5_VLForConditionalGeneration.generate

    def counted(self, *args, **kwargs):
        calls[0] += 1
        return real_generate(self, *args, **kwargs)

    def fake_clock(call, device):
        cold = calls[0] == 0
        return call(), 100.0 if cold else 10.0

    monkeypatch.setattr(Qwen2_5_VLForConditionalGeneration, "generate", counted)
    monkeypatch.setattr(timing, "timed_call", fake_clock)
    out = tmp_path / "out"
    result = runner.invoke(app, ["bench", str(frames_folder(tmp_path, 1)), "--model", tiny_model_dir, "--strategies",
                                 "none,freqcache,visual", "--max-new-tokens", "1", "--out", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.stderr
    speedups = {
        name: s["speedup"] for name, s in json.loads((out / "bench.json").read_text())["summary"]["strategies"].items()
    }
    assert speedups == {"none": 1.0, "freqcache": 1.0, "visual": 1.0}


# --- eval names what a policy checkpoint is ------------------------------------------------------


def test_eval_refuses_a_plain_qwen_checkpoint_by_what_a_policy_holds(runner, tiny_model_dir, one_line_error):
    result = runner.invoke(app, ["eval", "--model", tiny_model_dir, "--episodes", "1"])
    one_line_error(result, "is not a navigation-policy checkpoint: its tokenizer splits the answer word 'none'")


# --- tiny checkpoints with Qwen's own token ids ---------------------------------------------------


def test_tiny_model_with_qwen_ids_puts_the_special_tokens_where_qwen_has_them(runner, tmp_path):
    from transformers import AutoProcessor

    result = runner.invoke(app, ["tiny-model", str(tmp_path / "qwen-ids"), "--qwen-ids"])
    assert result.exit_code == 0, result.stderr
    processor = AutoProcessor.from_pretrained(tmp_path / "qwen-ids")
    ids = processor.tokenizer.convert_tokens_to_ids(["<|endoftext|>", "<|im_end|>", "<|image_pad|>", "<|video_pad|>"])
    assert ids == [151643, 151645, 151655, 151656]  # InternNav's IMAGE_TOKEN_INDEX is 151655
    config = json.loads((tmp_path / "qwen-ids" / "config.json").read_text())
    assert config["vocab_size"] == 151936 and config["image_token_id"] == 151655
    assert processor.tokenizer("Walk to the door.")["input_ids"][0] < 1000  # text keeps the small vocabulary


def test_qwen_ids_are_not_for_a_policy(runner, tmp_path, one_line_error):
    one_line_error(runner.invoke(app, ["tiny-model", str(tmp_path / "p"), "--size", "policy", "--qwen-ids"]),
                   "--qwen-ids is for --size tiny or mini")  # fmt: skip


# --- words and help --------------------------------------------------------------------------------


def test_one_image_file_is_singular_and_the_demo_mentions_no_files_of_its_own(tmp_path):
    from freqcache_cli.frames import open_source

    notes: list[str] = []
    assert open_source(frames_folder(tmp_path, 1), notes.append).description.startswith("1 image file in ")
    open_source(DEMO_FRAMES, notes.append)  # its LICENSE and README.md lie beside the frames
    assert notes == []


def test_bench_help_names_its_values_as_run_does(runner):
    result = runner.invoke(app, ["bench", "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    assert not any(word in result.stdout for word in ("<int range>", "{path}", "<str>", "INTEGER", "TEXT RANGE"))
    assert "--max-steps N" in result.stdout and "--out DIR" in result.stdout
