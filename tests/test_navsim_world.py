"""The task in MiniWorld: seeded rendering, the expert's success, the policy's inputs; skipped
where MiniWorld or its headless EGL is missing (the ``rendering`` fixture, tests/conftest.py)."""

from __future__ import annotations

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from freqcache_nav.errors import NavError
from freqcache_nav.expert import Expert
from freqcache_nav.rollout import goal_fields, run_episode, score
from freqcache_nav.task import FORWARD, LEFT, RIGHT, STOP, make_episode

ON_CPU = SimpleNamespace(device=torch.device("cpu"))  # what System2.inputs asks of a model


@pytest.fixture(scope="module")
def world(rendering):
    from freqcache_nav.world import world

    return world()


def test_same_episode_same_pixels(world):
    episode = make_episode("val", 3)
    actions = [FORWARD, LEFT, FORWARD, RIGHT, RIGHT, FORWARD]
    runs = []
    for _ in range(2):
        frames = [world.reset(episode)] + [world.step(a) for a in actions]
        runs.append((np.stack(frames), world.pose))
    other = world.reset(make_episode("val", 4))
    assert np.array_equal(runs[0][0], runs[1][0]) and runs[0][1] == runs[1][1]
    assert runs[0][0].shape == (7, 168, 168, 3) and not np.array_equal(runs[0][0][0], other)
    assert len({frame.tobytes() for frame in runs[0][0]}) == 7  # every action changed the view


def test_motion_is_the_task_step(world):
    episode = make_episode("val", 5)
    world.reset(episode)
    x, z, direction = world.pose
    assert (x, z, direction) == pytest.approx(episode.start)
    world.step(LEFT)
    assert world.pose[2] == pytest.approx(direction + np.radians(15))
    world.step(RIGHT)
    world.step(FORWARD)
    assert np.hypot(world.pose[0] - x, world.pose[1] - z) == pytest.approx(0.25)
    with pytest.raises(ValueError, match="not a motion"):
        world.step(STOP)


@pytest.mark.parametrize(("split", "index"), [("train", 0), ("val", 1), ("test", 2), ("test", 3)])
def test_the_expert_succeeds(world, split, index):
    episode = make_episode(split, index)
    fields = goal_fields(episode)
    expert = Expert(episode, fields)
    trajectory = run_episode(world, episode, lambda s: expert.act(*s.pose, s.progress), 150, fields)
    result = score(episode, trajectory.poses, trajectory.stopped, fields)
    assert result["success"] and result["spl"] > 0.6, result


def test_training_batches_are_what_the_processor_gives(policy_model_dir):
    """Every model input of a training batch equals the processor's for the same step, the answer
    following the prompt (a missing mm_token_type_ids once trained a policy on 1-D positions that
    it never saw again)."""
    from transformers import AutoProcessor

    from freqcache_nav.policy import System2
    from freqcache_nav.training import Batches, Demonstrations

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    frames = np.random.default_rng(0).integers(0, 256, (2, 168, 168, 3), dtype=np.uint8)
    maps = np.zeros((1, 6, 6), bool)
    maps[0, 4, 1] = True
    batches = Batches(Demonstrations([frames], [(0, 1, "red box")], maps), processor)
    batch = batches.make([0], [False])
    theirs = System2(ON_CPU, processor).inputs([frames[1]], "red box")
    prompt = theirs["input_ids"].shape[1]
    assert set(theirs) == set(batches.model_inputs(batch))
    for name, value in batches.model_inputs(batch).items():
        value = value[:, :prompt] if value.dim() == 2 and name != "pixel_values" else value
        torch.testing.assert_close(value, theirs[name], atol=1e-5, rtol=0, check_dtype=False, msg=name)
    answer = processor.tokenizer.decode(batch["input_ids"][0, prompt:])
    assert answer == "41<|im_end|>"
    assert batch["targets"][0, prompt - 1 : -1].tolist() == batch["input_ids"][0, prompt:].tolist()
    assert batch["targets"][0, -1] == -100
    assert (batch["targets"][0, : prompt - 1] == -100).all()
    image_positions = torch.nonzero(theirs["input_ids"][0] == batches.image_token_id)[:, 0]
    assert batch["cell_positions"][0].tolist() == image_positions.tolist()


