"""How far each cache arm moves System 2's answer from stock's on the same prompts (not a test).

    .venv/bin/python benchmarks/open_loop_error.py [--episodes 0,1] [--arms JSON]

The prompts are recorded along full compute's val trajectories (level 2, the shipped policy,
its prompt and history count); every arm then answers the same prompts in order, as one session
per episode, so no arm's own answers steer what it sees. Printed per arm: the share of answers
equal to stock's (the changed ones split into a cell against ``none``, the
neighbouring cell, a cell further off), the mean absolute change of the first answer token's log-odds ("a cell"
against ``none``), the mean reuse and the share of steps the margin check computed again
(``fired``). ``--arms`` maps a label to settings of the ``freqcache``
strategy and the KV engine (``{"hb0": {"fixed_alpha": 0, "max_depth": null, "blend_share": 0}}``).
"""

from __future__ import annotations

import argparse
import json

import torch

from freqcache_hf.selection.checks import LOW_MARGIN
from freqcache_nav.bundled import DEFAULT_POLICY
from freqcache_nav.evaluate import EvalRun, load
from freqcache_nav.pilot import Pilot, PilotSettings
from freqcache_nav.policy import policy_prompt
from freqcache_nav.rollout import goal_fields, run_episode
from freqcache_nav.task import make_episode
from freqcache_nav.world import TOKEN_GRID, world

ARMS = {
    "default": {},
    "no margin check": {"min_answer_margin": None},
    "bound 8, no check": {"max_depth": 8, "min_answer_margin": None},  # the default before section 12
    "blend 0, no check": {"blend_share": 0.0, "min_answer_margin": None},
    "blend 1": {"blend_share": 1.0},
}


KINDS = ("none", "next", "far")  # a changed answer: cell against none, the neighbouring cell, further off


def change_kind(got, stock) -> str:
    if got is None or stock is None:
        return "none"
    return "next" if max(abs(got[0] - stock[0]), abs(got[1] - stock[1])) == 1 else "far"


def stock_prompts(loaded, index: int) -> list:
    """(inputs, stock's answer) at every decision of full compute's val episode ``index``."""
    episode = make_episode("val", index, 2)
    pilot = Pilot(episode.goal_names, TOKEN_GRID, PilotSettings())
    loaded.system2.reset(episode.seed)
    prompts = []

    def policy(state):
        inputs = loaded.system2.inputs(state.frames, pilot.goal_name)
        reading = loaded.system2.answer(loaded.model.generate, inputs)
        prompts.append((inputs, reading))
        return pilot.act(reading, state.frames[-1])

    run_episode(world(), episode, policy, 120, goal_fields(episode))
    return prompts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", default="0,1", help="val episode indices, comma-separated")
    parser.add_argument("--arms", default=None, help="JSON: label -> settings (default: the arms above)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    arms = json.loads(args.arms) if args.arms else ARMS
    prompt, history = policy_prompt(DEFAULT_POLICY)
    run = EvalRun(DEFAULT_POLICY, {"none": ("none", {}), **{name: ("freqcache", s) for name, s in arms.items()}},
                  split="val", prompt=prompt, history=history)  # fmt: skip
    loaded = load(run)
    zero = {"steps": 0, "agree": 0, "change": 0.0, "reuse": 0.0, "fired": 0, **dict.fromkeys(KINDS, 0)}
    totals = {name: dict(zero) for name in arms}
    for index in (int(i) for i in args.episodes.split(",")):
        prompts = stock_prompts(loaded, index)
        for name, controller in loaded.controllers.items():
            controller.reset()
            for inputs, stock in prompts:
                got = loaded.system2.answer(controller.generate, inputs)
                total = totals[name]
                total["steps"] += 1
                total["agree"] += got.sighting == stock.sighting
                if got.sighting != stock.sighting:
                    total[change_kind(got.sighting, stock.sighting)] += 1
                total["change"] += abs(got.log_odds - stock.log_odds)
                total["reuse"] += controller.last_step.reuse_ratio
                total["fired"] += LOW_MARGIN in controller.last_step.recomputed
    print(f"val episodes {args.episodes}, history {history}")
    print(f"{'arm':<20} {'steps':>5} {'agree':>6} {'none':>5} {'next':>5} {'far':>5} {'|Δ log-odds|':>13} "
          f"{'reuse':>6} {'fired':>7}")  # fmt: skip
    for name, total in totals.items():
        n = total["steps"]
        kinds = " ".join(f"{total[kind]:>5}" for kind in KINDS)
        print(f"{name:<20} {n:>5} {total['agree'] / n:>6.3f} {kinds} {total['change'] / n:>13.4f} "
              f"{total['reuse'] / n:>6.3f} {total['fired'] / n:>7.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
