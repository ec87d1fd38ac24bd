"""Benchmark of InternNav's own System-2 loop (not a test): prompts built as InternNav builds them.

    python benchmarks/bench_internnav.py [--steps 30] [--stride 3] [--history 8] [--follow-up-every 3]

An InternVLA-N1-shaped `mini` random checkpoint (`freqcache_hf.testing.internvla`: Qwen2.5-VL
with InternNav's latent queries and `generate_latents`) on every `stride`-th frame of the office
walk, resized to 384x384 (196 tokens a frame), with InternNav's prompt construction
(`freqcache_hf.prompts.InternNavPrompts`: random words before the current frame, the history
sentence from step 1, up to 8 history frames sampled with np.linspace). After every
`follow-up-every`-th step the look-down turn is sent too (that prompt, the answer, and a new turn
with one more image; a frame from elsewhere in the walk stands in for the downward view), and its
answer is taken as a pixel goal: the latent pass (`generate_latents`) runs on its output.

Stock, FreqCache with the frame store and FreqCache without it (`max_bytes=0`: only images of
the last prompt are moved) run one after the other on each prompt, on the same weights. Answers
are 4 tokens long (a trained policy answers in a few tokens; random weights would run on to
max_new_tokens). Stock's stages are timed apart too: the vision tower over the prompt's images,
`generate` of one token (vision, prefill and the first token's logits; less vision: the prefill),
and the rest of the 4-token `generate` (the decode). `--max-depth N` bounds how approximate reused
K/V may get (`freqcache_hf.kv.depth`), in both FreqCache arms. The margin check is off: random
weights tie on nearly every answer token (`freqcache_hf.checkpoints.random_weight_settings`).

Prints per-step figures, then over steps 2.. and the look-down turns: mean reuse of visual
tokens, median speed-up against stock, token agreement with stock, images by source; the latent
pass against stock's; and the median cost of each stage.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import torch
from transformers import AutoProcessor

import freqcache_hf  # noqa: F401
from freqcache_hf import Settings, make_controller
from freqcache_hf.checkpoints import random_weight_settings
from freqcache_hf.models.backends import backend
from freqcache_hf.prompts import InternNavPrompts
from freqcache_hf.session import StepRecord
from freqcache_hf.testing import OfficeWalk
from freqcache_hf.testing.internvla import InternVLAN1Shaped, save_tiny_internvla
from freqcache_hf.timing import timed_call

INSTRUCTION = "Walk along the corridor, pass the sofa on your left and stop at the coffee machine in the kitchen."
GEN = {"max_new_tokens": 4, "min_new_tokens": 4, "do_sample": False}
STAGES = ("vision", "prefill", "decode")


@dataclass
class Row:
    """One prompt: FreqCache's records (store on, off), wall-clock ms, agreement with stock."""

    step: int
    on: StepRecord
    off: StepRecord
    ms: dict[str, float]
    agree: dict[str, float]
    stock_stages: dict[str, float] = field(default_factory=dict)


def agreement(a: torch.Tensor, b: torch.Tensor, prompt_length: int) -> float:
    """Share of answer tokens equal position by position."""
    return float((a[0, prompt_length:] == b[0, prompt_length:]).float().mean())


@torch.no_grad()
def stock_stages(model, inputs, total_ms: float, device: torch.device) -> dict[str, float]:
    """Stock's vision tower over the prompt's images, its prefill (``generate`` of one token,
    less vision) and its decode (the rest of the 4-token ``generate``), in ms."""
    _, vision = timed_call(lambda: backend().image_features(model, inputs["pixel_values"], inputs["image_grid_thw"]),
                           device)  # fmt: skip
    one_token = {**GEN, "max_new_tokens": 1, "min_new_tokens": 1}
    _, first = timed_call(lambda: model.generate(**inputs, **one_token), device)
    return {"vision": vision, "prefill": first - vision, "decode": total_ms - first}