def test_a_mirrored_sample_is_the_mirror_view_with_the_mirror_maps_answer(policy_model_dir):
    from transformers import AutoProcessor

    from freqcache_nav.training import Batches, Demonstrations, patchify

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    frames = np.random.default_rng(1).integers(0, 256, (1, 168, 168, 3), dtype=np.uint8)
    maps = np.zeros((1, 6, 6), bool)
    maps[0, 3, 1:3] = True  # lowest row 3, columns 1 and 2: the sighting is 32; mirrored 33 (columns 3, 4)
    batches = Batches(Demonstrations([frames], [(0, 0, "red box")], maps), processor)
    batch = batches.make([0], [True])
    flipped = np.ascontiguousarray(frames[:, :, ::-1])
    torch.testing.assert_close(batch["pixel_values"], patchify(torch.from_numpy(flipped), batches.mean, batches.std))
    assert batch["goal_maps"][0].reshape(6, 6).nonzero().tolist() == [[3, 3], [3, 4]]
    assert processor.tokenizer.decode(batch["input_ids"][0, batch["attention_mask"][0].bool()][-3:]) == "33<|im_end|>"


def test_system2_answers_only_in_its_grammar(policy_model_dir):
    from transformers import AutoModelForImageTextToText, AutoProcessor

    from freqcache_nav.policy import System2

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    model = AutoModelForImageTextToText.from_pretrained(policy_model_dir).eval()
    system2 = System2(model, processor)
    for value in (10, 90, 200):
        inputs = system2.inputs([np.full((168, 168, 3), value, dtype=np.uint8)], "red box")
        answer = system2.answer(model.generate, inputs)
        sighting = answer.sighting
        assert sighting is None or (0 <= sighting[0] < 6 and 0 <= sighting[1] < 6)
        assert sighting is None or answer.log_odds > 0  # a row digit won, so rows outweigh none


def test_blank_views_are_grey(policy_model_dir):
    from transformers import AutoProcessor

    from freqcache_nav.policy import System2

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    grey = System2(ON_CPU, processor).inputs([np.full((168, 168, 3), 128, np.uint8)], "red box")
    noise = np.random.default_rng(0).integers(0, 256, (168, 168, 3), dtype=np.uint8)
    blank = System2(ON_CPU, processor, blank=True).inputs([noise], "red box")
    torch.testing.assert_close(blank["pixel_values"], grey["pixel_values"])


def test_a_tokenizer_without_the_answer_words_is_refused(processor):
    from freqcache_nav.policy import answer_token_ids

    with pytest.raises(NavError, match=r"into \d+ tokens: no policy"):
        answer_token_ids(processor.tokenizer, (6, 6))  # the tiny model's tokenizer never learnt "none" alone


def test_goal_cells_are_the_tokens_showing_the_goal_and_nothing_else(world):
    """Facing the goal, its tokens lie in the centre columns; facing away, no token shows it;
    leaving it out changes nothing after."""
    import math

    from freqcache_nav.task import bearing
    from freqcache_nav.training import goal_cells

    episode = make_episode("train", 0)
    first = world.reset(episode)
    x, z, direction = world.pose
    goal = episode.goals[0]
    facing = direction + bearing(x, z, direction, episode.objects[goal])
    view = world.view_towards(facing)
    cells = goal_cells(view, world.view_without(goal, facing))
    assert cells.any() and set(np.nonzero(cells)[1]) <= {1, 2, 3, 4} and cells[:, 2:4].any()
    away = facing + math.pi
    assert not goal_cells(world.view_towards(away), world.view_without(goal, away)).any()
    assert np.array_equal(world.view_towards(direction), first)  # the object is back, the agent unmoved


