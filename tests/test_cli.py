"""`freqcache run` and `freqcache tiny-model` through Typer's runner on the tiny model."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from PIL import Image
from typer.testing import CliRunner

from cli.app import app

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "frames"
STEP_FIELDS = {"type", "step", "frame", "strategy", "flushed", "shift", "sim_freq", "entropy", "alpha", "n_tokens",
               "n_candidates", "n_reused", "reuse_ratio", "latency_ms", "output"}  # fmt: skip


@pytest.fixture()
def runner() -> CliRunner:
    return CliRunner()


def invoke(runner, tiny_model_dir, *args):
    return runner.invoke(app, ["run", *map(str, args), "--model", tiny_model_dir, "--max-new-tokens", "2"])


def frames_folder(tmp_path: Path, count: int = 3, size=(196, 140), mode="RGB") -> Path:
    folder = tmp_path / "frames"
    folder.mkdir(exist_ok=True)
    for index in range(count):
        with Image.open(EXAMPLES / f"{3 * index:04d}.jpg") as image:
            image.convert(mode).resize(size).save(folder / f"frame{index}.png")
    return folder


def json_records(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def test_happy_path_on_the_example_folder(runner, tiny_model_dir, tmp_path):
    out = tmp_path / "run.jsonl"
    result = invoke(runner, tiny_model_dir, EXAMPLES, "-i", "Walk to the door.", "--max-steps", 3, "--json", out,
                    "--compare", "--save-masks", tmp_path / "masks")  # fmt: skip
    assert result.exit_code == 0, result.stderr
    assert "freqcache run" in result.stdout and "reused/N" in result.stdout and "mean reuse" in result.stdout
    records = json_records(out.read_text())
    assert [r["type"] for r in records] == ["step", "step", "step", "summary"]
    for record in records[:-1]:
        assert set(record) >= STEP_FIELDS
        assert set(record["latency_ms"]) == {"analysis", "vision", "prefill", "decode", "total"}
        assert record["strategy"] == "freqcache" and record["n_tokens"] > 0
        assert record["reuse_ratio"] == pytest.approx(record["n_reused"] / record["n_tokens"])
        assert isinstance(record["compare"]["agree"], bool)
    assert records[0]["frame"] == "0000.jpg" and records[1]["frame"] == "0003.jpg"  # natural order
    assert records[1]["shift"] is not None and len(records[1]["shift"]) == 2
    assert sorted(p.name for p in (tmp_path / "masks").iterdir()) == ["step0001.png", "step0002.png"]
    summary = records[-1]
    assert summary["steps"] == 3 and "median_speedup" in summary["compare"]


def test_json_format_on_stdout_and_logs_on_stderr(runner, tiny_model_dir, tmp_path):
    result = invoke(runner, tiny_model_dir, frames_folder(tmp_path), "-i", "Go.", "--format", "json",
                    "--strategy", "freqcache-paper")  # fmt: skip
    assert result.exit_code == 0, result.stderr
    records = json_records(result.stdout)
    assert len(records) == 4 and records[-1]["type"] == "summary"
    assert all(r["strategy"] == "freqcache-paper" for r in records)
    assert "step 0" in result.stderr and "input:" in result.stderr


def test_stride_and_strategy_none(runner, tiny_model_dir, tmp_path):
    result = invoke(runner, tiny_model_dir, frames_folder(tmp_path, 4), "-i", "Go.", "--format", "json",
                    "--strategy", "none", "--stride", 2)  # fmt: skip
    assert result.exit_code == 0, result.stderr
    steps = [r for r in json_records(result.stdout) if r["type"] == "step"]
    assert [r["frame"] for r in steps] == ["frame0.png", "frame2.png"]
    assert all(r["n_reused"] == 0 and r["latency_ms"]["total"] > 0 for r in steps)


def test_history_frames_in_the_json_records(runner, tiny_model_dir, tmp_path):
    result = invoke(runner, tiny_model_dir, frames_folder(tmp_path, 4), "-i", "Go.", "--format", "json",
                    "--prompt-template", "internvla-n1", "--history", 8)  # fmt: skip
    assert result.exit_code == 0, result.stderr
    steps = [r for r in json_records(result.stdout) if r["type"] == "step"]
    assert [len(r["images"]) for r in steps] == [1, 2, 3, 4]
    for record in steps:
        assert record["n_tokens"] == sum(image["n_tokens"] for image in record["images"])
        assert record["n_reused"] == sum(image["n_reused"] for image in record["images"])
        assert [image["role"] for image in record["images"]][-1] == "current"
    # Frames 0 and 1 stay where they were (an exact prefix); frame 2, the last current frame, moved.
    assert [image["source"] for image in steps[3]["images"]] == ["exact", "exact", "last prompt", "strategy"]
    one_line_error(invoke(runner, tiny_model_dir, EXAMPLES, "-i", "Go.", "--history", 2), "needs --prompt-template")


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
    result = invoke(runner, tiny_model_dir, folder, "-i", "Go.", "--format", "json")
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
    assert "ignoring 1 file(s)" in result.stderr
    assert len([r for r in json_records(result.stdout) if r["type"] == "step"]) == 2


def one_line_error(result, fragment: str) -> None:
    assert result.exit_code == 2, (result.exit_code, result.stdout, result.stderr)
    lines = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and fragment in lines[0], result.stderr
    assert "Traceback" not in result.stderr + result.stdout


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
        invoke(runner, tiny_model_dir, EXAMPLES, "-i", "Go.", "--set", "speed=11"), "unknown FreqCache setting 'speed'"
    )
    one_line_error(invoke(runner, tiny_model_dir, EXAMPLES, "-i", "Go.", "--strategy", "visual", "--set", "speed=1"),
                   "bad settings for strategy 'visual'")  # fmt: skip
    one_line_error(invoke(runner, tiny_model_dir, EXAMPLES, "-i", "Go.", "--alpha-max", "3"), "alpha_max")


def test_list_strategies(runner):
    result = runner.invoke(app, ["run", str(EXAMPLES), "--list-strategies"])
    assert result.exit_code == 0
    assert result.stdout.split() == [
        "none", "freqcache", "freqcache-paper", "freqcache-no-migration", "freqcache-no-edge",
        "freqcache-fixed-budget", "naive-freq", "visual",
    ]  # fmt: skip


def test_tiny_model_command(runner, tmp_path):
    result = runner.invoke(app, ["tiny-model", str(tmp_path / "m")])
    assert result.exit_code == 0, result.stderr
    assert (tmp_path / "m" / "config.json").is_file()
    one_line_error(runner.invoke(app, ["tiny-model", str(tmp_path / "m")]), "not empty")
    one_line_error(runner.invoke(app, ["tiny-model", str(tmp_path / "x"), "--size", "huge"]), "unknown size")


def test_default_model_is_built_once_without_network(runner, tmp_path, monkeypatch):
    monkeypatch.setenv("FREQCACHE_HOME", str(tmp_path / "home"))
    folder = frames_folder(tmp_path, 2)
    result = runner.invoke(app, ["run", str(folder), "-i", "Go.", "--format", "json", "--max-new-tokens", "1"])
    assert result.exit_code == 0, result.stderr
    assert (tmp_path / "home" / "tiny-seed0" / "config.json").is_file()
    shutil.rmtree(folder)
