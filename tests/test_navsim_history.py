"""System 2 on InternNav's prompt: history frames sampled as InternNav samples them, the current
view last, the controls, and the training batches that match it; eval's --history and
--blank-current checked before anything loads."""

from __future__ import annotations

import json
import random
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from freqcache_cli.app import app
from freqcache_hf.prompts import INTERNNAV_CONJUNCTIONS, sample_history

ON_CPU = SimpleNamespace(device=torch.device("cpu"))


@pytest.fixture(scope="module")
def processor(policy_model_dir):
    from transformers import AutoProcessor

    return AutoProcessor.from_pretrained(policy_model_dir)


def views(count: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (count, 168, 168, 3), dtype=np.uint8)


def test_history_is_sampled_as_internnav_samples_it_and_the_current_view_is_last(processor):
    from freqcache_nav.policy import System2

    frames = list(views(20))
    system2 = System2(ON_CPU, processor, prompt="internnav", history=8)
    images = system2.step_images(frames)
    expected = np.unique(np.linspace(0, 18, 8).astype(int)).tolist()  # InternNav: earlier steps 0 .. step-1
    assert len(images) == len(expected) + 1
    for image, index in zip(images[:-1], expected, strict=True):
        assert np.array_equal(image, frames[index])
    assert np.array_equal(images[-1], frames[-1])
    inputs = system2.inputs(frames, "red box")
    text = processor.tokenizer.decode(inputs["input_ids"][0])
    assert "go to the red box" in text and "These are your historical observations:" in text
    after_history = text.split("These are your historical observations:")[1]
    assert after_history.count("<|vision_start|>") == len(expected) + 1
    last_phrase = after_history.rsplit("<|vision_end|>", 2)[-2]  # between the last history image and the current one
    assert any(phrase.strip() in last_phrase for phrase in INTERNNAV_CONJUNCTIONS)
    assert inputs["image_grid_thw"].shape[0] == len(expected) + 1


def test_the_first_step_and_history_0_show_the_current_view_alone(processor):
    from freqcache_nav.policy import System2

    frames = list(views(5))
    assert len(System2(ON_CPU, processor, prompt="internnav", history=8).step_images(frames[:1])) == 1
    assert len(System2(ON_CPU, processor, prompt="internnav", history=0).step_images(frames)) == 1


def test_blank_current_greys_the_current_view_only_and_blank_every_frame(processor):
    from freqcache_nav.policy import System2

    frames = list(views(6))
    current_only = System2(ON_CPU, processor, prompt="internnav", history=3, blank_current=True).step_images(frames)
    assert (current_only[-1] == 128).all()
    assert all(
        np.array_equal(image, frames[i]) for image, i in zip(current_only[:-1], sample_history(5, 3), strict=True)
    )
    every = System2(ON_CPU, processor, prompt="internnav", history=3, blank=True).step_images(frames)
    assert all((image == 128).all() for image in every)


def test_the_goal_prompt_takes_no_history(processor):
    from freqcache_nav.errors import NavError
    from freqcache_nav.policy import System2

    with pytest.raises(NavError, match="no history frames"):
        System2(ON_CPU, processor, prompt="goal", history=2)


def test_history_batches_are_what_system2_gives(processor):
    from freqcache_nav.policy import System2
    from freqcache_nav.training import Batches, Demonstrations

    frames = views(6, seed=3)
    maps = np.zeros((1, 6, 6), bool)
    maps[0, 2, 5] = True
    batches = Batches(Demonstrations([frames], [(0, 5, "blue key")], maps), processor, prompt="internnav")
    batch = batches.make([0], [False], [(3, 1234)])
    system2 = System2(ON_CPU, processor, prompt="internnav", history=3)
    system2.rng = random.Random(1234)  # the phrase the batch drew
    theirs = system2.inputs(list(frames), "blue key")
    prompt = theirs["input_ids"].shape[1]
    for name, value in batches.model_inputs(batch).items():
        value = value[:, :prompt] if value.dim() == 2 and name != "pixel_values" else value
        torch.testing.assert_close(value, theirs[name], atol=1e-5, rtol=0, check_dtype=False, msg=name)
    assert processor.tokenizer.decode(batch["input_ids"][0, prompt:]) == "25<|im_end|>"
    image_positions = torch.nonzero(theirs["input_ids"][0] == batches.image_token_id)[:, 0]
    assert batch["cell_positions"][0].tolist() == image_positions[-36:].tolist()  # the current view's tokens


