"""Closed-loop episodes and their metrics (VLN-CE's: SR, SPL, NE, OS).

``run_episode`` drives any policy (a callable from the step's state to an action) in the
process's MiniWorld until it says STOP or ``max_steps`` actions are spent. ``score`` computes
the metrics from the poses alone, so they are tested on hand-built paths:

- progress: goal k counts as visited once a pose comes within ``SUCCESS_DISTANCE`` of its
  surface after goals 0..k-1 were;
- success: the policy stopped, every earlier goal was visited, and the stop is within
  ``SUCCESS_DISTANCE`` (path length) of the last goal's surface;
- NE: path length from the final pose to the last goal's surface;
- OS: some pose after the earlier goals were visited came within ``SUCCESS_DISTANCE`` of it;
- SPL: success x L* / max(L, L*), L* the shortest path through the goals' success regions.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from freqcache_nav.geodesic import DistanceField, shortest_path_length
from freqcache_nav.task import STOP, SUCCESS_DISTANCE, Episode

Pose = tuple[float, float, float]


@dataclass
class StepState:
    """What a policy may look at before its action: the views so far (the current one last);
    the pose and progress are for the expert only."""

    episode: Episode
    frames: list[np.ndarray]
    pose: Pose
    progress: int

    @property
    def step(self) -> int:
        return len(self.frames) - 1


@dataclass
class Trajectory:
    """One episode as it happened: the poses (start first), the actions and the views."""

    episode: Episode
    poses: list[Pose] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)

    @property
    def stopped(self) -> bool:
        return bool(self.actions) and self.actions[-1] == STOP


def goal_fields(episode: Episode) -> list[DistanceField]:
    return [DistanceField(episode, goal) for goal in episode.goal_objects]


def advance(fields: list[DistanceField], progress: int, pose: Pose) -> int:
    """Goals visited once the agent is at ``pose`` (at most ``len(fields) - 1``: the last goal is
    not visited but stopped at)."""
    while progress < len(fields) - 1 and fields[progress].surface(pose[0], pose[1]) <= SUCCESS_DISTANCE:
        progress += 1
    return progress


def track_progress(fields: list[DistanceField], poses: list[Pose]) -> list[int]:
    """Goals visited after each pose."""
    progress, out = 0, []
    for pose in poses:
        progress = advance(fields, progress, pose)
        out.append(progress)
    return out


def path_length(poses: list[Pose]) -> float:
    return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(poses)))


def score(episode: Episode, poses: list[Pose], stopped: bool, fields: list[DistanceField] | None = None) -> dict:
    """SR, SPL, NE and OS of one episode's poses (see the module docstring)."""
    fields = fields if fields is not None else goal_fields(episode)
    last = len(fields) - 1
    progress = track_progress(fields, poses)
    to_goal = [fields[last].surface(x, z) for x, z, _ in poses]
    ne = to_goal[-1]
    success = stopped and progress[-1] == last and ne <= SUCCESS_DISTANCE
    oracle = any(p == last and d <= SUCCESS_DISTANCE for p, d in zip(progress, to_goal, strict=True))
    shortest = shortest_path_length(episode, poses[0][:2], fields)
    length = path_length(poses)
    spl = shortest / max(length, shortest) if success and max(length, shortest) > 0 else float(success)
    return {"success": bool(success), "spl": float(spl), "ne": float(ne), "os": bool(oracle),
            "steps": len(poses) - 1, "path_length": length, "shortest": shortest}  # fmt: skip


def run_episode(
    world: object,
    episode: Episode,
    policy: Callable[[StepState], int],
    max_steps: int,
    fields: list[DistanceField] | None = None,
    on_step: Callable[[StepState, int], None] | None = None,
) -> Trajectory:
    """Run ``policy`` in ``world`` (a ``NavWorld``) from the episode's start until STOP or
    ``max_steps`` actions; ``on_step(state, action)`` sees every decision."""
    fields = fields if fields is not None else goal_fields(episode)
    trajectory = Trajectory(episode)
    trajectory.frames.append(world.reset(episode))
    trajectory.poses.append(world.pose)
    progress = advance(fields, 0, trajectory.poses[-1])
    for _ in range(max_steps):
        state = StepState(episode, trajectory.frames, trajectory.poses[-1], progress)
        action = policy(state)
        if on_step is not None:
            on_step(state, action)
        trajectory.actions.append(action)
        if action == STOP:
            break
        trajectory.frames.append(world.step(action))
        trajectory.poses.append(world.pose)
        progress = advance(fields, progress, trajectory.poses[-1])
    return trajectory
