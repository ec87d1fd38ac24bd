"""`freqcache run`, `strategies` and `tiny-model` through Typer's runner on the tiny model, and
the console entry point's one-line usage errors."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import frames_folder, json_records, one_line_error
from PIL import Image

from freqcache_cli.app import app
from freqcache_hf.bundled import DEMO_FRAMES

EXAMPLES = DEMO_FRAMES
STEP_FIELDS = {"type", "step", "frame", "session", "strategy", "flushed", "shift", "sim_freq", "entropy", "alpha",
               "n_tokens", "n_candidates", "n_reused", "reuse_ratio", "n_recomputed", "n_prefix_reused", "n_prompt",
               "full_recompute", "follow_up", "images", "latency_ms", "output"}  # fmt: skip

# The tiny checkpoint's random weights tie on nearly every answer token, so the default's margin
# check would compute every reusing step twice: the tests of reuse records switch it off.
NO_MARGIN_CHECK = ("--set", "min_answer_margin=null")


def invoke(runner, tiny_model_dir, *args):
    return runner.invoke(app, ["run", *map(str, args), "--model", tiny_model_dir, "--max-new-tokens", "2"])


def test_happy_path_on_the_example_folder(runner, tiny_model_dir, tmp_path):
    out = tmp_path / "run.jsonl"
    result = invoke(runner, tiny_model_dir, EXAMPLES, "-i", "Walk to the door.", "--max-steps", 3, "--json", out,
                    "--compare", "--save-masks", tmp_path / "masks", *NO_MARGIN_CHECK)  # fmt: skip
    assert result.exit_code == 0, result.stderr
    assert "freqcache run" in result.stdout and "reused/N" in result.stdout and "mean reuse" in result.stdout
    records = json_records(out.read_text())
    assert [r["type"] for r in records] == ["step", "step", "step", "summary"]
    for record in records[:-1]:
        assert set(record) >= STEP_FIELDS
        assert set(record["latency_ms"]) == {"analysis", "vision", "checks", "prefill", "decode", "total"}
        assert record["strategy"] == "freqcache" and record["n_tokens"] > 0
        assert record["reuse_ratio"] == pytest.approx(record["n_reused"] / record["n_tokens"])
        assert isinstance(record["compare"]["agree"], bool)
    assert records[0]["frame"] == "0000.jpg" and records[1]["frame"] == "0003.jpg"  # natural order
    # The default prompt is InternNav's: 384x384 frames (196 tokens), history frames from step 1.
    assert [len(r["images"]) for r in records[:-1]] == [1, 2, 3] and records[0]["n_tokens"] == 196
    assert records[1]["shift"] is not None and len(records[1]["shift"]) == 2
    assert sorted(p.name for p in (tmp_path / "masks").iterdir()) == ["step0000.png", "step0001.png", "step0002.png"]
    summary = records[-1]
    assert summary["steps"] == 3 and "median_speedup" in summary["compare"] and summary["restarts"] == 0


def test_the_json_record_is_the_step_record(runner, tiny_model_dir, tmp_path):
    # One schema: the CLI's record is StepRecord.to_dict() plus the frame and the answer.
    from freqcache_hf.session import StepRecord

    result = invoke(runner, tiny_model_dir, frames_folder(tmp_path, 2), "-i", "Go.", "--format", "json")
    step = json_records(result.stdout)[1]
    fields = set(StepRecord.__dataclass_fields__) | {"reuse_ratio", "image_sources", "recomputed"}
    assert set(step) == fields | {"type", "frame", "output"}


def test_json_format_on_stdout_and_logs_on_stderr(runner, tiny_model_dir, tmp_path):
    result = invoke(runner, tiny_model_dir, frames_folder(tmp_path), "-i", "Go.", "--format", "json",
                    "--strategy", "freqcache-paper")  # fmt: skip
    assert result.exit_code == 0, result.stderr
    records = json_records(result.stdout)
    assert len(records) == 4 and records[-1]["type"] == "summary"
    assert all(r["strategy"] == "freqcache-paper" for r in records)
    assert "input:" in result.stderr


def test_stride_and_strategy_none(runner, tiny_model_dir, tmp_path):
    result = invoke(runner, tiny_model_dir, frames_folder(tmp_path, 4), "-i", "Go.", "--format", "json",
                    "--strategy", "none", "--stride", 2)  # fmt: skip
    assert result.exit_code == 0, result.stderr
    steps = [r for r in json_records(result.stdout) if r["type"] == "step"]
    assert [r["frame"] for r in steps] == ["frame0.png", "frame2.png"]
    assert all(r["n_reused"] == 0 and r["latency_ms"]["total"] > 0 for r in steps)


def test_history_frames_in_the_json_records(runner, tiny_model_dir, tmp_path):
    result = invoke(runner, tiny_model_dir, frames_folder(tmp_path, 4), "-i", "Go.", "--format", "json",
                    "--prompt-template", "internvla-n1", "--history", 8, *NO_MARGIN_CHECK)  # fmt: skip
    assert result.exit_code == 0, result.stderr
    steps = [r for r in json_records(result.stdout) if r["type"] == "step"]
    assert [len(r["images"]) for r in steps] == [1, 2, 3, 4]
    for record in steps:
        assert record["n_tokens"] == sum(image["n_tokens"] for image in record["images"])
        assert record["n_reused"] == sum(image["n_reused"] for image in record["images"])
        assert [image["role"] for image in record["images"]][-1] == "current"
    # Frames 0 and 1 stay where they were (an exact prefix); frame 2, the last current frame, moved.
    assert [image["source"] for image in steps[3]["images"]] == ["exact", "exact", "last prompt", "strategy"]
    one_line_error(invoke(runner, tiny_model_dir, EXAMPLES, "-i", "Go.", "--history", 2, "--prompt-template", "qwen"),
                   "needs --prompt-template internnav or internvla-n1")  # fmt: skip


def test_video_input(runner, tiny_model_dir, tmp_path):
    import av

    path = tmp_path / "walk.mp4"
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=5)
        stream.width, stream.height, stream.pix_fmt = 224, 168, "yuv420p"
        for index in range(3):
            with Image.open(EXAMPLES / f"{3 * index:04d}.jpg") as image:
                frame = av.VideoFrame.from_image(image.convert("RGB").resize((224, 168)))
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    result = invoke(runner, tiny_model_dir, path, "-i", "Go.", "--format", "json")
    assert result.exit_code == 0, result.stderr
    steps = [r for r in json_records(result.stdout) if r["type"] == "step"]
    assert [r["frame"] for r in steps] == ["walk.mp4#0", "walk.mp4#1", "walk.mp4#2"]


def test_dataset_input(runner, tiny_model_dir, tmp_path):
    import datasets

    images = [Image.open(EXAMPLES / f"{3 * i:04d}.jpg").convert("RGB").resize((196, 140)) for i in range(2)]
    dataset = datasets.Dataset.from_dict({"image": images}, features=datasets.Features({"image": datasets.Image()}))
    dataset.save_to_disk(str(tmp_path / "ds"))
    result = invoke(runner, tiny_model_dir, tmp_path / "ds", "-i", "Go.", "--format", "json")
    assert result.exit_code == 0, result.stderr
    assert [r["frame"] for r in json_records(result.stdout) if r["type"] == "step"] == ["image[0]", "image[1]"]


def test_rgba_and_grayscale_frames_work(runner, tiny_model_dir, tmp_path):
    folder = frames_folder(tmp_path, 2, mode="RGBA")
    with Image.open(EXAMPLES / "0006.jpg") as image:
        image.convert("L").resize((196, 140)).save(folder / "frame2.png")
    result = invoke(runner, tiny_model_dir, folder, "-i", "Go.", "--format", "json")
    assert result.exit_code == 0, result.stderr
    assert len([r for r in json_records(result.stdout) if r["type"] == "step"]) == 3


def test_frames_of_changing_size_recompute_not_crash(runner, tiny_model_dir, tmp_path):
    folder = frames_folder(tmp_path, 2)
    with Image.open(EXAMPLES / "0006.jpg") as image:
        image.resize((280, 196)).save(folder / "frame2.png")
    result = invoke(runner, tiny_model_dir, folder, "-i", "Go.", "--format", "json", "--resize", "none",
                    "--prompt-template", "qwen")  # fmt: skip
    assert result.exit_code == 0, result.stderr
    steps = [r for r in json_records(result.stdout) if r["type"] == "step"]
    assert steps[2]["full_recompute"] is None and steps[2]["n_reused"] == 0
    assert steps[2]["images"][0]["source"] is None  # another grid: the frame is recomputed


def test_unreadable_image_is_skipped_with_a_warning(runner, tiny_model_dir, tmp_path):
    folder = frames_folder(tmp_path, 2)
    (folder / "frame1b.png").write_bytes(b"not a png")
    (folder / "notes.txt").write_text("ignored")
    result = invoke(runner, tiny_model_dir, folder, "-i", "Go.", "--format", "json")
    assert result.exit_code == 0, result.stderr
    assert "warning: skipping frame1b.png" in result.stderr
    assert "ignoring 1 file in" in result.stderr
    assert len([r for r in json_records(result.stdout) if r["type"] == "step"]) == 2


def test_missing_folder(runner, tiny_model_dir, tmp_path):
    one_line_error(invoke(runner, tiny_model_dir, tmp_path / "nowhere", "-i", "Go."), "does not exist")


def test_empty_folder(runner, tiny_model_dir, tmp_path):
    (tmp_path / "empty").mkdir()
    one_line_error(invoke(runner, tiny_model_dir, tmp_path / "empty", "-i", "Go."), "holds no image files")


def test_folder_with_only_unreadable_images(runner, tiny_model_dir, tmp_path):
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "a.jpg").write_bytes(b"\x00\x01")
    one_line_error(invoke(runner, tiny_model_dir, tmp_path / "bad", "-i", "Go."), "no readable frame")


def test_undecodable_video(runner, tiny_model_dir, tmp_path):
    (tmp_path / "broken.mp4").write_bytes(b"definitely not a video")
    one_line_error(invoke(runner, tiny_model_dir, tmp_path / "broken.mp4", "-i", "Go."), "cannot decode video")


def test_unknown_strategy(runner, tiny_model_dir):
    one_line_error(invoke(runner, tiny_model_dir, EXAMPLES, "-i", "Go.", "--strategy", "fast"),
                   "unknown strategy 'fast'; valid: none, freqcache")  # fmt: skip


def test_missing_model_folder(runner, tmp_path):
    result = runner.invoke(app, ["run", str(EXAMPLES), "-i", "Go.", "--model", str(tmp_path / "none")])
    one_line_error(result, "model folder")


def test_checkpoint_that_is_not_qwen(runner, tmp_path):
    from transformers import LlamaConfig, LlamaForCausalLM

    config = LlamaConfig(vocab_size=64, hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                         num_attention_heads=2, num_key_value_heads=1)  # fmt: skip
    LlamaForCausalLM(config).save_pretrained(tmp_path / "llama")
    result = runner.invoke(app, ["run", str(EXAMPLES), "-i", "Go.", "--model", str(tmp_path / "llama")])
    one_line_error(result, "'llama' checkpoint, not Qwen2.5-VL")


def test_bad_setting(runner, tiny_model_dir):
    one_line_error(
        invoke(runner, tiny_model_dir, EXAMPLES, "-i", "Go.", "--set", "speed=11"),
        "strategy 'freqcache' does not read 'speed'",
    )
    one_line_error(invoke(runner, tiny_model_dir, EXAMPLES, "-i", "Go.", "--strategy", "visual", "--set", "speed=1"),
                   "does not read 'speed' (it reads: threshold, top_k, block_size; the cache")  # fmt: skip
    one_line_error(invoke(runner, tiny_model_dir, EXAMPLES, "-i", "Go.", "--alpha-max", "3"), "alpha_max")


STRATEGY_NAMES = ["none", "freqcache", "freqcache-paper", "freqcache-no-migration", "freqcache-no-edge",
                  "freqcache-fixed-budget", "naive-freq", "visual"]  # fmt: skip


@pytest.mark.parametrize("args", [["run", "--list-strategies"], ["run", str(EXAMPLES), "--list-strategies"],
                                  ["strategies"]])  # fmt: skip
def test_list_strategies(runner, args):
    result = runner.invoke(app, args)
    assert result.exit_code == 0
    assert result.stdout.split() == STRATEGY_NAMES


def test_tiny_model_command(runner, tmp_path):
    result = runner.invoke(app, ["tiny-model", str(tmp_path / "m")])
    assert result.exit_code == 0, result.stderr
    assert (tmp_path / "m" / "config.json").is_file()
    one_line_error(runner.invoke(app, ["tiny-model", str(tmp_path / "m")]), "not empty")
    result = runner.invoke(app, ["tiny-model", str(tmp_path / "x"), "--size", "huge"])
    assert result.exit_code == 2 and "'huge' is not one of 'tiny', 'mini'" in result.stderr


def test_default_model_is_built_once_without_network(runner, tmp_path, monkeypatch):
    # The embedded default is the mini model (the tiny one cannot show a speed-up); building it
    # takes seconds, so this test builds it once and checks the second run reuses it.
    monkeypatch.setenv("FREQCACHE_HOME", str(tmp_path / "home"))
    folder = frames_folder(tmp_path, 1)
    args = ["run", str(folder), "-i", "Go.", "--format", "json", "--max-new-tokens", "1"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.stderr
    built = tmp_path / "home" / "mini-seed0" / "config.json"
    assert built.is_file() and "embedded mini" in result.stderr
    assert "note: the margin check is off: this checkpoint has random weights" in result.stderr
    stamp = built.stat().st_mtime_ns
    again = runner.invoke(app, [*args, "--set", "min_answer_margin=0.15"])
    assert again.exit_code == 0 and built.stat().st_mtime_ns == stamp
    assert "the margin check is off" not in again.stderr


@pytest.mark.parametrize(
    ("strategy", "settings", "margin"),
    [
        ("freqcache", {}, None),  # random weights: off
        ("freqcache-no-edge", {"max_depth": 2}, None),  # an ablation of the default preset too
        ("freqcache", {"margin_tokens": 1}, "unchanged"),  # a margin setting given: as given
        ("freqcache", {"min_answer_margin": 0.5}, "unchanged"),
        ("freqcache-paper", {}, "unchanged"),  # the paper preset has no margin check
        ("visual", {}, "unchanged"),  # a strategy without the check
        ("none", {}, "unchanged"),
    ],
)
def test_the_margin_check_is_off_on_random_weights_unless_set(strategy, settings, margin):
    from freqcache_hf.checkpoints import random_weight_settings

    got = random_weight_settings(strategy, settings)
    if margin == "unchanged":
        assert got is settings
    else:
        assert got == {**settings, "min_answer_margin": None}


# --- bad input: one line, exit code 2, before the model loads ----------------------------------


def checkpoint_without(tiny_model_dir, tmp_path, *patterns) -> Path:
    copy = tmp_path / "checkpoint"
    shutil.copytree(tiny_model_dir, copy)
    for pattern in patterns:
        for path in copy.glob(pattern):
            path.unlink()
    return copy


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (
            ["--json", "{tmp}/missing/run.jsonl"],
            "--json {tmp}/missing/run.jsonl: the folder {tmp}/missing does not exist",
        ),
        (["--json", "{tmp}"], "--json {tmp} is a folder, not a file"),
        (["--save-masks", "{tmp}/file.txt"], "--save-masks {tmp}/file.txt exists and is not a folder"),
        (["--device", "tpu"], "unknown --device 'tpu'; use auto, cpu, cuda or cuda:N"),
        (["--device", "cuda:x"], "unknown --device 'cuda:x'"),
        (["--set", "tau_mig=abc"], "FreqCache setting tau_mig must be a finite number, got 'abc'"),
        (["--set", "nosuch=1"], "strategy 'freqcache' does not read 'nosuch'"),
        (["--resize", "100000x100000"], "--resize sides must lie in 28..4096"),
        (["--resize", "big"], "--resize expects WIDTHxHEIGHT (or none)"),
        (["--min-pixels", "100000", "--max-pixels", "50000"], "--min-pixels 100000 is larger than --max-pixels 50000"),
        (["--max-pixels", "10"], "--max-pixels must lie in 784.."),
        (["--min-pixels", "2000000"], "--min-pixels 2000000 is larger than --max-pixels 1003520 (the one not given"),
        (["--instruction", " "], "--instruction is required"),
    ],
)
def test_bad_input_is_answered_before_the_model_loads(runner, tmp_path, no_model_loading, args, fragment):
    (tmp_path / "file.txt").write_text("x")
    args = [arg.format(tmp=tmp_path) for arg in args]
    result = runner.invoke(app, ["run", str(EXAMPLES), "-i", "Go.", *args])
    one_line_error(result, fragment.format(tmp=tmp_path))


def test_a_missing_input_path_is_answered_first(runner, tmp_path, no_model_loading):
    result = runner.invoke(app, ["run", str(tmp_path / "nowhere"), "-i", "Go.", "--json", str(tmp_path / "x" / "y")])
    one_line_error(result, "nowhere does not exist")


@pytest.mark.parametrize("option", ["--json", "--save-masks"])
def test_an_output_that_cannot_be_written_is_refused(runner, tmp_path, no_model_loading, monkeypatch, option):
    # As root, permission bits do not stop a write, and /proc takes no new files: the check
    # writes for real. A read-only filesystem fails the same way (simulated, to run anywhere).
    one_line_error(runner.invoke(app, ["run", str(EXAMPLES), "-i", "Go.", option, "/proc/freqcache-out"]),
                   "/proc/freqcache-out")  # fmt: skip
    import tempfile

    def read_only(*args, **kwargs):
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(tempfile, "TemporaryFile", read_only)
    one_line_error(runner.invoke(app, ["run", str(EXAMPLES), "-i", "Go.", option, str(tmp_path / "out")]),
                   "is not writable (Read-only file system)")  # fmt: skip


@pytest.mark.parametrize(
    ("removed", "fragment"),
    [(["model.safetensors"], "has no weights files"), (["processor_config.json", "preprocessor_config.json"],
                                                        "has no processor files"),
     (["tokenizer.json", "tokenizer_config.json"], "has no tokenizer files")],
)  # fmt: skip
def test_an_incomplete_checkpoint_is_refused(runner, tiny_model_dir, tmp_path, monkeypatch, removed, fragment):
    import freqcache_cli.runner as runner_module

    monkeypatch.setattr(runner_module, "load_model", lambda *a, **k: pytest.fail("the model was loaded"))
    model = checkpoint_without(tiny_model_dir, tmp_path, *removed)
    one_line_error(runner.invoke(app, ["run", str(EXAMPLES), "-i", "Go.", "--model", str(model)]), fragment)


def test_a_failed_run_leaves_an_existing_json_file_alone(runner, tmp_path):
    out = tmp_path / "run.jsonl"
    out.write_text("earlier results\n")
    one_line_error(runner.invoke(app, ["run", str(EXAMPLES), "-i", "Go.", "--json", str(out), "--model",
                                       str(tmp_path / "nowhere")]), "model folder")  # fmt: skip
    assert out.read_text() == "earlier results\n"


def test_json_records_are_written_as_the_steps_go(runner, tiny_model_dir, tmp_path, monkeypatch):
    import freqcache_cli.runner as runner_module
    from freqcache_cli.checks import RunError

    real_run = runner_module.run

    def crash_after_two(prepared, log):
        for index, record in enumerate(real_run(prepared, log)):
            if index == 2:
                raise RunError("the robot fell over")
            yield record

    monkeypatch.setattr(runner_module, "run", crash_after_two)
    out = tmp_path / "run.jsonl"
    one_line_error(invoke(runner, tiny_model_dir, EXAMPLES, "-i", "Go.", "--json", out), "the robot fell over")
    assert [r["step"] for r in json_records(out.read_text())] == [0, 1]


def test_an_empty_dataset_is_a_clear_error(runner, tiny_model_dir, tmp_path):
    import datasets

    empty = datasets.Dataset.from_dict({"image": []}, features=datasets.Features({"image": datasets.Image()}))
    try:
        empty.save_to_disk(str(tmp_path / "empty"))
    except ZeroDivisionError:
        pytest.skip("datasets < 5 cannot save an empty dataset, so there is none to read")
    one_line_error(invoke(runner, tiny_model_dir, tmp_path / "empty", "-i", "Go."), "is empty")


@pytest.mark.parametrize("mode", ["I;16", "I", "F"])
def test_high_bit_depth_frames_keep_their_brightness(mode):
    import numpy as np

    from freqcache_cli.frames import to_rgb

    ramp = np.linspace(0.0, 1.0, 64 * 64).reshape(64, 64)
    scale = {"I;16": 65535, "I": 65535, "F": 1.0}[mode]
    dtype = {"I;16": np.uint16, "I": np.int32, "F": np.float32}[mode]
    image = Image.fromarray((ramp * scale).astype(dtype))
    assert image.mode == mode
    rgb = np.asarray(to_rgb(image), dtype=np.float64)
    assert rgb.shape == (64, 64, 3) and abs(rgb.mean() - 127.5) < 1.0  # a ramp, not a white frame


def test_the_table_keeps_its_numbers_in_100_columns(runner, tiny_model_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    folder = tmp_path / "tum"
    folder.mkdir()
    for index, name in enumerate(("1341847995.870641.png", "1341847996.102937.png")):
        with Image.open(EXAMPLES / f"{3 * index:04d}.jpg") as image:
            image.save(folder / name)
    result = invoke(runner, tiny_model_dir, folder, "-i", "Go.", "--compare")
    assert result.exit_code == 0, result.stderr
    lines = result.stdout.splitlines()
    header = next(line for line in lines if line.startswith("step"))
    rows = [line for line in lines if line[:4].strip().isdigit()]
    assert len(rows) == 2 and all(len(line) <= 100 for line in [header, *rows])
    for column in ("frame", "shift", "Sim_freq", "reused/N", "prefill", "total", "speedup", "agree"):
        assert column in header
    assert ("…7996.102937.png" in rows[1] and rows[1].split()[-2].endswith("x")) or "x " in rows[1]


def test_errors_are_one_line_and_exit_2_from_the_console_script():
    import subprocess
    import sys

    for args in (["run", "--bogus"], ["run", str(EXAMPLES), "--stride", "0"], ["nosuch"],
                 ["run", str(EXAMPLES / "nowhere"), "-i", "Go."]):  # fmt: skip
        result = subprocess.run([sys.executable, "-m", "freqcache_cli.app", *args], capture_output=True, text=True)
        assert result.returncode == 2, (args, result.stderr)
        assert result.stderr.startswith("error: ") and len(result.stderr.strip().splitlines()) == 1, result.stderr


def test_help_names_its_choices_without_type_placeholders(runner):
    result = runner.invoke(app, ["run", "--help"])
    assert result.exit_code == 0
    assert "<bool>" not in result.stdout and "<str>" not in result.stdout
    assert "internnav|internvla-n1|qwen" in result.stdout and "float32|bfloat16|float16" in result.stdout


def test_table_numbers_are_never_cut():
    from freqcache_cli.table import StepTable

    lines: list[str] = []
    record = {"step": 3, "frame": "a-very-long-frame-name-0001.png", "full_recompute": None, "flushed": False,
              "shift": [-11, -8], "sim_freq": 0.5, "alpha": 0.25, "n_reused": 10, "n_tokens": 196,
              "latency_ms": {"prefill": 98765.4, "total": 123456.7}, "output": "↑ ← STOP"}  # fmt: skip
    table = StepTable(lines.append, 100, compare=False)
    table.row(record)
    assert "-11,-8" in lines[0] and "98765.4" in lines[0] and "123456.7" in lines[0]
    assert "…me-0001.png" in lines[0] and lines[0].endswith("↑ ← STOP")  # 12 characters, the end kept


# --- run: --demo, the input, write errors, masks, checkpoints; the CLI's start-up -----------------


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


needs_dev_full = pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")


@needs_dev_full
def test_run_json_to_a_full_disk_is_one_line(runner, tiny_model_dir, tmp_path):
    result = runner.invoke(app, ["run", str(frames_folder(tmp_path, 2)), "-i", "Go.", "--model", tiny_model_dir,
                                 "--max-new-tokens", "1", "--json", "/dev/full"])  # fmt: skip
    one_line_error(result, "cannot write --json /dev/full: No space left on device")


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


def test_a_damaged_checkpoint_is_one_line(runner, tiny_model_dir, tmp_path):
    import shutil

    damaged = tmp_path / "damaged"
    shutil.copytree(tiny_model_dir, damaged)
    weights = damaged / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])  # truncated
    result = runner.invoke(app, ["run", "--demo", "--model", str(damaged), "--max-steps", "1"])
    one_line_error(result, f"cannot load the checkpoint {damaged}")
