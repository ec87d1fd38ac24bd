"""Benchmark of real KV reuse (not a test): `none` vs `freqcache` on the office walk.

    python benchmarks/bench_engine.py [--steps 30] [--stride 3] [--model DIR] [--device cpu] [--set KEY=VALUE ...]

The `mini` random checkpoint (12 layers, hidden 512, GQA) answers an InternVLA-N1-style single-frame
navigation prompt on every `stride`-th frame at 392x392. Each step runs, interleaved on the same
inputs: the stock model (`none`), FreqCache in its own session, and FreqCache reset before every
step (a full prefill through the same engine, for the prefill baseline). Prints per-step figures and
a summary: median step-latency ratio, mean reuse, prefill FLOPs ratio, and the achieved speedup as a
share of the ideal one implied by the recomputed-token fraction, and the median milliseconds of
each stage of a FreqCache step. ``--set`` gives FreqCache a setting (``--set min_feature_cosine=0.97``;
values are read as JSON, else kept as text).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
from pathlib import Path

import torch
from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401  (installs cache_strategy)
from freqcache_cli.checks import RunError, parse_settings
from freqcache_hf.checkpoints import random_weight_settings, save_tiny_model
from freqcache_hf.testing import OfficeWalk
from freqcache_hf.timing import timed_call

# Shaped like InternVLA-N1's System-2 prompt (instruction, then the observation, then the question).
INSTRUCTION = (
    "You are an autonomous navigation assistant. Your task is to walk along the blue carpet of the "
    "corridor, pass the sofa on your left, go through the door into the kitchen and stop next to the "
    "coffee machine on the long counter."
)
QUESTION = (
    "This is your current observation. Where should you go next to stay on track? Answer with the next "
    "action, one of STOP, ↑, ←, →, ↓, or with the pixel coordinates of the next waypoint."
)


def build_prompt(processor, image):
    messages = [
        {
            "role": "user",
            "content": [{"type": "text", "text": INSTRUCTION}, {"type": "image"}, {"type": "text", "text": QUESTION}],
        }
    ]
    text = processor.apply_chat_template(messages, add_generation_prompt=True)
    return processor(text=[text], images=[image], return_tensors="pt")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--stride", type=int, default=3)
    parser.add_argument("--model", type=Path, default=None, help="checkpoint folder (default: a fresh `mini`)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--new-tokens", type=int, default=4)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a FreqCache setting")
    args = parser.parse_args()
    try:
        settings = parse_settings(args.set)
    except RunError as error:
        parser.error(str(error))

    device = torch.device(args.device)
    model_dir = args.model or save_tiny_model(Path(tempfile.mkdtemp()) / "mini", size="mini", seed=0)
    processor = AutoProcessor.from_pretrained(model_dir)
    stock = Qwen2_5_VLForConditionalGeneration.from_pretrained(model_dir).to(device).eval()
    fast = (
        Qwen2_5_VLForConditionalGeneration.from_pretrained(
            model_dir,
            cache_strategy="freqcache",
            freqcache_config=settings if args.model else random_weight_settings("freqcache", settings),
        )
        .to(device)
        .eval()
    )
    walk = OfficeWalk()
    gen = {"max_new_tokens": args.new_tokens, "min_new_tokens": args.new_tokens, "do_sample": False}
    frames = [walk.image(i * args.stride) for i in range(args.steps)]
    print(
        f"machine: {os.cpu_count()} CPU cores, device {device}"
        f"{' (' + torch.cuda.get_device_name() + ')' if device.type == 'cuda' else ''}, torch {torch.__version__}"
    )

    # Warm-up outside the measurement (kernels, caches, lazy initialisation).
    for image in frames[:2]:
        warm = build_prompt(processor, image).to(device)
        stock.generate(**warm, **gen)
        with fast.freqcache.session("warm-up"):
            fast.generate(**warm, **gen)

    rows = []
    print(
        f"{'step':>4} {'frame':>5} {'flush':>5} {'shift':>8} {'reused':>7} {'recomp':>6} {'none ms':>8} "
        f"{'fc ms':>8} {'ratio':>6} {'prefill full':>12} {'prefill fc':>10} {'analysis':>8}"
    )
    for step, image in enumerate(frames):
        inputs = build_prompt(processor, image).to(device)
        _, stock_ms = timed_call(lambda inputs=inputs: stock.generate(**inputs, **gen), device)
        with fast.freqcache.session("episode"):
            _, fast_ms = timed_call(lambda inputs=inputs: fast.generate(**inputs, **gen), device)
            record = fast.freqcache.last_step
        with fast.freqcache.session("full"):
            fast.freqcache.reset("full")
            fast.generate(**inputs, **gen)
            full = fast.freqcache.last_step
        row = {
            "step": step, "stock": stock_ms, "fast": fast_ms, "record": record, "full": full,
        }  # fmt: skip
        rows.append(row)
        print(
            f"{step:>4} {step * args.stride:>5} {'yes' if record.flushed else '':>5} {record.shift!s:>8} "
            f"{record.n_reused:>3}/{record.n_tokens:<3} {record.n_recomputed:>6} {stock_ms:>8.1f} {fast_ms:>8.1f} "
            f"{stock_ms / fast_ms:>6.2f} {full.latency_ms['prefill']:>12.1f} {record.latency_ms['prefill']:>10.1f} "
            f"{record.latency_ms['analysis']:>8.2f}"
        )

    # FLOPs of the same prefills, counted on a replay of the episode (the counter slows execution,
    # so it stays out of the timed runs; the replay makes the same plans).
    with fast.freqcache.counting_flops():
        for row, image in zip(rows, frames, strict=True):
            inputs = build_prompt(processor, image).to(device)
            with fast.freqcache.session("flops"):
                fast.generate(**inputs, **gen)
                reused = fast.freqcache.last_step.prefill_flops
            with fast.freqcache.session("flops-full"):
                fast.freqcache.reset("flops-full")
                fast.generate(**inputs, **gen)
                row["flops"] = (reused, fast.freqcache.last_step.prefill_flops)

    steady = rows[1:]  # step 0 is a full recompute by definition
    ratio = statistics.median(r["stock"] / r["fast"] for r in steady)
    reuse = statistics.mean(r["record"].reuse_ratio for r in steady)
    recompute_share = statistics.mean(r["record"].n_recomputed / r["full"].n_recomputed for r in steady)
    flops_ratio = statistics.mean(r["flops"][0] / r["flops"][1] for r in steady)
    prefill_speedup = statistics.median(r["full"].latency_ms["prefill"] / r["record"].latency_ms["prefill"]
                                        for r in steady)  # fmt: skip
    ideal_prefill = statistics.median(r["full"].n_recomputed / r["record"].n_recomputed for r in steady)
    # Whole step: the stock step with its prefill shrunk to the recomputed share, nothing else changed.
    ideal_step = statistics.median(
        r["stock"]
        / (r["stock"] - r["full"].latency_ms["prefill"] * (1 - r["record"].n_recomputed / r["full"].n_recomputed))
        for r in steady
    )
    analysis_share = statistics.median(r["record"].latency_ms["analysis"] / r["record"].latency_ms["total"]
                                       for r in steady)  # fmt: skip
    print("\n## summary (steps 1..N; step 0 is a full recompute)")
    print(f"prompt: {rows[0]['full'].n_prompt} tokens, {rows[0]['full'].n_tokens} visual")
    print(f"mean reuse of visual tokens:              {reuse:.3f}")
    print(f"recomputed share of prefill positions:    {recompute_share:.3f}")
    print(f"prefill FLOPs ratio (freqcache / full):   {flops_ratio:.3f}")
    print(
        f"median step-latency ratio none/freqcache: {ratio:.3f}  "
        f"(ideal {ideal_step:.3f}, share {ratio / ideal_step:.2f})"
    )
    print(
        f"median prefill speedup:                   {prefill_speedup:.3f}  (ideal {ideal_prefill:.3f}, "
        f"share {prefill_speedup / ideal_prefill:.2f})"
    )
    print(f"median analysis share of the step:        {analysis_share * 100:.2f} %")
    for label, key in (("median ms per stage:", "record"), ("  the full prefill's:", "full")):
        names = steady[0][key].latency_ms
        medians = {name: statistics.median(r[key].latency_ms[name] for r in steady) for name in names}
        print(f"{label:<24}" + "  ".join(f"{name} {ms:.2f}" for name, ms in medians.items()))


if __name__ == "__main__":
    main()
