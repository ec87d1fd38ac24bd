"""System 1: a scripted controller that drives from System 2's sightings, as InternVLA-N1's
System 1 drives from its System 2's pixel goal.

Each step it gets System 2's answer for the goal it is after (``sighting.py``: the sighting and
how sure) and the current view:

- scan: at the start of each goal, turn a whole circle, one view per heading, then turn back to
  the heading where System 2 leaned most to a cell (its log-odds against ``none``, averaged
  over ``scan_window`` headings about each, about the camera's field of view at 5) and go on
  from there; where no heading leans to a cell, explore. Driving at the first sighting sent the
  robot to look-alikes; the surest of all headings is more often the goal (docs/navigation.md).
- blocked: the last action was ``↑`` and the view did not change (MiniWorld refused the move):
  step aside (``aside_turns`` turns right, ``aside_steps`` steps forward), then search left, where
  the goal was; blocked again on the way, the obstacle (beside the robot, out of view) lies on
  the right: step aside left instead, as far past the heading it came from, then search right;
- search: the goal is not in view: turn, the way of the last turn (left at first), so a search
  never undoes the turn before it; after a whole turn without a sighting (the goal hidden behind
  something), walk ``explore_steps`` forward and search again;
- close: the goal's lowest token sits at row ``close_row`` or below; after ``approach`` such
  sightings in a row the goal counts as reached: STOP at the last goal, else the next goal is
  asked for;
- memory: when System 2 loses a goal it saw at the last step, its sighting is kept for up to
  ``memory`` steps (System 1 follows the last goal between System 2's answers, as InternVLA-N1's
  does), so one missed answer does not start a search;
- servo: turn towards the goal's column when it is more than ``deadband`` columns off the centre,
  unless that turn would undo the last one (then ``↑``); else ``↑``.

The instruction is split into its goals here ("go to the red box, then the blue ball"), so
System 2 is always asked about one object. Settings are chosen on the val split only.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from freqcache_nav.errors import NavError
from freqcache_nav.sighting import Answer, Sighting
from freqcache_nav.task import FORWARD, LEFT, RIGHT, STOP, TURN_STEP

UNDOES = {LEFT: RIGHT, RIGHT: LEFT}
FULL_TURN = round(360 / TURN_STEP)


@dataclass(frozen=True)
class PilotSettings:
    """System 1's settings (see the module docstring)."""

    deadband: float = 1.0  # columns off the centre before a servo turn
    close_row: int = 5  # the goal's lowest row at which it counts as close (5: the bottom of 6)
    approach: int = 3  # close sightings in a row before the goal counts as reached
    aside_turns: int = 3
    aside_steps: int = 2
    explore_steps: int = 4
    memory: int = 3  # steps a lost sighting is kept
    scan: int = 1  # 1: a whole turn at the start of each goal, then face the surest heading; 0: none
    scan_window: int = 5  # headings (odd) whose mean log-odds rank the one in their middle

    def __post_init__(self) -> None:
        for item in fields(self):
            if getattr(self, item.name) < 0:
                raise NavError(f"pilot setting {item.name} must be 0 or more, not {getattr(self, item.name)}")
        for name in ("approach", "explore_steps"):
            if getattr(self, name) < 1:
                raise NavError(f"pilot setting {name} must be at least 1, not {getattr(self, name)}")
        if self.scan not in (0, 1):
            raise NavError(f"pilot setting scan must be 0 or 1, not {self.scan}")
        if self.scan_window % 2 == 0 or self.scan_window > FULL_TURN:
            raise NavError(f"pilot setting scan_window must be odd and at most {FULL_TURN}, not {self.scan_window}")


