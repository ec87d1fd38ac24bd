"""The navigation task, without a renderer: seeded episodes, the action set and the geometry.

An episode is one rectangular room with objects (box, ball or key, in MiniWorld's colours), an
instruction naming one goal object ("go to the red box") or two in turn ("go to the red box,
then the blue ball"), and the agent's start pose. Every object is unique by (colour, kind). The
``level`` decides the distractors:

- 0: the goal alone (a two-step episode's second goal is its only other object);
- 1: 3-5 objects, none of the distractors sharing the goal's colour or its kind;
- 2: 3-5 objects, among them a distractor of the goal's colour and one of its kind.

Everything here is pure numpy and deterministic in (split, index), so the layouts, the expert and
the metrics are tested without OpenGL; ``world.py`` renders the same episode in MiniWorld.

Coordinates are MiniWorld's floor plane: ``x`` and ``z`` in metres, heading ``dir`` in radians
with the forward vector ``(cos dir, -sin dir)`` in (x, z), so turning left adds to ``dir``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from freqcache_nav.errors import NavError

# VLN-CE's discrete actions (Habitat's ids).
STOP, FORWARD, LEFT, RIGHT = 0, 1, 2, 3
FORWARD_STEP = 0.25  # metres
TURN_STEP = 15.0  # degrees

AGENT_RADIUS = 0.4  # MiniWorld's agent
OBJECT_RADIUS = 0.45  # at least the radius MiniWorld gives a 0.6 m box, ball or key (0.42-0.43)
SUCCESS_DISTANCE = 1.0  # metres from the goal object's surface, as VLN-CE's 3 m is from a point

COLOURS = ("blue", "green", "grey", "purple", "red", "yellow")
KINDS = ("box", "ball", "key")

# Disjoint seed ranges: episode i of a split is seeded by SPLIT_SEEDS[split] + i.
SPLIT_SEEDS = {"train": 1_000_000, "val": 2_000_000, "test": 3_000_000}
SPLIT_SIZES = {"train": 1_000_000, "val": 1_000_000, "test": 1_000_000}
TWO_STEP_SHARE = 0.25
LEVELS = (0, 1, 2)


@dataclass(frozen=True)
class NavObject:
    """One object on the floor: its colour, its kind and where it stands."""

    colour: str
    kind: str
    x: float
    z: float

    @property
    def name(self) -> str:
        return f"{self.colour} {self.kind}"


def colour_and_kind(name: str) -> tuple[str, str]:
    """The colour and the kind an object's ``name`` says (the inverse of ``NavObject.name``)."""
    colour, kind = name.split()
    return colour, kind


@dataclass(frozen=True)
class Episode:
    """A seeded episode: the room, its objects, the goals (indices into ``objects``, visited in
    order) and the agent's start pose."""

    split: str
    index: int
    seed: int
    width: float
    depth: float
    objects: tuple[NavObject, ...]
    goals: tuple[int, ...]
    start: tuple[float, float, float]  # x, z, dir
    level: int = 2

    @property
    def goal_names(self) -> list[str]:
        """The goals' names in the order they are to be visited."""
        return [self.objects[g].name for g in self.goals]

    @property
    def instruction(self) -> str:
        return "go to the " + ", then the ".join(self.goal_names)

    @property
    def goal_objects(self) -> list[NavObject]:
        return [self.objects[g] for g in self.goals]


def episode_seed(split: str, index: int) -> int:
    """The seed of episode ``index`` of ``split``; the splits' ranges never overlap."""
    if split not in SPLIT_SEEDS:
        raise NavError(f"unknown split {split!r}; choose one of: {', '.join(SPLIT_SEEDS)}")
    if not 0 <= index < SPLIT_SIZES[split]:
        raise NavError(f"episode index {index} is outside split {split!r} (0 .. {SPLIT_SIZES[split] - 1})")
    return SPLIT_SEEDS[split] + index


