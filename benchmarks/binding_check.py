"""Can the `policy` architecture learn to bind the instruction to what it sees? A synthetic check.

    .venv/bin/python benchmarks/binding_check.py [--theta 20] [--batches 300]

Two squares of different colours on grey; the instruction names one ("go to the red box") and
the answer is the side it lies on (← or →). The other square is drawn at random, so an answer
that ignores the instruction scores 0.5. A fresh `policy`-size model with rope θ ``--theta`` is
trained by the navsim training loop (no history frames, no mirroring) on ``--batches`` batches
of 16 and tested on 400 new frames. The navsim policies need this binding to pick the goal
among distractors of its colour or kind.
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

from freqcache_hf.navsim.expert import REGIMES
from freqcache_hf.navsim.task import LEFT, RIGHT
from freqcache_hf.navsim.training import Batches, Demonstrations, TrainSettings, answer_logits, train
from freqcache_hf.testing import save_tiny_model

RGB = {"red": (220, 30, 30), "blue": (30, 60, 220), "green": (30, 200, 40), "yellow": (230, 220, 30)}
SIZE, SQUARE = 168, 28


def frames(count: int, rng: random.Random) -> Demonstrations:
    """``count`` one-frame samples: the named square's side is the answer."""
    names = list(RGB)
    views, samples = [], []
    for index in range(count):
        view = np.full((SIZE, SIZE, 3), 128, np.uint8)
        named, other = rng.sample(names, 2)
        columns = rng.sample(range(0, SIZE - SQUARE, 14), 2)
        while abs(columns[0] - columns[1]) < SQUARE:
            columns = rng.sample(range(0, SIZE - SQUARE, 14), 2)
        for colour, x in zip((named, other), columns, strict=True):
            y = rng.randrange(40, 120)
            view[y : y + SQUARE, x : x + SQUARE] = RGB[colour]
        label = LEFT if columns[0] + SQUARE // 2 < SIZE // 2 else RIGHT
        views.append(view[None])
        samples.append((index, 0, 0, names.index(named), label, REGIMES.index("servo")))
    instructions = [f"go to the {colour} box" for colour in names]
    return Demonstrations(views, samples, instructions, np.zeros((count, 6, 6), bool))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--theta", type=float, default=20.0)
    parser.add_argument("--batches", type=int, default=300)
    args = parser.parse_args()
    rng = random.Random(0)
    train_set, test_set = frames(16 * args.batches, rng), frames(400, rng)
    with tempfile.TemporaryDirectory() as tmp:
        path = save_tiny_model(Path(tmp) / "model", size="policy", seed=0)
        config = json.loads((path / "config.json").read_text())
        config["rope_theta"] = args.theta
        (path / "config.json").write_text(json.dumps(config))
        processor = AutoProcessor.from_pretrained(path)
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(path)
    settings = TrainSettings(epochs=1, lr=5e-4, warmup=30, mirror=0.0, stop_weight=1.0, num_history=0)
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
