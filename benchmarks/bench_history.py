"""Benchmark of history-frame reuse (not a test): InternVLA-N1-style prompts with 8 history frames.

    python benchmarks/bench_history.py [--steps 30] [--stride 3] [--history 8] [--model DIR]

The `mini` random checkpoint on every `stride`-th frame of the office walk, resized to 384x384
(392x392 after the processor: 196 tokens a frame), history sampled as InternNav does. Three runs
per step on the same weights, interleaved: `none` (stock), FreqCache without moved images
(`reuse_history = False`: the exact prefix and the current frame only; vision features still
cached), and FreqCache with images' K/V moved from the last prompt. Prints per-step figures and
a summary.
"""

from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

import torch
from PIL import Image

import freqcache_hf  # noqa: F401
from freqcache_hf import Settings, make_controller
from freqcache_hf.checkpoints import random_weight_settings
from freqcache_hf.prompts import navigation_messages, sample_history
from freqcache_hf.testing import OfficeWalk
from freqcache_hf.testing.bench import benchmark_model
from freqcache_hf.timing import timed_call

INSTRUCTION = "Walk along the corridor, pass the sofa on your left and stop at the coffee machine in the kitchen."


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--stride", type=int, default=3)
    parser.add_argument("--history", type=int, default=8)
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()

    device = torch.device(args.device)
    model_dir, processor, model = benchmark_model(args.model, device)
    settings = random_weight_settings("freqcache", None) if args.model is None else None
    current_only = make_controller(model, Settings.parse("freqcache", settings), model_dir)
    current_only.reuse_history = False
    with_history = make_controller(model, Settings.parse("freqcache", settings), model_dir)
    walk = OfficeWalk()
    frames = [walk.image(i * args.stride, size=(384, 384)) for i in range(args.steps)]
    gen = {"max_new_tokens": 4, "min_new_tokens": 4, "do_sample": False}
    print(f"machine: {os.cpu_count()} CPU cores, device {device}, torch {torch.__version__}")

    rows = []
    print(f"{'step':>4} {'images':>6} {'visual':>6} {'none ms':>8} | {'not moved':>20} | {'with history':>20}")
    for step, image in enumerate(frames):
        history: list[Image.Image] = [frames[i] for i in sample_history(step, args.history)]
        text = processor.apply_chat_template(
            navigation_messages(INSTRUCTION, "internvla-n1", n_history=len(history)), add_generation_prompt=True
        )
        inputs = processor(text=[text], images=[*history, image], return_tensors="pt").to(device)
        _, stock_ms = timed_call(lambda inputs=inputs: model.generate(**inputs, **gen), device)
        _, current_ms = timed_call(lambda inputs=inputs: current_only.generate(**inputs, **gen), device)
        _, history_ms = timed_call(lambda inputs=inputs: with_history.generate(**inputs, **gen), device)
        a, b = current_only.last_step, with_history.last_step
        rows.append((stock_ms, current_ms, history_ms, a, b))
        print(f"{step:>4} {len(b.images):>6} {b.n_tokens:>6} {stock_ms:>8.0f} | "
              f"{a.n_reused:>5} reused {current_ms:>7.0f} ms | "
              f"{b.n_reused:>5} reused {history_ms:>7.0f} ms")  # fmt: skip

    steady = [row for row in rows if row[4].full_recompute is None]
    print(f"\n## summary over the {len(steady)} steps without a full recompute (of {len(rows)})")
    print(f"visual tokens per prompt (median): {statistics.median(r[4].n_tokens for r in steady):.0f}")
    for label, index, record in (("without moved images", 1, 3), ("with history K/V", 2, 4)):
        reuse = statistics.mean(r[record].reuse_ratio for r in steady)
        recomputed = statistics.mean(r[record].n_recomputed / (r[record].n_prompt - 1) for r in steady)
        speedup = statistics.median(r[0] / r[index] for r in steady)
        vision = statistics.median(r[record].latency_ms["vision"] for r in steady)
        print(f"{label:20}: mean reuse {reuse:.3f} of visual tokens, recomputed share {recomputed:.3f}, "
              f"median speedup vs none {speedup:.2f}x, vision {vision:.0f} ms")  # fmt: skip
    gain = statistics.median(r[1] / r[2] for r in steady)
    print(f"moved images vs not: median speedup {gain:.2f}x")


if __name__ == "__main__":
    main()
