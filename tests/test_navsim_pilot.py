"""System 2's answer format, System 1's rules and the task's levels, without a renderer or a model."""

from __future__ import annotations

import numpy as np
import pytest

from freqcache_nav.errors import NavError
from freqcache_nav.pilot import FULL_TURN, Pilot, PilotSettings
from freqcache_nav.sighting import Answer, answer_text, parse_answer, sighting_from_map
from freqcache_nav.task import FORWARD, LEFT, RIGHT, STOP, make_episode

GRID = (6, 6)


def goal_map(*cells: tuple[int, int]) -> np.ndarray:
    out = np.zeros(GRID, bool)
    for row, col in cells:
        out[row, col] = True
    return out


def test_the_sighting_is_the_lowest_row_and_its_most_central_column():
    assert sighting_from_map(goal_map()) is None
    assert sighting_from_map(goal_map((1, 0), (3, 0), (3, 4), (3, 5))) == (3, 4)  # row 3; 4 is nearer 2.5
    assert sighting_from_map(goal_map((5, 2), (5, 3))) == (5, 2)  # a tie: the left one
    assert sighting_from_map(goal_map((0, 5))) == (0, 5)


@pytest.mark.parametrize("sighting", [None, (0, 0), (5, 2), (3, 5)])
def test_an_answer_names_its_sighting(sighting):
    assert parse_answer(answer_text(sighting), GRID) == sighting


@pytest.mark.parametrize("text", ["", "6 1", "61", "16", "5", "nothing", "ab"])
def test_an_answer_outside_the_grammar_is_an_error(text):
    with pytest.raises(NavError, match="names no cell"):
        parse_answer(text, GRID)


def view(value: int) -> np.ndarray:
    return np.full((4, 4, 3), value, np.uint8)


def drive(pilot: Pilot, sightings: list, views: list[int] | None = None) -> list[int]:
    """The actions for ``sightings``, each answered surely (with ``Answer``s as they are)."""
    views = views if views is not None else list(range(len(sightings)))  # a new view every step
    answers = [s if isinstance(s, Answer) else Answer.certain(s) for s in sightings]
    return [pilot.act(a, view(v)) for a, v in zip(answers, views, strict=True)]


def no_scan(**settings) -> PilotSettings:
    return PilotSettings(scan=0, **settings)


def test_it_searches_left_and_servos_on_the_goals_column():
    pilot = Pilot(["red box"], GRID, no_scan(deadband=1.0, memory=0))
    assert drive(pilot, [None, None, (2, 0), (2, 3), (2, 2)]) == [LEFT, LEFT, LEFT, FORWARD, FORWARD]
    pilot = Pilot(["red box"], GRID, no_scan(deadband=1.0))
    assert drive(pilot, [(2, 5), (2, 4)]) == [RIGHT, RIGHT]


def test_no_turn_undoes_the_last_one_and_a_search_keeps_its_way():
    pilot = Pilot(["red box"], GRID, no_scan(deadband=0.5, memory=0))
    # right, then a goal left of the centre: forward, not back left; lost: search on to the right
    assert drive(pilot, [(2, 5), (2, 1), None, None]) == [RIGHT, FORWARD, RIGHT, RIGHT]


def test_a_whole_turn_without_a_sighting_walks_on():
    pilot = Pilot(["red box"], GRID, no_scan(memory=0, explore_steps=2))
    assert drive(pilot, [None] * (FULL_TURN + 3)) == [LEFT] * FULL_TURN + [FORWARD, FORWARD, LEFT]


def test_it_stops_after_enough_close_sightings_and_asks_for_the_next_goal_first():
    pilot = Pilot(["red box", "blue key"], GRID, no_scan(approach=2))
    assert pilot.goal_name == "red box"
    assert drive(pilot, [(5, 2), (5, 2)]) == [FORWARD, LEFT]  # reached: the next goal is looked for
    assert pilot.goal_name == "blue key"
    assert drive(pilot, [(5, 3), (5, 3)], views=[7, 8]) == [FORWARD, STOP]


def test_a_forward_step_that_left_the_view_unchanged_is_stepped_around():
    pilot = Pilot(["red box"], GRID, no_scan(aside_turns=2, aside_steps=1))
    actions = drive(pilot, [(2, 2)] * 6, views=[0, 0, 1, 2, 3, 4])
    assert actions == [FORWARD, RIGHT, RIGHT, FORWARD, FORWARD, FORWARD]


def test_blocked_again_on_the_way_aside_it_steps_aside_left_then_searches_right():
    """The obstacle lies on the right (turning right led into it): left, as far past the heading it
    came from, then left again; once aside, the search turns right, where the goal now lies."""
    pilot = Pilot(["red box"], GRID, no_scan(aside_turns=2, aside_steps=1, memory=0))
    views = [0, 0, 1, 2, 2, 3, 4, 5, 6, 6, 7, 8, 9]
    actions = drive(pilot, [(2, 2)] * 12 + [None], views=views)
    assert actions == [FORWARD, RIGHT, RIGHT, FORWARD, LEFT, LEFT, LEFT, LEFT, FORWARD, LEFT, LEFT, FORWARD, RIGHT]


