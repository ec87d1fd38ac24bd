"""The navigation task without a renderer: seeded episodes, shortest paths, the metrics on
hand-built paths, the paired bootstrap."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from freqcache_nav.errors import NavError
from freqcache_nav.geodesic import DistanceField, shortest_path_length
from freqcache_nav.rollout import score, track_progress
from freqcache_nav.stats import paired_bootstrap_ci
from freqcache_nav.task import (
    AGENT_RADIUS,
    LEFT,
    OBJECT_RADIUS,
    RIGHT,
    SPLIT_SEEDS,
    SUCCESS_DISTANCE,
    Episode,
    NavObject,
    blocked,
    episode_seed,
    make_episode,
)


def test_episodes_are_deterministic_and_the_splits_disjoint():
    assert make_episode("val", 7) == make_episode("val", 7)
    assert make_episode("val", 7) != make_episode("val", 8)
    seeds = {split: {episode_seed(split, i) for i in range(1000)} for split in SPLIT_SEEDS}
    assert not (seeds["train"] & seeds["val"]) and not (seeds["val"] & seeds["test"])
    assert not (seeds["train"] & seeds["test"])
    with pytest.raises(ValueError, match="unknown split 'dev'"):
        make_episode("dev", 0)


@pytest.mark.parametrize("index", range(30))
def test_every_episode_names_one_object_beside_look_alikes(index):
    episode = make_episode("test", index)
    names = [(o.colour, o.kind) for o in episode.objects]
    assert len(set(names)) == len(names) and 3 <= len(names) <= 5
    goal = episode.objects[episode.goals[0]]
    others = [o for o in episode.objects if o is not goal]
    assert any(o.colour == goal.colour for o in others) and any(o.kind == goal.kind for o in others)
    x, z, _ = episode.start
    assert not blocked(episode, x, z)
    assert math.hypot(x - goal.x, z - goal.z) - OBJECT_RADIUS >= 2.0
    assert episode.instruction.startswith(f"go to the {goal.colour} {goal.kind}")


def test_two_step_instructions_occur():
    episodes = [make_episode("train", i) for i in range(200)]
    two = [e for e in episodes if len(e.goals) == 2]
    assert 0.15 < len(two) / len(episodes) < 0.35
    first, second = two[0].goal_objects
    assert two[0].instruction == f"go to the {first.name}, then the {second.name}"


def open_room(objects: tuple[NavObject, ...], goals=(0,), start=(1.0, 1.0, 0.0)) -> Episode:
    return Episode("test", 0, 0, 8.0, 6.0, objects, goals, start)


def test_geodesic_is_the_straight_line_in_an_open_room():
    goal = NavObject("red", "box", 6.0, 4.0)
    field = DistanceField(open_room((goal,)), goal)
    straight = math.hypot(6.0 - 1.0, 4.0 - 1.0)
    assert straight <= field.centre(1.0, 1.0) <= straight * 1.03


def test_geodesic_goes_around_an_obstacle():
    goal = NavObject("red", "box", 6.0, 3.0)
    colours_and_rows = zip(("blue", "grey", "green"), (1.8, 3.0, 4.2), strict=True)
    wall_of_boxes = tuple(NavObject(c, "box", 3.5, z) for c, z in colours_and_rows)
    episode = open_room((goal, *wall_of_boxes), start=(1.0, 3.0, 0.0))
    field = DistanceField(episode, goal)
    assert field.centre(1.0, 3.0) > 5.0 * 1.1  # the straight line (5 m) is blocked
    assert math.isinf(field.centre(3.5, 3.0))  # inside an obstacle's disc


def straight_path(start: tuple[float, float], end: tuple[float, float], step: float = 0.25) -> list[tuple]:
    length = math.hypot(end[0] - start[0], end[1] - start[1])
    n = max(1, math.ceil(length / step))
    return [(start[0] + (end[0] - start[0]) * k / n, start[1] + (end[1] - start[1]) * k / n, 0.0) for k in range(n + 1)]


def test_the_shortest_path_scores_spl_one_and_a_detour_less():
    goal = NavObject("red", "box", 6.0, 1.0)
    episode = open_room((goal,))
    stop = 6.0 - OBJECT_RADIUS - SUCCESS_DISTANCE + 0.01  # just inside the success radius
    best = score(episode, straight_path((1.0, 1.0), (stop, 1.0)), stopped=True)
    assert best["success"] and best["os"] and best["spl"] == pytest.approx(1.0)
    assert best["ne"] == pytest.approx(SUCCESS_DISTANCE - 0.01, abs=0.05)

    detour = straight_path((1.0, 1.0), (3.0, 4.0))[:-1] + straight_path((3.0, 4.0), (stop, 1.0))
    scored = score(episode, detour, stopped=True)
    assert scored["success"] and scored["spl"] == pytest.approx(scored["shortest"] / scored["path_length"])
    assert scored["spl"] < 0.75


def test_not_stopping_or_stopping_short_fails():
    goal = NavObject("red", "box", 6.0, 1.0)
    episode = open_room((goal,))
    through = straight_path((1.0, 1.0), (4.7, 1.0)) + straight_path((4.7, 1.0), (2.0, 1.0))[1:]
    wandered = score(episode, through, stopped=True)
    assert not wandered["success"] and wandered["os"] and wandered["spl"] == 0.0
    assert wandered["ne"] == pytest.approx(6.0 - 2.0 - OBJECT_RADIUS, rel=0.03)
    never = score(episode, straight_path((1.0, 1.0), (4.7, 1.0)), stopped=False)
    assert not never["success"] and never["os"]


def test_two_goals_must_be_visited_in_order():
    first, second = NavObject("red", "box", 2.0, 5.0), NavObject("blue", "ball", 6.0, 1.0)
    episode = open_room((first, second), goals=(0, 1))
    stop = (6.0 - OBJECT_RADIUS - 0.5, 1.0)
    direct = score(episode, straight_path((1.0, 1.0), stop), stopped=True)
    assert not direct["success"] and not direct["os"]  # the first goal was never passed
    via = straight_path((1.0, 1.0), (2.0, 3.7))[:-1] + straight_path((2.0, 3.7), stop)
    fields = [DistanceField(episode, g) for g in episode.goal_objects]
    assert track_progress(fields, via)[-1] == 1
    visited = score(episode, via, stopped=True, fields=fields)
    assert visited["success"] and visited["shortest"] < visited["path_length"]
    assert visited["spl"] == pytest.approx(visited["shortest"] / visited["path_length"])
    assert visited["shortest"] == pytest.approx(shortest_path_length(episode, (1.0, 1.0), fields))


def test_blocked_is_the_agent_disc_against_walls_and_objects():
    box = NavObject("red", "box", 4.0, 3.0)
    episode = open_room((box,))
    assert blocked(episode, AGENT_RADIUS - 0.01, 3.0) and not blocked(episode, AGENT_RADIUS + 0.01, 3.0)
    assert blocked(episode, 4.0 + AGENT_RADIUS + OBJECT_RADIUS - 0.01, 3.0)
    assert not blocked(episode, 4.0 + AGENT_RADIUS + OBJECT_RADIUS + 0.01, 3.0)


def test_paired_bootstrap():
    same = [1.0, 0.0, 1.0, 1.0]
    assert paired_bootstrap_ci(same, same) == (0.0, 0.0)
    rng = np.random.default_rng(0)
    control = rng.random(200) < 0.7
    treated = control & (rng.random(200) < 0.8)  # about 14 points worse
    low, high = paired_bootstrap_ci(treated.tolist(), control.tolist())
    delta = treated.mean() - control.mean()
    assert low < delta < high < 0
    with pytest.raises(ValueError, match="same, non-empty"):
        paired_bootstrap_ci([1.0], [1.0, 0.0])


def test_episode_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        make_episode("test", 0).width = 3.0


@pytest.mark.parametrize("side", [1, -1])
def test_the_expert_searches_one_way_and_goes_round_what_blocks(side):
    """Out of view with nothing in the way the expert turns SEARCH_TURN on either side (the way
    to turn is not in the view); in view it turns towards the goal; a wall of boxes in between
    hands the decision to the planner."""
    from freqcache_nav.expert import SEARCH_TURN, Expert

    goal = NavObject("red", "box", 6.0, 3.0)
    expert = Expert(open_room((goal,)))
    facing_goal = 0.0  # heading +x from (1, 3): bearing 0
    assert expert.act(1.0, 3.0, facing_goal + side * math.radians(90), 0) == SEARCH_TURN
    assert expert.regime(1.0, 3.0, facing_goal + side * math.radians(90), 0) == "search"
    in_view = expert.act(1.0, 3.0, facing_goal + side * math.radians(25), 0)
    assert in_view == (RIGHT if side > 0 else LEFT) and expert.regime(1.0, 3.0, side * math.radians(25), 0) == "servo"

    wall = tuple(NavObject(c, "box", 3.5, z) for c, z in zip(("blue", "grey", "green"), (1.8, 3.0, 4.2), strict=True))
    blocked_expert = Expert(open_room((goal, *wall)))
    assert blocked_expert.regime(1.0, 3.0, side * math.radians(90), 0) == "planner"


def test_demonstrations_of_an_older_layout_are_refused(tmp_path):
    from freqcache_nav.training import load_demonstrations

    path = tmp_path / "old.npz"  # the action-answer layout of the policies before System 2
    np.savez(path, samples=np.zeros((3, 6), dtype=int), instructions=np.array(["go to the red box"]),
             goal_cells=np.zeros((3, 6, 6), bool), frames_0=np.zeros((2, 4, 4, 3), dtype=np.uint8))  # fmt: skip
    with pytest.raises(NavError, match="older layout; collect them again"):
        load_demonstrations(path)


def test_demonstrations_come_back_as_saved(tmp_path):
    from freqcache_nav.training import (
        Demonstrations,
        TrainSettings,
        check_collected,
        collection_settings,
        load_demonstrations,
        save_demonstrations,
    )

    maps = np.zeros((2, 6, 6), bool)
    maps[1, 2, 3] = True
    samples = [(0, 1, "red box"), (0, 1, "blue key")]
    frames = [np.ones((2, 4, 4, 3), np.uint8)]
    demos = Demonstrations(frames, samples, maps, collection_settings(TrainSettings()))
    save_demonstrations(demos, tmp_path / "demos.npz")
    back = load_demonstrations(tmp_path / "demos.npz")
    assert back.samples == demos.samples and back.collected == demos.collected
    assert np.array_equal(back.goal_maps, maps) and np.array_equal(back.frames[0], demos.frames[0])
    check_collected(back, TrainSettings(lr=1e-3, batches=5))  # training settings may differ
    with pytest.raises(NavError, match=r"collected with episodes=600, seed=0, not episodes=200, seed=3"):
        check_collected(back, TrainSettings(episodes=200, seed=3))


@pytest.mark.parametrize(("setting", "value"), [("mirror", 1.5), ("noise", -0.1), ("map_weight", -1.0), ("batches", 0)])
def test_training_settings_out_of_range_are_refused(setting, value):
    from freqcache_nav.training import TrainSettings

    with pytest.raises(NavError, match=setting):
        TrainSettings(**{setting: value})


def test_a_batch_is_a_function_of_the_seed_and_its_index_alone():
    from freqcache_nav.training import TrainSettings, batch_plan

    settings = TrainSettings(batch_size=4)
    plans = [batch_plan(settings, list(range(10)), k) for k in range(6)]
    assert plans == [batch_plan(settings, list(range(10)), k) for k in range(6)]
    epoch = sorted(i for chosen, _ in plans[:3] for i in chosen)
    assert epoch == list(range(10)) and plans[3] != plans[0]  # each epoch every sample once, in a new order


def test_an_epoch_repeats_the_samples_whose_view_shows_another_object_of_their_colour():
    import numpy as np

    from freqcache_nav.training import Demonstrations, TrainSettings, epoch_samples, lookalikes

    shown, hidden = np.ones((6, 6), bool), np.zeros((6, 6), bool)
    samples = [(0, 0, "red box"), (0, 0, "red ball"), (0, 0, "blue key"), (0, 1, "red box"), (0, 1, "red ball")]
    maps = np.stack([shown, shown, hidden, shown, hidden])  # view 1 shows the red box alone
    demos = Demonstrations(frames=[], samples=samples, goal_maps=maps)
    assert lookalikes(demos, "colour").tolist() == [True, True, False, False, True]
    assert epoch_samples(demos, TrainSettings()) == [0, 1, 2, 3, 4]
    assert epoch_samples(demos, TrainSettings(lookalike_repeat=3)) == [0, 0, 0, 1, 1, 1, 2, 3, 4, 4, 4]


def test_a_lookalike_shares_the_colour_the_kind_or_either_as_the_setting_says():
    from freqcache_nav.training import Demonstrations, TrainSettings, lookalikes

    shown, hidden = np.ones((6, 6), bool), np.zeros((6, 6), bool)
    samples = [(0, 0, "red box"), (0, 0, "red ball"), (0, 0, "blue box"), (0, 0, "green key")]
    demos = Demonstrations(frames=[], samples=samples, goal_maps=np.stack([shown, shown, shown, hidden]))
    assert lookalikes(demos, "colour").tolist() == [True, True, False, False]
    assert lookalikes(demos, "kind").tolist() == [True, False, True, False]
    assert lookalikes(demos, "either").tolist() == [True, True, True, False]
    with pytest.raises(NavError, match="lookalike must be one of colour, kind, either"):
        TrainSettings(lookalike="shape")
