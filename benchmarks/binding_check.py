"""Can the `policy` architecture learn to bind the instruction to what it sees? A synthetic check.

    .venv/bin/python benchmarks/binding_check.py [--theta 20] [--batches 300] [--lr 5e-4]
        [--grounding-weight 0] [--mrope 8,12,12] [--seed 0]

Two squares of different colours on grey; the instruction names one ("go to the red box") and
the answer is the side it lies on (← or →). The other square is drawn at random, so an answer
that ignores the instruction scores 0.5. A fresh `policy`-size model with rope θ ``--theta``
(and ``--mrope``'s split of the rotary frequencies between time, height and width, if given) is
trained by the navsim training loop (no history frames, no mirroring) on ``--batches`` batches
of 16 and tested on 400 new frames; ``--grounding-weight`` adds training's grounding probe, whose
targets are the tokens showing the named square. The navsim policies need this binding to pick
the goal among distractors of its colour or kind.
"""

from __future__ import annotations

import argparse
import json
import random
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

from freqcache_hf.checkpoints import save_tiny_model
from freqcache_hf.navsim.expert import REGIMES
from freqcache_hf.navsim.task import LEFT, RIGHT
from freqcache_hf.navsim.training import Batches, Demonstrations, TrainSettings, answer_logits, goal_cells, train

RGB = {"red": (220, 30, 30), "blue": (30, 60, 220), "green": (30, 200, 40), "yellow": (230, 220, 30)}
SIZE, SQUARE = 168, 28


def draw_square(view: np.ndarray, rgb: tuple[int, int, int], x: int, rng: random.Random) -> None:
    y = rng.randrange(40, 120)
    view[y : y + SQUARE, x : x + SQUARE] = rgb


def frames(count: int, rng: random.Random) -> Demonstrations:
    """``count`` one-frame samples: the named square's side is the answer."""
    names = list(RGB)
    views, samples, cells = [], [], []
    for index in range(count):
        view = np.full((SIZE, SIZE, 3), 128, np.uint8)
        named, other = rng.sample(names, 2)
        columns = rng.sample(range(0, SIZE - SQUARE, 14), 2)
        while abs(columns[0] - columns[1]) < SQUARE:
            columns = rng.sample(range(0, SIZE - SQUARE, 14), 2)
        draw_square(view, RGB[other], columns[1], rng)
        without = view.copy()  # the view as it would be without the named square
        draw_square(view, RGB[named], columns[0], rng)
        cells.append(goal_cells(view, without))
        label = LEFT if columns[0] + SQUARE // 2 < SIZE // 2 else RIGHT
        views.append(view[None])
        samples.append((index, 0, 0, names.index(named), label, REGIMES.index("servo")))
    instructions = [f"go to the {colour} box" for colour in names]
    return Demonstrations(views, samples, instructions, np.stack(cells))


def mrope_section(parser: argparse.ArgumentParser, text: str, config: dict) -> list[int]:
    """``--mrope t,h,w`` as three counts of rotary frequencies, which must add up to half a head."""
    half_head = config["hidden_size"] // config["num_attention_heads"] // 2
    try:
        section = [int(n) for n in text.split(",")]
    except ValueError:
        section = []
    if len(section) != 3 or min(section) < 0 or sum(section) != half_head:
        parser.error(f"--mrope takes three counts t,h,w adding up to {half_head}, not {text!r}")
    return section


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--theta", type=float, default=20.0)
    parser.add_argument("--batches", type=int, default=300)
    parser.add_argument("--lr", type=float, default=5e-4)
    parser.add_argument("--grounding-weight", type=float, default=0.0)
    parser.add_argument("--seed", type=int, default=0, help="Seeds the frames, the weights and the batch order.")
    parser.add_argument("--mrope", default=None, help="mrope_section as t,h,w (the policy size's: 8,12,12)")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    train_set, test_set = frames(16 * args.batches, rng), frames(400, rng)
    with tempfile.TemporaryDirectory() as tmp:
        path = save_tiny_model(Path(tmp) / "model", size="policy", seed=args.seed)
        config = json.loads((path / "config.json").read_text())
        config["rope_theta"] = args.theta
        if args.mrope:
            config["rope_scaling"]["mrope_section"] = mrope_section(parser, args.mrope, config)
        (path / "config.json").write_text(json.dumps(config))
        processor = AutoProcessor.from_pretrained(path)
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(path)
    settings = TrainSettings(epochs=1, lr=args.lr, warmup=30, mirror=0.0, stop_weight=1.0, num_history=0,
                             seed=args.seed, grounding_weight=args.grounding_weight)  # fmt: skip
    begin = time.time()
    train(model, processor, train_set, settings, log=lambda message: print(message, flush=True))
    batches, correct = Batches(test_set, processor, settings), 0
    with torch.no_grad():
        for start in range(0, 400, 50):
            batch = batches.make(list(range(start, start + 50)))
            logits = answer_logits(model, batches.model_inputs(batch), batch["last"])
            correct += int((logits.argmax(-1) == batch["target"]).sum())
    print(f"rope θ {args.theta:g}: held-out accuracy {correct / 400:.3f} after {args.batches} batches "
          f"({time.time() - begin:.0f} s; ignoring the instruction gives 0.5)")  # fmt: skip


if __name__ == "__main__":
    main()