def test_collection_names_every_object_over_every_visited_view(world):
    """Each visited view is a sample under every object's name, labelled with that object's goal
    map; the expert (noise 0) drives."""
    from freqcache_nav.training import TrainSettings, collect, goal_cells

    demos = collect(TrainSettings(episodes=1, noise=0.0, max_steps=6), log=lambda _: None)
    episode = make_episode("train", 0)
    frames = demos.frames[0]
    names = [o.name for o in episode.objects]
    assert demos.samples == [(0, view, name) for view in range(len(frames) - 1) for name in names][: len(demos.samples)]
    assert len(demos.samples) == len(names) * min(6, len(frames))
    expert = Expert(episode)
    world.reset(episode)
    for view in range(3):
        for k in range(len(names)):
            expected = goal_cells(frames[view], world.view_without(k, world.pose[2]))
            assert np.array_equal(demos.goal_maps[view * len(names) + k], expected), (view, k)
        world.step(expert.act(*world.pose, 0))
    assert demos.goal_maps.any() and not demos.goal_maps.all()


def synthetic_demos() -> object:
    """Four views with a bright square somewhere: the goal map is the square's tokens."""
    from freqcache_nav.training import Demonstrations

    frames = np.zeros((4, 168, 168, 3), np.uint8)
    maps = np.zeros((8, 6, 6), bool)
    samples = []
    for k in range(4):
        row, col = k + 1, (3 * k) % 6
        frames[k, row * 28 : (row + 1) * 28, col * 28 : (col + 1) * 28] = (255, 0, 0)
        samples += [(0, k, "red box"), (0, k, "blue key")]
        maps[2 * k, row, col] = True  # the blue key is nowhere
    return Demonstrations([frames], samples, maps)


def test_a_resumed_run_trains_the_weights_an_unbroken_one_does(policy_model_dir, tmp_path):
    """Stopped after 2 batches and resumed from accelerate's state, training ends with the same
    weights, map head and history as 4 batches in one go."""
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    from freqcache_nav.training import TrainOptions, TrainSettings, train

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    settings = TrainSettings(batches=4, batch_size=4, warmup=2, save_every=2)
    runs = {}
    for name, stops in (("unbroken", [4]), ("resumed", [2, 4])):
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(policy_model_dir)
        for k, stop in enumerate(stops):
            options = TrainOptions(tmp_path / name, resume=k > 0, until=stop)
            head, history = train(model, processor, synthetic_demos(), settings, options, log=lambda _: None)
        runs[name] = (model.state_dict(), head.state_dict(), history)
    (weights, head, history), (weights2, head2, history2) = runs["unbroken"], runs["resumed"]
    for name in weights:
        torch.testing.assert_close(weights[name], weights2[name], rtol=0, atol=0, msg=name)
    torch.testing.assert_close(head["weight"], head2["weight"], rtol=0, atol=0)
    assert [h["batch"] for h in history2] == [2, 4] and history2[-1]["answer_loss"] == history[-1]["answer_loss"]


def test_a_resumed_run_may_change_its_schedule_length_and_says_so(policy_model_dir, tmp_path):
    """The schedule's length (``batches``) may change on resume, past the batches done, and the
    history records it; any other setting changed is refused."""
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    from freqcache_nav.training import TrainOptions, TrainSettings, train

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(policy_model_dir)
    settings = TrainSettings(batches=6, batch_size=4, warmup=2, save_every=2)
    train(model, processor, synthetic_demos(), settings, TrainOptions(tmp_path, until=2), log=lambda _: None)
    for changed, message in (({"batches": 2}, "2 batches done: batches must be more"),
                             ({"lr": 0.5}, "saved with lr=0.001")):  # fmt: skip
        with pytest.raises(NavError, match=message):
            train(model, processor, synthetic_demos(), dataclasses.replace(settings, **changed),
                  TrainOptions(tmp_path, resume=True), log=lambda _: None)  # fmt: skip
    _, history = train(model, processor, synthetic_demos(), dataclasses.replace(settings, batches=4),
                       TrainOptions(tmp_path, resume=True), log=lambda _: None)  # fmt: skip
    assert [h["batch"] for h in history] == [2, 2, 4]
    assert history[1] == {"batch": 2, "schedule_from": 6, "schedule_to": 4}


