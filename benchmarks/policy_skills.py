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

Then the same views of the single-goal episodes under an instruction naming another object of
the room (the distractor of the goal's colour), with the expert's answer for that object: how
often the expert's answer changes with the name, how often the policy's does, and the policy's
accuracy there. A policy that ignores the instruction changes its answer almost never.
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
    demos = collect(TrainSettings(episodes=args.episodes, seed=1, other_goals=1), log=lambda _: None, split=args.split)
    batches = Batches(demos, loaded.processor, TrainSettings(num_history=loaded.driver.num_history))
    actions = sorted(batches.targets)
    allowed = torch.tensor([batches.targets[a] for a in actions])
    answers: list[int] = []
    with torch.no_grad():
        for start in range(0, len(demos.samples), 32):
            batch = batches.make(list(range(start, min(start + 32, len(demos.samples)))))
            logits = answer_logits(loaded.model, batches.model_inputs(batch), batch["last"])
            answers += [actions[int(k)] for k in logits[:, allowed].argmax(-1)]

    own_instruction: dict[int, int] = {}
    for episode, _, _, instruction, _, _ in demos.samples:  # an episode's own instruction comes first
        own_instruction.setdefault(episode, instruction)
    answered = list(zip(demos.samples, answers, strict=True))
    own = {s[:3]: (s[4], a) for s, a in answered if s[3] == own_instruction[s[0]]}  # (expert, policy)
    counts: dict[str, Counter] = {}
    for s, a in answered:
        if s[3] == own_instruction[s[0]]:
            counts.setdefault(REGIMES[s[5]], Counter())[(s[4], a)] += 1
    correct = sum(expert == policy for expert, policy in own.values())
    print(f"{len(own)} states of {args.episodes} {args.split} episodes: accuracy {correct / len(own):.3f}")
    for regime, pairs in sorted(counts.items()):
        total = sum(pairs.values())
        right = sum(n for (expert, policy), n in pairs.items() if expert == policy)
        cells = ", ".join(f"{ACTION_WORDS[e]}->{ACTION_WORDS[p]} {n}" for (e, p), n in sorted(pairs.items()))
        print(f"  {regime:<8} {total:>5} states  accuracy {right / total:.3f}   expert->policy: {cells}")

    renamed = [(own[s[:3]], (s[4], a)) for s, a in answered if s[3] != own_instruction[s[0]]]
    expert_changes = sum(a[0] != b[0] for a, b in renamed) / len(renamed)
    policy_changes = sum(a[1] != b[1] for a, b in renamed) / len(renamed)
    accuracy = sum(b[0] == b[1] for _, b in renamed) / len(renamed)
    print(f"another object named, {len(renamed)} states of the single-goal episodes: the expert's answer changes "
          f"at {expert_changes:.3f}, the policy's at {policy_changes:.3f}; accuracy {accuracy:.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
