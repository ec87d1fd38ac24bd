"""Where a policy goes wrong in closed loop: its action beside the expert's at every step.

    .venv/bin/python benchmarks/closed_loop_trace.py [--model DIR] [--split val] 0 1 4 17

Drives each named episode with the policy (full compute, as ``freqcache eval --strategies none``)
and prints its actions, marking every step where the expert would have acted otherwise as
``policy(rule:expert)``; then the (rule, expert, policy) counts over all the steps.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

from freqcache_hf.cli.evaluate import EvalOptions, load
from freqcache_hf.navsim.expert import Expert
from freqcache_hf.navsim.rollout import goal_fields, run_episode
from freqcache_hf.navsim.task import ACTION_WORDS, make_episode
from freqcache_hf.navsim.world import world


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("episodes", type=int, nargs="+")
    parser.add_argument("--model", type=Path, default=None, help="Policy checkpoint (default: the shipped one).")
    parser.add_argument("--split", default="val", choices=["train", "val", "test"])
    parser.add_argument("--max-steps", type=int, default=120)
    args = parser.parse_args()
    loaded = load(EvalOptions(model=args.model, strategies=["none"]))
    driver = loaded.driver
    counts: Counter = Counter()
    for index in args.episodes:
        episode = make_episode(args.split, index)
        fields = goal_fields(episode)
        expert, steps = Expert(episode, fields), []

        def traced(state, expert=expert, steps=steps) -> int:
            action = driver(state)
            wanted, rule = expert.decide(*state.pose, state.progress)
            counts[(rule, ACTION_WORDS[wanted], ACTION_WORDS[action])] += 1
            steps.append(ACTION_WORDS[action] + ("" if action == wanted else f"({rule}:{ACTION_WORDS[wanted]})"))
            return action

        run_episode(world(), episode, traced, args.max_steps, fields)
        print(f"{args.split} {index} ({episode.instruction}), {len(steps)} steps: {' '.join(steps)}")
    for (rule, wanted, action), count in counts.most_common():
        print(f"  {rule:8s} expert {wanted}  policy {action}  {count}")


if __name__ == "__main__":
    main()
