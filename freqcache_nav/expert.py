"""The scripted expert: the action that most shortens the path to the current goal.

At each pose it looks at every heading reachable by turning (15 degree steps) and the position one
forward step along it, and picks the heading with the fewest actions to go: the turns, the
forward steps still needed to reach the goal's region (geodesic path length from the field) and,
once inside the last goal's region, the turns left to face it. Turning first and then walking is
the same plan seen one step later, so the choice does not flip back and forth.

The last goal's region is ``STOP_DISTANCE`` from its surface (inside the 1 m success radius);
there the expert turns to face the goal and stops. An earlier goal only has to be passed within
``PASS_DISTANCE``; the tracker in ``rollout.py`` then moves the target on.

When the straight line to the goal is clear, the expert acts on what it sees instead. With the
goal in view it servos: forward while the goal lies within ``DEADBAND`` of the image centre, else
a turn towards it. With the goal out of view it searches: it turns ``SEARCH_TURN`` until the goal
comes into view, whichever way is shorter (the shorter way is not in the view, so a policy could
only guess it; guesses that flip between left and right make a cloned policy turn back and
forth for ever). Both cost path length (SPL below the planner's own) but make the actions a
function of the view, which a policy cloned from the expert has to learn. The planner decides
only where something stands in the way.
"""

from __future__ import annotations

import math

from freqcache_nav.geodesic import DistanceField
from freqcache_nav.task import (
    AGENT_RADIUS,
    FORWARD,
    FORWARD_STEP,
    LEFT,
    OBJECT_RADIUS,
    RIGHT,
    STOP,
    TURN_STEP,
    Episode,
    bearing,
    blocked,
    forward_vector,
)

STOP_DISTANCE = 0.8  # metres from the goal's surface: inside the 1 m success radius, with margin
PASS_DISTANCE = 0.9
FACING = math.radians(10.0)
DEADBAND = math.radians(16.0)
IN_VIEW = math.radians(33.0)  # inside the 70 degree field of view, with a margin
SEARCH_TURN = LEFT


class Expert:
    """Expert actions for one episode (its distance fields are built once, ~0.1 s per goal)."""

    def __init__(self, episode: Episode, fields: list[DistanceField] | None = None) -> None:
        self.episode = episode
        self.fields = fields if fields is not None else [DistanceField(episode, g) for g in episode.goal_objects]

    def regime(self, x: float, z: float, direction: float, progress: int) -> str:
        """Which rule decides at this pose: ``"final"`` (inside the last goal's region: face it,
        stop), ``"search"`` (goal out of view, nothing in the way), ``"servo"`` (goal in view,
        nothing in the way) or ``"planner"`` (something stands in the way)."""
        leg = min(progress, len(self.fields) - 1)
        field = self.fields[leg]
        if leg == len(self.fields) - 1 and field.surface(x, z) <= STOP_DISTANCE:
            return "final"
        if not self._clear_line(x, z, field):
            return "planner"
        return "search" if abs(bearing(x, z, direction, field.target)) > IN_VIEW else "servo"

    def act(self, x: float, z: float, direction: float, progress: int) -> int:
        """The action at pose (x, z, direction) with ``progress`` goals already visited."""
        return self.decide(x, z, direction, progress)[0]

    def decide(self, x: float, z: float, direction: float, progress: int) -> tuple[int, str]:
        """The action and the rule that chose it (``regime``), computed once."""
        leg = min(progress, len(self.fields) - 1)
        field = self.fields[leg]
        regime = self.regime(x, z, direction, progress)
        turn = bearing(x, z, direction, field.target)
        if regime == "final":
            return (STOP if abs(turn) <= FACING else LEFT if turn > 0 else RIGHT), regime
        if regime == "search":
            return SEARCH_TURN, regime
        if regime == "servo":
            ahead = (x, z) + FORWARD_STEP * forward_vector(direction)
            if abs(turn) > DEADBAND:
                return (LEFT if turn > 0 else RIGHT), regime
            if not blocked(self.episode, *ahead):
                return FORWARD, regime
        return self._step_towards(field, x, z, direction, final=leg == len(self.fields) - 1), regime

    def _clear_line(self, x: float, z: float, field: DistanceField) -> bool:
        """The straight path to the target is free for the agent's disc (up to its own disc)."""
        target = field.target
        length = math.hypot(target.x - x, target.z - z)
        stop = max(0.0, length - (AGENT_RADIUS + OBJECT_RADIUS))
        for k in range(1, 1 + int(stop / 0.1)):
            t = k * 0.1 / length
            if blocked(self.episode, x + t * (target.x - x), z + t * (target.z - z), passable=target):
                return False
        return True

    def _step_towards(self, field: DistanceField, x: float, z: float, direction: float, final: bool) -> int:
        region = STOP_DISTANCE if final else PASS_DISTANCE
        best: tuple[float, int, int] | None = None
        for k, nx, nz, heading in self._moves(x, z, direction):
            left = field.surface(nx, nz) - region
            to_go = abs(k) + max(0.0, left) / FORWARD_STEP + self._turns_after(field, nx, nz, heading, final, left)
            candidate = (to_go, abs(k), -k)  # ties: fewer turns, then left
            if math.isfinite(to_go) and (best is None or candidate < best):
                best = candidate
        if best is None or best[2] == 0:
            return FORWARD if best is not None else LEFT
        return LEFT if best[2] < 0 else RIGHT

    def _moves(self, x: float, z: float, direction: float) -> list[tuple[int, float, float, float]]:
        """(turns, x', z', heading) of every free pose one forward step after 0..12 turns either way."""
        out = []
        for k in range(-12, 13):
            heading = direction + math.radians(TURN_STEP * k)
            nx, nz = (x, z) + FORWARD_STEP * forward_vector(heading)
            if not blocked(self.episode, nx, nz):
                out.append((k, float(nx), float(nz), heading))
        return out

    def _turns_after(self, field: DistanceField, x: float, z: float, heading: float, final: bool, left: float) -> float:
        """Turns still needed at (x, z, heading): to face the last goal inside its region, else to
        point along the path (the forward step that most shortens it)."""
        if final and left <= 0:
            return abs(bearing(x, z, heading, field.target)) / math.radians(TURN_STEP)
        ahead = [(field.surface(nx, nz), abs(k)) for k, nx, nz, _ in self._moves(x, z, heading)]
        return float(min(ahead)[1]) if ahead else 12.0