def summarise(label: str, rows: list[Row]) -> None:
    if not rows:
        return
    print(f"\n{label} ({len(rows)} turns):")
    stock_ms = statistics.median(r.ms["stock"] for r in rows)
    for arm in ("on", "off"):
        records = [getattr(r, arm) for r in rows]
        reuse = statistics.mean(record.reuse_ratio for record in records)
        speedup = statistics.median(r.ms["stock"] / r.ms[arm] for r in rows)
        agree = statistics.mean(r.agree[arm] for r in rows)
        sources = {name: sum(record.image_sources[name] for record in records) for name in records[0].image_sources}
        restarts = sum(record.full_recompute is not None for record in records)
        print(f"  store {arm:3}: mean reuse {reuse:.3f} of visual tokens, median speed-up vs stock {speedup:.2f}x "
              f"(stock median {stock_ms:.0f} ms, ours {statistics.median(r.ms[arm] for r in rows):.0f} ms), "
              f"token agreement {agree:.3f}, restarts {restarts}, images by source {sources}")  # fmt: skip
    print(f"  median ms per stage   {'analysis':>9} {'vision':>8} {'prefill':>8} {'decode':>8} {'total':>8}")
    print(f"  stock                 {'-':>9} " + " ".join(f"{statistics.median(r.stock_stages[s] for r in rows):8.0f}"
                                                    for s in STAGES) + f" {stock_ms:8.0f}")  # fmt: skip
    for arm in ("on", "off"):
        medians = [statistics.median(getattr(r, arm).latency_ms[s] for r in rows) for s in ("analysis", *STAGES)]
        print(f"  freqcache, store {arm:3}  " + " ".join(f"{m:{9 if k == 0 else 8}.0f}" for k, m in enumerate(medians))
              + f" {statistics.median(r.ms[arm] for r in rows):8.0f}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--stride", type=int, default=3)
    parser.add_argument("--history", type=int, default=8)
    parser.add_argument("--follow-up-every", type=int, default=3)
    parser.add_argument("--n-query", type=int, default=4, help="latent queries (InternNav's default: 4)")
    parser.add_argument(
        "--max-depth",
        type=int,
        default=None,
        help="the depth bound (default: none, as the engine's)",
    )
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()

    device = torch.device(args.device)
    model_dir = save_tiny_internvla(Path(tempfile.mkdtemp()) / "mini", size="mini", n_query=args.n_query)
    processor = AutoProcessor.from_pretrained(model_dir)
    model = InternVLAN1Shaped.from_pretrained(model_dir).to(device).eval()
    settings = random_weight_settings("freqcache", None)  # random weights: the margin check off
    arms = {"on": make_controller(model, Settings.parse("freqcache", settings), model_dir),
            "off": make_controller(model, Settings.parse("freqcache", settings), model_dir)}  # fmt: skip
    arms["off"].configure(max_bytes=0, max_depth=args.max_depth)
    arms["on"].configure(max_depth=args.max_depth)
    walk = OfficeWalk()
    frames = [walk.image(i * args.stride, size=(384, 384)) for i in range(args.steps)]
    prompts = InternNavPrompts(INSTRUCTION, num_history=args.history, seed=0)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, device {device}, "
        f"torch {torch.__version__}, {torch.get_num_threads()} torch threads"
    )
    print(f"store depth bound: {args.max_depth}")

    steps: list[Row] = []
    follow_ups: list[Row] = []
    latents: list[tuple[float, float, float]] = []

    def run(kind: str, step: int, messages: list[dict], images: list) -> str:
        """Stock, then FreqCache with and without the store, on one prompt; returns the answer."""
        text = processor.apply_chat_template(messages, add_generation_prompt=True)
        inputs = processor(text=[text], images=images, return_tensors="pt").to(device)
        length = inputs["input_ids"].shape[1]
        stock, stock_ms = timed_call(lambda: model.generate(**inputs, **GEN), device)
        outputs, ms, agree = {}, {"stock": stock_ms}, {}
        for arm, controller in arms.items():
            outputs[arm], ms[arm] = timed_call(lambda c=controller: c.generate(**inputs, **GEN), device)
            agree[arm] = agreement(stock, outputs[arm], length)
        row = Row(step, arms["on"].last_step, arms["off"].last_step, ms, agree, stock_stages(model, inputs, stock_ms,
                                                                                              device))  # fmt: skip
        (follow_ups if kind == "look-down" else steps).append(row)
        print(f"{step:>4} {kind:>9} {len(images):>6} {row.on.n_reused:>6}/{row.on.n_tokens:<6} "
              f"{row.off.n_reused:>6} {stock_ms:>8.0f} {ms['on']:>8.0f} {ms['off']:>8.0f} "
              f"{stock_ms / ms['on']:>6.2f}x {agree['on']:>5.2f} {max(i.depth for i in row.on.images):>5}",
              end="")  # fmt: skip
        if kind == "look-down":  # the answer taken as a pixel goal: InternNav's latent pass
            ids, pixels, grid = outputs["on"], inputs["pixel_values"], inputs["image_grid_thw"]
            expected, stock_latent_ms = timed_call(lambda: model.generate_latents(ids, pixels, grid), device)
            got, ours_latent_ms = timed_call(lambda: arms["on"].generate_latents(ids, pixels, grid), device)
            difference = float((got - expected).abs().max() / expected.abs().max())
            latents.append((stock_latent_ms, ours_latent_ms, difference))
            print(f"   latent pass {stock_latent_ms:5.0f} -> {ours_latent_ms:4.0f} ms, |d| {difference:.3f}", end="")
        print()
        return processor.decode(outputs["on"][0, length:], skip_special_tokens=True)

    print(f"{'step':>4} {'turn':>9} {'images':>6} {'reused on':>13} {'off':>6} {'stock ms':>8} {'on ms':>8} "
          f"{'off ms':>8} {'speedup':>7} {'agree':>5} {'depth':>5}")  # fmt: skip
    for step, frame in enumerate(frames):
        answer = run("step", step, *prompts.step(frame))
        if args.follow_up_every and step % args.follow_up_every == args.follow_up_every - 1:
            view = walk.image((step * args.stride + 180) % len(walk), size=(384, 384))  # stands in for looking down
            run("look-down", step, *prompts.follow_up(answer, view))

    print(f"\n## summary: {args.steps} steps, every {args.stride}th frame at 384x384, up to {args.history} history "
          f"frames, {len(follow_ups)} look-down turns, each followed by a latent pass "
          f"({args.n_query} queries)")  # fmt: skip
    summarise("regular steps 2..", [r for r in steps if r.step >= 2])
    summarise("look-down turns", follow_ups)
    if latents:
        stock_ms, ours_ms = statistics.median(s for s, _, _ in latents), statistics.median(o for _, o, _ in latents)
        speedup = statistics.median(s / o for s, o, _ in latents)
        print(f"\nlatent pass ({len(latents)}): stock generate_latents median {stock_ms:.0f} ms, from the cache "
              f"{ours_ms:.1f} ms, median speed-up {speedup:.1f}x; largest |latent - stock's| / max|stock's| "
              f"{max(d for _, _, d in latents):.3f} (stock recomputes every token exactly; ours reads the "
              f"reused K/V the answer was decoded from)")  # fmt: skip


if __name__ == "__main__":
    main()
