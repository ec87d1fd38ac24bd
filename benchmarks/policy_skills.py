"""What a navsim policy has learnt: its held-out accuracy per rule of the expert.

    .venv/bin/python benchmarks/policy_skills.py [--model DIR] [--episodes 30] [--split val]

The noisy expert (as in training: 20 % random motions) drives ``--episodes`` episodes of the
split; at every visited state the policy answers from the same inputs training gave it, and
the answer is compared with the expert's. States are grouped by the rule that decided the
expert's action (``Expert.regime``): ``search`` (goal out of view: turn left), ``servo`` (goal in
view: forward or turn towards it), ``final`` (in the goal's region: face it, stop) and
``planner`` (something in the way). A policy that only tells "goal in view" from "not" scores on
search and on the forwards of servo; one that knows where the goal is also gets servo's turns
and final's stops. Prints per rule: states, accuracy, and the (expert, policy) answer counts.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import torch

from freqcache_hf.cli.evaluate import EvalOptions, load
from freqcache_hf.navsim.expert import REGIMES
from freqcache_hf.navsim.task import ACTION_WORDS
from freqcache_hf.navsim.training import Batches, TrainSettings, answer_logits, collect


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, default=None, help="Policy checkpoint (default: the shipped one).")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--split", default="val", choices=["train", "val", "test"])
    args = parser.parse_args()

    loaded = load(EvalOptions(model=args.model, strategies=["none"]))
    demos = collect(TrainSettings(episodes=args.episodes, seed=1), log=lambda _: None, split=args.split)
    batches = Batches(demos, loaded.processor, TrainSettings(num_history=loaded.num_history))
    actions = sorted(batches.targets)
    allowed = torch.tensor([batches.targets[a] for a in actions])
    answers: list[int] = []
    with torch.no_grad():
        for start in range(0, len(demos.samples), 32):
            batch = batches.make(demos.samples[start : start + 32])
            logits = answer_logits(loaded.model, batches.model_inputs(batch), batch["last"])
            answers += [actions[int(k)] for k in logits[:, allowed].argmax(-1)]

    counts: dict[str, Counter] = {}
    for (_, _, _, expert, regime), policy in zip(demos.samples, answers, strict=True):
        counts.setdefault(REGIMES[regime], Counter())[(expert, policy)] += 1
    correct = sum(expert == policy for (_, _, _, expert, _), policy in zip(demos.samples, answers, strict=True))
    print(f"{len(answers)} states of {args.episodes} {args.split} episodes: accuracy {correct / len(answers):.3f}")
    for regime, pairs in sorted(counts.items()):
        total = sum(pairs.values())
        right = sum(n for (expert, policy), n in pairs.items() if expert == policy)
        cells = ", ".join(f"{ACTION_WORDS[e]}->{ACTION_WORDS[p]} {n}" for (e, p), n in sorted(pairs.items()))
        print(f"  {regime:<8} {total:>5} states  accuracy {right / total:.3f}   expert->policy: {cells}")


if __name__ == "__main__":
    main()
