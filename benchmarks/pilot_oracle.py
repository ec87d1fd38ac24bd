"""System 1 driven by the true sightings: the upper bound of any System 2, per level.

    .venv/bin/python benchmarks/pilot_oracle.py [--split val] [--episodes 20] [--levels 0 1 2]
        [--deadband 1.0 --close-row 5 --approach 2]

At each step the goal map is the tokens that change when MiniWorld renders the view without the
goal (training's labels), its sighting goes to ``Pilot``. Prints SR, SPL and OS per level, single
goal and two-step apart. Needs MiniWorld; no model.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics

from freqcache_nav.pilot import Pilot, PilotSettings
from freqcache_nav.rollout import goal_fields, run_episode, score
from freqcache_nav.sighting import Answer, sighting_from_map
from freqcache_nav.task import make_episode
from freqcache_nav.training import goal_cells
from freqcache_nav.world import TOKEN_GRID, world


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--split", default="val")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--first", type=int, default=0)
    parser.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--max-steps", type=int, default=120)
    for item in dataclasses.fields(PilotSettings):
        parser.add_argument(f"--{item.name.replace('_', '-')}", type=type(item.default), default=item.default)
    args = parser.parse_args()
    settings = PilotSettings(**{f.name: getattr(args, f.name) for f in dataclasses.fields(PilotSettings)})
    env, grid = world(), TOKEN_GRID
    for level in args.levels:
        rows = []
        for index in range(args.first, args.first + args.episodes):
            episode = make_episode(args.split, index, level)
            pilot = Pilot(episode.goal_names, grid, settings)

            def policy(state, episode=episode, pilot=pilot) -> int:
                goal = episode.goals[pilot.leg]
                cells = goal_cells(state.frames[-1], env.view_without(goal, state.pose[2]))
                return pilot.act(Answer.certain(sighting_from_map(cells)), state.frames[-1])

            fields = goal_fields(episode)
            trajectory = run_episode(env, episode, policy, args.max_steps, fields)
            rows.append((len(episode.goals) > 1, score(episode, trajectory.poses, trajectory.stopped, fields)))
        singles = [m for two, m in rows if not two]
        doubles = [m for two, m in rows if two]
        for name, chosen in (("single", singles), ("two-step", doubles)):
            if chosen:
                print(f"level {level} {name:8s} {summary(chosen)}", flush=True)


def summary(metrics: list[dict]) -> str:
    def mean(key: str) -> float:
        return statistics.mean(float(m[key]) for m in metrics)

    return f"n={len(metrics):3d} SR {mean('success'):.2f} SPL {mean('spl'):.2f} OS {mean('os'):.2f} NE {mean('ne'):.2f}"


if __name__ == "__main__":
    main()