def make_episode(split: str, index: int, level: int = 2) -> Episode:
    """Episode ``index`` of ``split`` at ``level`` (see the module docstring): the same arguments
    always give the same episode."""
    if level not in LEVELS:
        raise NavError(f"unknown level {level!r}; choose one of: {', '.join(map(str, LEVELS))}")
    seed = episode_seed(split, index)
    rng = np.random.default_rng(seed)
    width, depth = (float(v) for v in rng.uniform(5.0, 8.0, size=2))
    goal_colour, goal_kind = str(rng.choice(COLOURS)), str(rng.choice(KINDS))
    names = _object_names(rng, goal_colour, goal_kind, int(rng.integers(3, 6)), level)
    positions = _place_objects(rng, width, depth, len(names))
    objects = tuple(NavObject(c, k, x, z) for (c, k), (x, z) in zip(names, positions, strict=True))
    goals: tuple[int, ...] = (0,)
    if rng.random() < TWO_STEP_SHARE:
        goals = (0, int(rng.integers(1, len(objects))))
    if level == 0:  # the goals alone
        objects, goals = tuple(objects[g] for g in goals), tuple(range(len(goals)))
    start = _place_agent(rng, width, depth, objects, objects[0])
    return Episode(split, index, seed, width, depth, objects, goals, start, level)


def _object_names(rng: np.random.Generator, colour: str, kind: str, count: int, level: int) -> list[tuple[str, str]]:
    """The goal first, then (level 2) a distractor of the goal's colour, one of its kind, and
    random others, or (levels 0 and 1) others sharing neither; no (colour, kind) twice, so every
    instruction names exactly one object. Level 0 keeps only the goals of these (``make_episode``)."""
    if level == 2:
        other_kinds = [k for k in KINDS if k != kind]
        other_colours = [c for c in COLOURS if c != colour]
        names = [(colour, kind), (colour, str(rng.choice(other_kinds))), (str(rng.choice(other_colours)), kind)]
    else:
        names = [(colour, kind)]
    while len(names) < count:
        name = (str(rng.choice(COLOURS)), str(rng.choice(KINDS)))
        shares = name[0] == colour or name[1] == kind
        if name not in names and (level == 2 or not shares):
            names.append(name)
    return names[:count]


def _place_objects(rng: np.random.Generator, width: float, depth: float, count: int) -> list[tuple[float, float]]:
    """Object centres at least 0.7 m from the walls and 1.6 m apart (the agent fits between)."""
    margin, spacing = 0.7, 1.6
    while True:
        xs = rng.uniform(margin, width - margin, size=count)
        zs = rng.uniform(margin, depth - margin, size=count)
        points = np.stack([xs, zs], axis=1)
        gaps = np.linalg.norm(points[:, None] - points[None], axis=2) + np.eye(count) * 1e9
        if gaps.min() >= spacing:
            return [(float(x), float(z)) for x, z in points]


def _place_agent(
    rng: np.random.Generator, width: float, depth: float, objects: tuple[NavObject, ...], goal: NavObject
) -> tuple[float, float, float]:
    """A start pose clear of walls and objects and at least 2 m (straight line) from the goal's
    surface, facing a random way."""
    clearance = AGENT_RADIUS + OBJECT_RADIUS + 0.3
    while True:
        x = float(rng.uniform(AGENT_RADIUS + 0.2, width - AGENT_RADIUS - 0.2))
        z = float(rng.uniform(AGENT_RADIUS + 0.2, depth - AGENT_RADIUS - 0.2))
        if any(math.hypot(x - o.x, z - o.z) < clearance for o in objects):
            continue
        if math.hypot(x - goal.x, z - goal.z) - OBJECT_RADIUS < 2.0:
            continue
        return x, z, float(rng.uniform(-math.pi, math.pi))


# --- motion -------------------------------------------------------------------------------------


def forward_vector(direction: float) -> np.ndarray:
    """MiniWorld's forward vector in (x, z) for heading ``direction``."""
    return np.array([math.cos(direction), -math.sin(direction)])


def blocked(episode: Episode, x: float, z: float, passable: NavObject | None = None) -> bool:
    """Whether the agent's disc at (x, z) overlaps a wall or an object other than ``passable``
    (MiniWorld's test for a rectangular room: its wall segments are the room's sides)."""
    if not (AGENT_RADIUS <= x <= episode.width - AGENT_RADIUS and AGENT_RADIUS <= z <= episode.depth - AGENT_RADIUS):
        return True
    return any(
        math.hypot(x - o.x, z - o.z) < AGENT_RADIUS + OBJECT_RADIUS for o in episode.objects if o is not passable
    )


def bearing(x: float, z: float, direction: float, target: NavObject) -> float:
    """The angle in radians from the heading to the target, in (-pi, pi], positive to the left."""
    to_target = math.atan2(-(target.z - z), target.x - x)
    return (to_target - direction + math.pi) % (2 * math.pi) - math.pi
