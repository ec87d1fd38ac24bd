"""The task in MiniWorld: seeded rendering, the expert's success, the policy's inputs; skipped
where MiniWorld or its headless EGL is missing (the ``rendering`` fixture, tests/conftest.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.navsim.expert import REGIMES, Expert
from freqcache_hf.navsim.rollout import goal_fields, run_episode, score
from freqcache_hf.navsim.task import FORWARD, LEFT, RIGHT, STOP, make_episode


@pytest.fixture(scope="module")
def world(rendering):
    from freqcache_hf.navsim.world import world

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
    """Every model input of a training batch equals the processor's for the same step (a missing
    mm_token_type_ids once trained a policy on 1-D positions that it never saw again)."""
    from transformers import AutoProcessor

    from freqcache_hf.navsim.policy import NUM_HISTORY, step_inputs
    from freqcache_hf.navsim.training import Batches, Demonstrations, TrainSettings

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (6, 168, 168, 3), dtype=np.uint8)
    sample = (0, 5, 5, 0, FORWARD, REGIMES.index("servo"))
    demos = Demonstrations([frames], [sample], [make_episode("train", 0).instruction], np.zeros((1, 6, 6), bool))
    batches = Batches(demos, processor, TrainSettings())
    ours = batches.model_inputs(batches.make([0]))
    theirs = step_inputs(processor, make_episode("train", 0), list(frames), NUM_HISTORY)
    assert set(theirs) == set(ours)
    for name, value in ours.items():
        torch.testing.assert_close(value, theirs[name], atol=1e-5, rtol=0, check_dtype=False, msg=name)
    image_positions = torch.nonzero(theirs["input_ids"][0] == batches.image_token_id)[:, 0]
    assert batches.make([0])["cell_positions"][0].tolist() == image_positions[-36:].tolist()  # the current view's


def test_a_mirrored_sample_is_the_mirror_room_with_its_turn_swapped_unless_it_searches(policy_model_dir):
    from transformers import AutoProcessor

    from freqcache_hf.navsim.policy import NUM_HISTORY, action_token_ids, step_inputs
    from freqcache_hf.navsim.training import Batches, Demonstrations, TrainSettings

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    frames = np.random.default_rng(1).integers(0, 256, (4, 168, 168, 3), dtype=np.uint8)
    servo, search = REGIMES.index("servo"), REGIMES.index("search")
    samples = [(0, 3, 3, 0, LEFT, servo), (0, 3, 3, 0, FORWARD, servo), (0, 3, 3, 0, LEFT, search)]
    cells = np.zeros((3, 6, 6), bool)
    cells[:, 2, 1] = True  # a goal left of the centre
    demos = Demonstrations([frames], samples, [make_episode("train", 0).instruction], cells)
    batches = Batches(demos, processor, TrainSettings())
    batch = batches.make([0, 1, 2], mirrored=[True, True, True])
    theirs = step_inputs(processor, make_episode("train", 0), list(frames[:, :, ::-1]), NUM_HISTORY)
    per_sample = theirs["pixel_values"].shape[0]
    torch.testing.assert_close(batch["pixel_values"][:per_sample], theirs["pixel_values"], atol=1e-5, rtol=0)
    assert batch["label"].tolist() == [RIGHT, FORWARD, LEFT]
    assert batch["goal_cells"].nonzero().tolist() == [[k, 2 * 6 + 4] for k in range(3)]  # now right of the centre
    assert batch["target"].tolist() == [action_token_ids(processor.tokenizer)[a] for a in (RIGHT, FORWARD, LEFT)]


def test_the_policy_answers_only_actions(policy_model_dir):
    from transformers import AutoModelForImageTextToText, AutoProcessor

    from freqcache_hf.navsim.policy import ActionReader, action_token_ids, generate_kwargs, step_inputs

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    model = AutoModelForImageTextToText.from_pretrained(policy_model_dir).eval()
    assert len(set(action_token_ids(processor.tokenizer).values())) == 4
    frames = [np.full((168, 168, 3), v, dtype=np.uint8) for v in (10, 90, 200)]
    inputs = step_inputs(processor, make_episode("train", 1), frames, 3)
    output = model.generate(**inputs, **generate_kwargs(processor.tokenizer))
    assert ActionReader(processor.tokenizer)(output, inputs["input_ids"].shape[1]) in (STOP, FORWARD, LEFT, RIGHT)


def test_a_tokenizer_without_the_actions_is_refused(processor):
    from freqcache_hf.navsim.policy import action_token_ids

    with pytest.raises(FreqCacheError, match="into 2 tokens: not a policy"):
        action_token_ids(processor.tokenizer)  # the tiny model's tokenizer never learnt "←" alone


def test_turned_views_are_the_views_after_turning_with_the_experts_action_there(world):
    """Turned samples are what the robot would see had it turned one step either way at a servo
    or final state, with the history of that state, labelled with the expert's action there."""
    from freqcache_hf.navsim.training import TrainSettings, collect

    episode = make_episode("train", 0)  # single goal: progress stays 0
    demos = collect(TrainSettings(episodes=1, noise=0.0, turned_views=1), log=lambda _: None)
    visited = [s for s in demos.samples if s[1] == s[2]]
    turned = [s for s in demos.samples if s[1] != s[2]]
    assert len(turned) == 2 * sum(REGIMES[s[5]] in ("servo", "final") for s in visited) > 0
    assert all(s[2] >= len(visited) for s in turned)  # turned views come after the visited ones
    first = turned[0][1]
    assert [s[1] for s in turned[:2]] == [first, first] and REGIMES[visited[first][5]] in ("servo", "final")

    world.reset(episode)
    for *_, label, _ in visited[:first]:  # noise 0: the expert's actions are the ones taken
        world.step(label)
    expert = Expert(episode)
    after_left = world.step(LEFT)
    left_pose = world.pose
    world.step(RIGHT)
    after_right = world.step(RIGHT)
    seen = [(after_left, left_pose), (after_right, world.pose)]
    for (_, _, view, _, label, regime), (frame, pose) in zip(turned[:2], seen, strict=True):
        assert np.abs(demos.frames[0][view].astype(int) - frame).max() <= 1
        assert label == expert.act(*pose, 0) and REGIMES[regime] == expert.regime(*pose, 0)