class Pilot:
    """One episode's System 1 (see the module docstring)."""

    def __init__(self, goal_names: list[str], grid: tuple[int, int], settings: PilotSettings | None = None) -> None:
        self.goal_names, self.grid = goal_names, grid
        self.settings = settings or PilotSettings()
        self.leg = 0  # which goal is being asked for
        self.close_seen = 0
        self.queue: list[int] = []  # the rest of a manoeuvre (stepping aside, exploring)
        self.last_action: int | None = None
        self.last_turn = LEFT
        self.last_view: np.ndarray | None = None
        self.search_turns = 0  # search turns since the goal was last in view
        self.asides = 0  # blocked steps within the manoeuvre under way
        self.remembered: Sighting = None
        self.kept = 0  # steps the remembered sighting has stood in for System 2's
        self.scanned_leg = -1  # the last goal whose scan has started
        self.scan_log_odds: list[float] | None = None  # per heading, while a scan runs

    @property
    def goal_name(self) -> str:
        """The object System 2 is asked about at this step."""
        return self.goal_names[self.leg]

    def act(self, answer: Answer, view: np.ndarray) -> int:
        """The action for this step's answer and view."""
        if self.settings.scan and self.scanned_leg != self.leg and not self.queue:
            self.scanned_leg, self.scan_log_odds = self.leg, []
        if self.scan_log_odds is not None:
            action = self._scan(answer.log_odds)
            if action is not None:
                self.last_view, self.last_action = view, action
                return action
        blocked = self.last_action == FORWARD and self.last_view is not None and np.array_equal(view, self.last_view)
        self.last_view = view
        if blocked:  # also in the middle of a manoeuvre: step aside from here
            self._step_aside()
        if self.queue:  # a manoeuvre's turns leave the search's way as it is
            action = self.queue.pop(0)
        else:
            self.asides = 0
            action = self._decide(answer.sighting)
            self.last_turn = action if action in UNDOES else self.last_turn
        self.last_action = action
        return action

    def _step_aside(self) -> None:
        """Queue a step aside: right at first; blocked again within it, left, as far past the
        heading it came from (the obstacle, out of view, was on the right); blocked once more,
        further left."""
        side = RIGHT if self.asides == 0 else LEFT
        turns = self.settings.aside_turns * (2 if self.asides == 1 else 1)
        self.queue = [side] * turns + [FORWARD] * self.settings.aside_steps
        self.last_turn = UNDOES[side]  # once aside, the goal lies the other way
        self.asides += 1

    def _scan(self, log_odds: float) -> int | None:
        """The scan's next turn; None once it has seen every heading (the turns back to the
        surest one are queued then)."""
        self.scan_log_odds.append(log_odds)
        if len(self.scan_log_odds) < FULL_TURN:
            self.last_turn = LEFT
            return LEFT
        log_odds, self.scan_log_odds = np.array(self.scan_log_odds), None
        if log_odds.max() <= 0:  # the goal is nowhere in view from here: explore at the next search turn
            self.search_turns = FULL_TURN
            return None
        half = self.settings.scan_window // 2
        window = [log_odds[[(k + d) % FULL_TURN for d in range(-half, half + 1)]].mean() for k in range(FULL_TURN)]
        surest = int(np.argmax(window))
        left = (surest + 1) % FULL_TURN  # FULL_TURN - 1 turns left of the first heading, we face the last
        if left:
            self.queue = [LEFT] * left if left <= FULL_TURN // 2 else [RIGHT] * (FULL_TURN - left)
            self.last_turn = self.queue[0]
        return None

    def _decide(self, sighting: Sighting) -> int:
        sighting = self._recall(sighting)
        if sighting is None:
            self.search_turns += 1
            if self.search_turns > FULL_TURN:
                self.search_turns = 0
                self.queue = [FORWARD] * (self.settings.explore_steps - 1)
                return FORWARD
            return self.last_turn
        self.search_turns = 0
        row, col = sighting
        self.close_seen = self.close_seen + 1 if row >= self.settings.close_row else 0
        if self.close_seen >= self.settings.approach:
            if self.leg == len(self.goal_names) - 1:
                return STOP
            self.leg, self.close_seen, self.remembered = self.leg + 1, 0, None
            return self.last_turn  # the next goal is looked for from the next view on
        offset = col - (self.grid[1] - 1) / 2
        if abs(offset) <= self.settings.deadband:
            return FORWARD
        turn = LEFT if offset < 0 else RIGHT
        return FORWARD if self.last_action == UNDOES[turn] else turn

    def _recall(self, sighting: Sighting) -> Sighting:
        """This step's sighting, or the remembered one while System 2 has lost it for at most
        ``memory`` steps."""
        if sighting is not None:
            self.remembered, self.kept = sighting, 0
            return sighting
        if self.remembered is not None and self.kept < self.settings.memory:
            self.kept += 1
            return self.remembered
        self.remembered = None
        return None
