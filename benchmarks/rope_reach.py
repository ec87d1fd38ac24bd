"""How far back the policy's language model learns to read, per RoPE theta (not a test).

    .venv/bin/python benchmarks/rope_reach.py [--steps 500] [--thetas 20,1000] [--reach 15,95-99,95-177]

System 2 on InternNav's prompt must read the goal's words far before its answer: the kind word
sits 15 M-RoPE positions before the answer on the ``goal`` prompt, 95-99 on InternNav's with
no history frame and 173-177 with eight (a policy serving 0 to 8 frames sees 95-177). This
trains the shipped policy's architecture from random weights (``policy`` size, its theta
replaced) on text alone, where M-RoPE is the plain 1-D rotation: a goal token among 24 is placed
``d`` positions before the last token, ``d`` drawn from the reach, every other token random
filler, and the last position must name the goal. Text positions are one per token here, as
M-RoPE counts them. Printed per (theta, reach): the goal's accuracy on 512 fresh sequences every
``--every`` steps (chance 1/24 = 0.042), and the first step reaching 0.9.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
from transformers import Qwen2_5_VLForConditionalGeneration

from freqcache_nav.checkpoint import save_untrained_policy

GOALS = torch.arange(300, 324)  # 24 goal ids, as the task has 6 colours x 4 kinds
FILLER = (400, 880)  # ids drawn as filler (no goal, no special token)


def policy_with_theta(theta: float, seed: int) -> torch.nn.Module:
    """The shipped policy's architecture with random weights and the given rope_theta."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = save_untrained_policy(Path(tmp) / "policy", seed=seed)
        config = json.loads((folder / "config.json").read_text())
        config["rope_theta"] = theta
        (folder / "config.json").write_text(json.dumps(config))
        return Qwen2_5_VLForConditionalGeneration.from_pretrained(folder)


def batch(size: int, reach: tuple[int, int], generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Sequences of reach[1] + 4 tokens with a goal ``d`` positions before the last one."""
    length = reach[1] + 4
    ids = torch.randint(*FILLER, (size, length), generator=generator)
    goal = GOALS[torch.randint(len(GOALS), (size,), generator=generator)]
    d = torch.randint(reach[0], reach[1] + 1, (size,), generator=generator)
    ids[torch.arange(size), length - 1 - d] = goal
    return ids, goal


def accuracy(model: torch.nn.Module, reach: tuple[int, int], generator: torch.Generator) -> float:
    model.eval()
    with torch.no_grad():
        ids, goal = batch(512, reach, generator)
        last = torch.cat([model(input_ids=part).logits[:, -1] for part in ids.split(64)])
    model.train()
    return (last.argmax(-1) == goal).float().mean().item()


def run(theta: float, reach: tuple[int, int], args: argparse.Namespace) -> list[tuple[int, float]]:
    torch.manual_seed(args.seed)
    model = policy_with_theta(theta, args.seed).train()
    optimiser = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=0.01)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda step: min(1.0, (step + 1) / 50))
    data, held_out = torch.Generator().manual_seed(args.seed), torch.Generator().manual_seed(10_000 + args.seed)
    curve = []
    for step in range(1, args.steps + 1):
        ids, goal = batch(args.batch_size, reach, data)
        loss = torch.nn.functional.cross_entropy(model(input_ids=ids).logits[:, -1], goal)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimiser.step()
        schedule.step()
        optimiser.zero_grad()
        if step % args.every == 0:
            curve.append((step, accuracy(model, reach, held_out)))
    return curve


def parse_reach(text: str) -> tuple[int, int]:
    low, _, high = text.partition("-")
    return int(low), int(high or low)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--every", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--thetas", default="20,1000")
    parser.add_argument("--reach", default="15,95-99,95-177", help="Comma-separated distances or ranges.")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for theta in (float(t) for t in args.thetas.split(",")):
        for reach in (parse_reach(r) for r in args.reach.split(",")):
            start = time.perf_counter()
            curve = run(theta, reach, args)
            first = next((step for step, acc in curve if acc >= 0.9), None)
            points = " ".join(f"{step}:{acc:.2f}" for step, acc in curve)
            print(
                f"theta {theta:g} reach {reach[0]}-{reach[1]}: {points}  first >= 0.9: {first}  "
                f"({time.perf_counter() - start:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