def test_freeze_vision_trains_the_language_model_and_keeps_the_vision_tower(policy_model_dir):
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    from freqcache_nav.training import TrainSettings, train

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(policy_model_dir)
    before = {name: tensor.clone() for name, tensor in model.state_dict().items()}
    settings = TrainSettings(batches=2, batch_size=4, warmup=1, freeze_vision=True)
    train(model, processor, synthetic_demos(), settings, log=lambda _: None)
    after = model.state_dict()
    vision = [name for name in before if "visual." in name]
    language = [name for name in before if "visual." not in name]
    assert vision and language
    assert all(torch.equal(before[name], after[name]) for name in vision)
    assert not all(torch.equal(before[name], after[name]) for name in language)


def test_resuming_without_a_state_is_refused(policy_model_dir, tmp_path):
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    from freqcache_nav.training import TrainOptions, TrainSettings, train

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(policy_model_dir)
    with pytest.raises(NavError, match="nothing to resume"):
        train(model, processor, synthetic_demos(), TrainSettings(), TrainOptions(tmp_path / "none", resume=True))


def test_training_lowers_both_losses_and_saves_an_ordinary_checkpoint(policy_model_dir, tmp_path):
    from transformers import AutoModelForImageTextToText, AutoProcessor, Qwen2_5_VLForConditionalGeneration

    from freqcache_nav.policy import MAP_HEAD_FILE, load_map_head
    from freqcache_nav.training import TrainSettings, save_policy, train

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(policy_model_dir)
    settings = TrainSettings(batches=30, batch_size=8, warmup=3, save_every=10, lr=2e-3)
    head, history = train(model, processor, synthetic_demos(), settings, log=lambda _: None)
    assert (
        history[-1]["answer_loss"] < history[0]["answer_loss"] / 2 and history[-1]["map_loss"] < history[0]["map_loss"]
    )
    assert not model.training
    save_policy(model, head, tmp_path / "policy", settings, history)
    record = json.loads((tmp_path / "policy" / "training.json").read_text())
    assert record["settings"]["batches"] == 30 and len(record["history"]) == 3
    assert (tmp_path / "policy" / MAP_HEAD_FILE).is_file()
    AutoModelForImageTextToText.from_pretrained(tmp_path / "policy")
    loaded = load_map_head(tmp_path / "policy", model.config.get_text_config().hidden_size)
    torch.testing.assert_close(loaded.weight, head.weight)


def test_none_weight_scales_the_answers_where_the_goal_is_not_in_view(policy_model_dir):
    """With ``none_weight`` 0 the answer's loss is the loss of the samples that see their goal."""
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    from freqcache_nav.training import Batches, Heads, losses

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(policy_model_dir).eval()
    demos = synthetic_demos()
    batches = Batches(demos, processor)
    head = torch.nn.Linear(256, 1)
    with torch.no_grad():
        seen_only = losses(model, Heads(head), batches, batches.make([0, 2], [False, False]))["answer"]
        mixed = losses(model, Heads(head), batches, batches.make([0, 1, 2, 3], [False] * 4), none_weight=0.0)["answer"]
        unweighted = losses(model, Heads(head), batches, batches.make([0, 1, 2, 3], [False] * 4))["answer"]
    torch.testing.assert_close(mixed, seen_only)
    assert not torch.isclose(unweighted, seen_only)