def test_other_goals_ask_the_visited_views_about_another_object_with_the_experts_answer_for_it(world):
    """The same views under an instruction naming another object of the room, labelled with the
    expert's action for that object as the goal (the policy must read the instruction)."""
    import dataclasses

    from freqcache_hf.navsim.training import TrainSettings, collect

    episodes = [make_episode("train", i) for i in range(2)]  # episode 0 has one goal: it gets other goals
    demos = collect(TrainSettings(episodes=2, noise=0.0, other_goals=2), log=lambda _: None)
    assert demos.instructions[:3] == [episodes[0].instruction, "go to the " + episodes[0].objects[1].name,
                                      "go to the " + episodes[0].objects[2].name]  # fmt: skip
    assert demos.instructions[3] == episodes[1].instruction
    own = [s for s in demos.samples if s[0] == 0 and s[3] == 0]
    renamed = [s for s in demos.samples if s[0] == 0 and s[3] == 1]
    assert [s[1:3] for s in renamed] == [s[1:3] for s in own]  # the same views, another name
    world.reset(episodes[0])
    expert = Expert(dataclasses.replace(episodes[0], goals=(1,)))
    for (_, step, _, _, label, regime), (*_, own_label, _) in zip(renamed, own, strict=True):
        assert label == expert.act(*world.pose, 0) and REGIMES[regime] == expert.regime(*world.pose, 0), step
        if own_label != STOP:  # noise 0: the episode's own expert drove
            world.step(own_label)
    assert any(a[4] != b[4] for a, b in zip(renamed, own, strict=True))  # the name changes answers


def test_goal_cells_are_the_tokens_showing_the_goal_and_nothing_else(world):
    """Facing the goal, its tokens lie in the centre columns; facing away, no token shows it;
    leaving it out changes nothing after."""
    import math

    from freqcache_hf.navsim.task import bearing
    from freqcache_hf.navsim.training import goal_cells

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


