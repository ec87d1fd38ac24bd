"""Memory over a long episode (not a test): the frame store stays within its budget.

    python benchmarks/bench_store.py [--steps 500] [--store-mb 64] [--history 8] [--every 50]

The `mini` random checkpoint under FreqCache on InternNav's prompts (8 history frames sampled
with np.linspace, random words before the current frame), frames of the office walk at 384x384
looped (every `stride`-th frame, round and round) for `steps` steps. Every `every` steps it prints
what the session's frame store holds (images, MB), the images of that step by source, the
process's resident memory now and at its peak. Once the store reaches its budget its bytes stay
at it (least recently used images evicted), and so does the process's memory.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import tempfile
import time
from pathlib import Path

import torch
from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401
from freqcache_hf.checkpoints import random_weight_settings, save_tiny_model
from freqcache_hf.prompts import InternNavPrompts
from freqcache_hf.testing import OfficeWalk

INSTRUCTION = "Walk along the corridor, pass the sofa on your left and stop at the coffee machine in the kitchen."
GEN = {"max_new_tokens": 4, "min_new_tokens": 4, "do_sample": False}


def rss_mb() -> tuple[float, float]:
    """Resident memory of this process now and at its peak, in MB."""
    with open("/proc/self/status") as status:
        now = next(int(line.split()[1]) for line in status if line.startswith("VmRSS:"))
    return now / 1024, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--store-mb", type=float, default=64.0)
    parser.add_argument("--history", type=int, default=8)
    parser.add_argument("--stride", type=int, default=3)
    parser.add_argument("--every", type=int, default=50)
    args = parser.parse_args()

    model_dir = save_tiny_model(Path(tempfile.mkdtemp()) / "mini", size="mini", seed=0)
    processor = AutoProcessor.from_pretrained(model_dir)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        model_dir, cache_strategy="freqcache", freqcache_config=random_weight_settings("freqcache", None)
    ).eval()
    budget = int(args.store_mb * 2**20)
    model.freqcache.configure(max_bytes=budget)
    walk = OfficeWalk()
    n_frames = len(walk) // args.stride
    # Loaded once: the prompt builder keeps every step's frame, as InternNav's loop does, and the
    # same objects come round again, so the frames themselves add no memory after the first lap.
    frames = [walk.image(i * args.stride, size=(384, 384)) for i in range(n_frames)]
    prompts = InternNavPrompts(INSTRUCTION, num_history=args.history, seed=0)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, torch "
          f"{torch.__version__}, {torch.get_num_threads()} torch threads; store budget {args.store_mb:.0f} MB, "
          f"{n_frames} frames looped")  # fmt: skip
    print(f"{'step':>5} {'store images':>12} {'store MB':>9} {'last prompt':>11} {'store':>6} {'recomputed':>10} "
          f"{'RSS MB':>7} {'peak RSS MB':>11} {'s/step':>7}")  # fmt: skip
    start = time.perf_counter()
    for step in range(args.steps):
        messages, images = prompts.step(frames[step % n_frames])
        text = processor.apply_chat_template(messages, add_generation_prompt=True)
        model.generate(**processor(text=[text], images=images, return_tensors="pt"), **GEN)
        record = model.freqcache.last_step
        if (step + 1) % args.every == 0 or step == 0:
            now, peak = rss_mb()
            sources = record.image_sources
            per_step = (time.perf_counter() - start) / (step + 1)
            print(f"{step:>5} {record.store_images:>12} {record.store_bytes / 2**20:>9.1f} "
                  f"{sources['last prompt']:>11} {sources['store']:>6} {sources['recomputed']:>10} {now:>7.0f} "
                  f"{peak:>11.0f} {per_step:>7.2f}")  # fmt: skip
            assert record.store_bytes <= budget


if __name__ == "__main__":
    main()