@pytest.mark.parametrize(
    ("setting", "value"),
    [
        ("deadband", -1.0),
        ("approach", 0),
        ("close_row", -1),
        ("explore_steps", 0),
        ("scan", 2),
        ("scan_window", 4),
        ("scan_window", FULL_TURN + 1),
    ],
)
def test_pilot_settings_out_of_range_are_refused(setting, value):
    with pytest.raises(NavError, match=setting):
        PilotSettings(**{setting: value})


@pytest.mark.parametrize("index", range(20))
def test_the_levels_choose_the_distractors(index):
    alone, apart, alike = (make_episode("val", index, level) for level in (0, 1, 2))
    assert [o.name for o in alone.objects] == alone.goal_names
    goal = apart.objects[apart.goals[0]]
    others = [o for k, o in enumerate(apart.objects) if k not in apart.goals]
    assert others and all(o.colour != goal.colour and o.kind != goal.kind for o in others)
    first = alike.objects[alike.goals[0]]
    assert any(o.colour == first.colour for o in alike.objects[1:]) and any(
        o.kind == first.kind for o in alike.objects[1:]
    )
    assert alone.goal_names[0] == apart.goal_names[0] == alike.goal_names[0]  # the same goal at every level


def test_an_unknown_level_is_refused():
    with pytest.raises(NavError, match="unknown level 3"):
        make_episode("val", 0, 3)


def test_close_sightings_must_come_in_a_row():
    pilot = Pilot(["red box"], GRID, no_scan(approach=2))
    assert drive(pilot, [(5, 2), (3, 2), (5, 2), (5, 2)]) == [FORWARD, FORWARD, FORWARD, STOP]


def test_memory_keeps_a_lost_sighting_for_its_steps_then_searches():
    pilot = Pilot(["red box"], GRID, no_scan(memory=2, deadband=0.5))
    assert drive(pilot, [(2, 5), None, None, None]) == [RIGHT, RIGHT, RIGHT, RIGHT]
    pilot = Pilot(["red box"], GRID, no_scan(memory=2, deadband=0.5))
    assert drive(pilot, [(2, 2), None, None, None, None]) == [FORWARD, FORWARD, FORWARD, LEFT, LEFT]


def scan_answers(log_odds: dict[int, float], sighting=(2, 2)) -> list[Answer]:
    """A scan's answers: ``log_odds`` at the given headings (a sighting there), none elsewhere."""
    return [Answer(sighting, log_odds[k]) if k in log_odds else Answer.certain(None) for k in range(FULL_TURN)]


@pytest.mark.parametrize(("surest", "back"), [(3, [LEFT] * 4), (20, [RIGHT] * 3), (FULL_TURN - 1, [])])
def test_the_scan_turns_a_whole_circle_then_faces_the_surest_heading(surest, back):
    pilot = Pilot(["red box"], GRID, PilotSettings(memory=0, scan_window=1))
    answers = scan_answers({1: 0.5, surest: 2.0, (surest + 12) % FULL_TURN: 1.0})
    assert drive(pilot, answers) == [LEFT] * (FULL_TURN - 1) + [back[0] if back else FORWARD]
    assert drive(pilot, [(2, 2)] * len(back)) == back[1:] + [FORWARD] * bool(back)  # facing it: servo on


def test_a_scan_that_sees_nothing_explores_and_each_goal_gets_its_own():
    pilot = Pilot(["red box", "blue key"], GRID, PilotSettings(approach=1, explore_steps=2, memory=0))
    assert drive(pilot, [None] * FULL_TURN) == [LEFT] * (FULL_TURN - 1) + [FORWARD]
    assert drive(pilot, [None, (5, 2)]) == [FORWARD, LEFT]  # explored; close at once: the next goal
    assert pilot.goal_name == "blue key"
    assert drive(pilot, [None]) == [LEFT]  # the blue key's scan has begun
    assert pilot.scan_log_odds == [-1.0]


def test_a_scan_ignores_headings_that_lean_to_none():
    pilot = Pilot(["red box"], GRID, PilotSettings(memory=0))
    actions = drive(pilot, scan_answers({5: -0.5}, sighting=None))
    assert actions == [LEFT] * (FULL_TURN - 1) + [FORWARD]  # nothing leaned to a cell: explore


def test_the_scan_ranks_a_heading_by_the_mean_of_its_window():
    spike, plateau = {3: 3.0}, {k: 1.0 for k in range(14, 19)}  # one sure view; five fairly sure ones
    alone = Pilot(["red box"], GRID, PilotSettings(memory=0, scan_window=1))
    assert drive(alone, scan_answers(spike | plateau))[-1] == LEFT  # heading 3: four turns left
    assert alone.queue == [LEFT] * 3
    windowed = Pilot(["red box"], GRID, PilotSettings(memory=0, scan_window=5))
    assert drive(windowed, scan_answers(spike | plateau))[-1] == RIGHT  # heading 16, the plateau's middle
    assert windowed.queue == [RIGHT] * 6  # seven turns right of heading 23