def test_the_grounding_loss_trains_the_model_below_its_last_layer(policy_model_dir):
    """The probe reads the current view's tokens one layer below the last: its gradient reaches
    the vision tower and the first layers, not the last layer."""
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    from freqcache_hf.navsim.training import Batches, Demonstrations, TrainSettings, grounding_loss

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(policy_model_dir)
    frames = np.random.default_rng(2).integers(0, 256, (4, 168, 168, 3), dtype=np.uint8)
    cells = np.zeros((1, 6, 6), bool)
    cells[0, 3, 2:4] = True
    sample = (0, 3, 3, 0, FORWARD, REGIMES.index("servo"))
    demos = Demonstrations([frames], [sample], [make_episode("train", 0).instruction], cells)
    batches = Batches(demos, processor, TrainSettings())
    batch = batches.make([0])
    outputs = model(**batches.model_inputs(batch), output_hidden_states=True)
    probe = torch.nn.Linear(model.get_output_embeddings().in_features, 1)
    grounding_loss(probe, outputs.hidden_states, batch).backward()
    layers = {int(n.split(".layers.")[1].split(".")[0]) for n, _ in model.named_parameters() if ".layers." in n}
    grads = {n: p.grad for n, p in model.named_parameters()}
    last = [g for n, g in grads.items() if f".layers.{max(layers)}." in n]
    assert all(g is None or not g.any() for g in last)
    assert any(g is not None and g.any() for n, g in grads.items() if ".layers.0." in n)
    assert any(g is not None and g.any() for n, g in grads.items() if "visual" in n)


def test_dagger_drives_with_the_learner_and_labels_with_the_expert(world):
    """With ``dagger`` 1 every step is the learner's (a STOP the expert would not make excepted),
    and every visited state is labelled with the expert's action there."""
    from freqcache_hf.navsim.training import TrainSettings, collect

    episode = make_episode("train", 0)  # single goal: progress stays 0
    asked = []

    def learner(state):
        asked.append(state.step)
        return STOP if state.step == 0 else RIGHT

    demos = collect(TrainSettings(episodes=1, dagger=1.0, max_steps=6), log=lambda _: None, learner=learner)
    assert asked == list(range(6)) and [s[1] for s in demos.samples] == list(range(6))
    world.reset(episode)
    expert = Expert(episode)
    for _, step, _, _, label, _ in demos.samples:
        assert label == expert.act(*world.pose, 0) != STOP
        world.step(label if step == 0 else RIGHT)  # the learner's STOP gave way to the expert's action


@pytest.mark.slow
def test_training_lowers_the_loss_on_samples_it_sees_again(policy_model_dir, tmp_path):
    """The whole ``train`` loop, answer and probe, on four samples for three epochs (on the CPU:
    its moves to a CUDA model's device are not exercised here)."""
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    from freqcache_hf.navsim.training import Demonstrations, TrainSettings, save_policy, train

    processor = AutoProcessor.from_pretrained(policy_model_dir)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(policy_model_dir)
    frames = np.random.default_rng(3).integers(0, 256, (4, 168, 168, 3), dtype=np.uint8)
    samples = [(0, step, step, 0, action, REGIMES.index("servo")) for step, action in enumerate((0, 1, 2, 3))]
    cells = np.zeros((4, 6, 6), bool)
    cells[:, 2, 2] = True
    demos = Demonstrations([frames], samples, [make_episode("train", 0).instruction], cells)
    settings = TrainSettings(epochs=3, batch_size=4, lr=1e-3, warmup=1, mirror=0.0, grounding_weight=1.0)
    history = train(model, processor, demos, settings, log=lambda _: None)
    assert [h["epoch"] for h in history] == [0, 1, 2]
    assert history[-1]["loss"] < history[0]["loss"] and not model.training
    save_policy(model, tmp_path / "policy", settings, history)
    record = json.loads((tmp_path / "policy" / "training.json").read_text())
    assert record["device"] == "cpu" and record["settings"]["epochs"] == 3 and len(record["epochs"]) == 3
