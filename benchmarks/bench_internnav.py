"""Benchmark of InternNav's own System-2 loop (not a test): prompts built as InternNav builds them.

    python benchmarks/bench_internnav.py [--steps 30] [--stride 3] [--history 8] [--follow-up-every 3]

The `mini` random checkpoint on every `stride`-th frame of the office walk, resized to 384x384
(196 tokens a frame), with InternNav's prompt construction (`freqcache_hf.prompts.InternNavPrompts`:
random words before the current frame, the history sentence from step 1, up to 8 history frames
sampled with np.linspace). After every `follow-up-every`-th step the look-down turn is sent too:
that prompt, the answer, and a new turn with one more image (a frame from elsewhere in the walk
stands in for the downward view). Stock `generate` and FreqCache run side by side on the same
weights and prompts, one after the other, each step. Answers are 4 tokens long (a trained policy
answers in a few tokens; random weights would run on to max_new_tokens).

Prints per-step figures and, over steps 2.., the mean reuse of visual tokens, the median speed-up
against stock, token agreement with stock, and the same for the look-down turns.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
from pathlib import Path

import torch

import freqcache_hf  # noqa: F401
from freqcache_hf.models.qwen2_5_vl import make_controller
from freqcache_hf.prompts import InternNavPrompts
from freqcache_hf.testing import OfficeWalk
from freqcache_hf.testing.bench import benchmark_model
from freqcache_hf.timing import timed_call

INSTRUCTION = "Walk along the corridor, pass the sofa on your left and stop at the coffee machine in the kitchen."
GEN = {"max_new_tokens": 4, "min_new_tokens": 4, "do_sample": False}


def agreement(a: torch.Tensor, b: torch.Tensor, prompt_length: int) -> float:
    """Share of answer tokens equal position by position."""
    return float((a[0, prompt_length:] == b[0, prompt_length:]).float().mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--stride", type=int, default=3)
    parser.add_argument("--history", type=int, default=8)
    parser.add_argument("--follow-up-every", type=int, default=3)
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()

    device = torch.device(args.device)
    model_dir, processor, model = benchmark_model(args.model, device)
    freqcache = make_controller(model, "freqcache", None, model_dir)
    walk = OfficeWalk()
    frames = [walk.image(i * args.stride, size=(384, 384)) for i in range(args.steps)]
    prompts = InternNavPrompts(INSTRUCTION, num_history=args.history, seed=0)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, device {device}, "
          f"torch {torch.__version__}")  # fmt: skip

    steps, follow_ups = [], []

    def both(kind: str, step: int, messages: list[dict], images: list) -> str:
        """Stock, then FreqCache, on one prompt; records the row and returns FreqCache's answer."""
        text = processor.apply_chat_template(messages, add_generation_prompt=True)
        inputs = processor(text=[text], images=images, return_tensors="pt").to(device)
        stock, stock_ms = timed_call(lambda: model.generate(**inputs, **GEN), device)
        ours, ours_ms = timed_call(lambda: freqcache.generate(**inputs, **GEN), device)
        length = inputs["input_ids"].shape[1]
        record, agree = freqcache.last_step, agreement(stock, ours, length)
        (follow_ups if kind == "look-down" else steps).append((step, record, stock_ms, ours_ms, agree))
        print(f"{step:>4} {kind:>9} {len(record.images):>6} {record.n_reused:>6}/{record.n_tokens:<7} "
              f"{record.n_recomputed:>10} {stock_ms:>8.0f} {ours_ms:>8.0f} {stock_ms / ours_ms:>6.2f}x "
              f"{agree:>5.2f}")  # fmt: skip
        return processor.decode(ours[0, length:], skip_special_tokens=True)

    print(f"{'step':>4} {'turn':>9} {'images':>6} {'reused/visual':>14} {'recomputed':>10} {'none ms':>8} "
          f"{'ours ms':>8} {'speedup':>7} {'agree':>5}")  # fmt: skip
    for step, frame in enumerate(frames):
        answer = both("step", step, *prompts.step(frame))
        if args.follow_up_every and step % args.follow_up_every == args.follow_up_every - 1:
            view = walk.image((step * args.stride + 180) % len(walk), size=(384, 384))  # stands in for looking down
            both("look-down", step, *prompts.follow_up(answer, view))

    print(f"\n## summary: {args.steps} steps, every {args.stride}th frame at 384x384, up to {args.history} history "
          f"frames, {len(follow_ups)} look-down turns")  # fmt: skip
    for label, rows in (("steps 2..", [r for r in steps if r[0] >= 2]), ("look-down turns", follow_ups)):
        if not rows:
            continue
        reuse = statistics.mean(r[1].reuse_ratio for r in rows)
        speedup = statistics.median(r[2] / r[3] for r in rows)
        agree = statistics.mean(r[4] for r in rows)
        restarts = sum(r[1].full_recompute is not None for r in rows)
        print(f"{label:16}: mean reuse {reuse:.3f} of visual tokens, median speedup vs stock {speedup:.2f}x "
              f"(stock median {statistics.median(r[2] for r in rows):.0f} ms), token agreement {agree:.3f}, "
              f"restarts {restarts}")  # fmt: skip


if __name__ == "__main__":
    main()