def test_the_kind_loss_labels_each_vision_token_with_the_kinds_it_shows_mirrored_with_its_view(policy_model_dir):
    """A batch's kind map is the union of its view's goal maps per kind, flipped with the view;
    without a kind head the kind loss is 0."""
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    from freqcache_nav.task import KINDS
    from freqcache_nav.training import Batches, Heads, losses

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(policy_model_dir).eval()
    demos = synthetic_demos()
    batches = Batches(demos, processor)
    batch = batches.make([1, 1], [False, True])  # view 0 asked for the blue key: the red box is still its kind
    box = batch["kind_maps"][..., KINDS.index("box")].view(2, 6, 6)
    assert box[0].bool().equal(torch.from_numpy(demos.goal_maps[0]))
    assert box[1].bool().equal(torch.from_numpy(demos.goal_maps[0][:, ::-1].copy()))
    assert batch["kind_maps"][..., KINDS.index("key")].sum() == 0
    head, kind_head = torch.nn.Linear(256, 1), torch.nn.Linear(256, len(KINDS))
    with torch.no_grad():
        without = losses(model, Heads(head), batches, batch)["kind"]
        kind = losses(model, Heads(head, kind=kind_head), batches, batch)["kind"]
    assert float(without) == 0.0 and float(kind) > 0.0


@pytest.mark.parametrize(("prompt", "n_history"), [("goal", 0), ("internnav", 0), ("internnav", 3)])
def test_the_goal_targets_start_right_after_the_goal_name_and_name_its_colour_and_kind(
    policy_model_dir, prompt, n_history
):
    from transformers import AutoProcessor

    from freqcache_nav.task import COLOURS, KINDS
    from freqcache_nav.training import Batches

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    batches = Batches(synthetic_demos(), processor, prompt)
    batch = batches.make([0, 1], [False, False], [(n_history, 5), (n_history, 6)] if prompt == "internnav" else None)
    for row, (end, colour, kind) in enumerate(batch["goals"].tolist()):
        name = ("red box", "blue key")[row]
        ids = batch["input_ids"][row].tolist()
        assert processor.tokenizer.decode(ids[:end]).endswith(f"go to the {name}")
        assert not processor.tokenizer.decode(ids[: end - 1]).endswith(f"go to the {name}")
        assert (COLOURS[colour], KINDS[kind]) == tuple(name.split())


def test_the_goal_head_is_trained_only_with_its_weight_and_learns_the_goal(policy_model_dir):
    """With ``goal_weight`` 0 the goal term is 0; with it, the goal head's loss falls."""
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    from freqcache_nav.training import TrainSettings, train

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    histories = {}
    for weight in (0.0, 1.0):
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(policy_model_dir)
        settings = TrainSettings(batches=20, batch_size=8, warmup=2, save_every=10, lr=2e-3, goal_weight=weight)
        _, histories[weight] = train(model, processor, synthetic_demos(), settings, log=lambda _: None)
    assert all(h["goal_loss"] == 0.0 for h in histories[0.0])
    assert histories[1.0][-1]["goal_loss"] < histories[1.0][0]["goal_loss"] / 2


def test_a_further_stage_starts_from_the_given_map_head_and_records_its_start(policy_model_dir, tmp_path):
    """``TrainOptions(head=...)`` trains the given head, not a fresh one (with lr 0 it comes back
    unchanged), and ``save_policy(init=...)`` keeps the earlier stage's record."""
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    from freqcache_nav.training import TrainOptions, TrainSettings, save_policy, train

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(policy_model_dir)
    given = torch.nn.Linear(model.config.get_text_config().hidden_size, 1)
    torch.nn.init.constant_(given.weight, 0.25)
    settings = TrainSettings(batches=1, batch_size=2, warmup=1, save_every=1, lr=0.0)
    head, history = train(model, processor, synthetic_demos(), settings, TrainOptions(head=given), log=lambda _: None)
    torch.testing.assert_close(head.weight, torch.full_like(head.weight, 0.25))
    earlier = {"settings": {"batches": 3000}, "history": []}
    save_policy(model, head, tmp_path / "policy", settings, history, init=earlier)
    assert json.loads((tmp_path / "policy" / "training.json").read_text())["init"] == earlier