def test_history_counts_are_drawn_per_batch_phrases_per_sample_and_none_without_history():
    from freqcache_nav.training import TrainSettings, batch_histories

    batches = [batch_histories(TrainSettings(prompt="internnav", max_history=8), b, 32) for b in range(60)]
    assert {n for batch in batches for n, _ in batch} == set(range(9))
    assert all(len({n for n, _ in batch}) == 1 for batch in batches)  # one prompt length per batch
    assert all(len({phrase for _, phrase in batch}) > 1 for batch in batches)
    assert batch_histories(TrainSettings(), 3, 4) == [(0, 0)] * 4
    assert batch_histories(TrainSettings(prompt="internnav", max_history=8), 3, 4) == batch_histories(
        TrainSettings(prompt="internnav", max_history=8), 3, 4
    )


@pytest.mark.parametrize(
    ("settings", "fragment"),
    [({"prompt": "qwen"}, "prompt must be one of goal, internnav"),
     ({"max_history": 2}, "max_history must be 0 with the goal prompt"),
     ({"prompt": "internnav", "max_history": 9}, "max_history must be 0 to 8")],
)  # fmt: skip
def test_bad_history_settings_are_refused(settings, fragment):
    from freqcache_nav.errors import NavError
    from freqcache_nav.training import TrainSettings

    with pytest.raises(NavError, match=fragment):
        TrainSettings(**settings)


def policy_with(tmp_path, policy_model_dir, prompt: str, max_history: int):
    import shutil

    folder = tmp_path / f"policy-{prompt}-{max_history}"
    shutil.copytree(policy_model_dir, folder, dirs_exist_ok=True)
    (folder / "training.json").write_text(json.dumps({"settings": {"prompt": prompt, "max_history": max_history}}))
    return str(folder)


@pytest.mark.parametrize(
    ("prompt", "max_history", "args", "fragment"),
    [("goal", 0, ["--history", "2"], "was trained with no history frames"),
     ("internnav", 8, ["--history", "9"], "was trained with up to 8 history frames"),
     ("internnav", 8, ["--blank", "--blank-current"], "give one"),
     ("internnav", 8, ["--blank-current", "--history", "0"], "--blank-current needs history frames")],
)  # fmt: skip
def test_bad_eval_history_options_are_one_line_before_loading(tmp_path, policy_model_dir, monkeypatch, prompt,
                                                              max_history, args, fragment):  # fmt: skip
    import freqcache_cli.evaluate as evaluate_module

    monkeypatch.setattr(evaluate_module, "evaluate", lambda options: pytest.fail("ran past the checks"))
    model = policy_with(tmp_path, policy_model_dir, prompt, max_history)
    result = CliRunner().invoke(app, ["eval", "--model", model, "--episodes", "1", *args])
    assert result.exit_code == 2, (result.stdout, result.stderr)
    lines = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and fragment in lines[0], result.stderr


def test_eval_history_defaults_to_what_the_policy_was_trained_with(tmp_path, policy_model_dir):
    from freqcache_cli.evaluate import EvalOptions

    assert EvalOptions(model=policy_with(tmp_path, policy_model_dir, "internnav", 8)).prompt == ("internnav", 8)
    assert EvalOptions(model=policy_with(tmp_path, policy_model_dir, "goal", 0)).prompt == ("goal", 0)
    assert EvalOptions(model=policy_with(tmp_path, policy_model_dir, "internnav", 8), history=3).prompt == (
        "internnav", 3)  # fmt: skip
