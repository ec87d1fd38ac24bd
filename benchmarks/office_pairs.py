"""Reuse of the current view on office frame pairs, per FreqCache setting (not a test).

    .venv/bin/python benchmarks/office_pairs.py [--pairs 12]

For frames 3 apart (a step of the walk) and 150 apart (another part of the office: nothing
should be reused), each pair runs as a fresh session of two steps on the `mini` random model at
392x392 with bench_engine's single-frame prompt; prints the mean share of the second frame's
tokens that reused K/V and how many pairs reused any. The arms: the default before issue 33, its
budget and gate opened without the embedding check, and the default now.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

import torch
from bench_engine import build_prompt
from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401  (installs cache_strategy)
from freqcache_hf.checkpoints import random_weight_settings, save_tiny_model
from freqcache_hf.testing import OfficeWalk

OPENED = {"alpha_min": 0.5, "alpha_max": 0.9, "token_change_max": 0.3, "min_feature_cosine": None}
ARMS = {
    "before issue 33": {"alpha_min": 0.08, "alpha_max": 0.5, "token_change_max": 0.08, "min_feature_cosine": None},
    "opened, no check": OPENED,
    "default": {},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", type=int, default=12)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model_dir = save_tiny_model(Path(tempfile.mkdtemp()) / "mini", size="mini", seed=0)
    processor = AutoProcessor.from_pretrained(model_dir)
    walk = OfficeWalk()
    for gap in (3, 150):
        step = max(1, (len(walk) - gap) // args.pairs)
        pairs = [(i, i + gap) for i in range(0, len(walk) - gap, step)][: args.pairs]
        for name, settings in ARMS.items():
            model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
                model_dir, cache_strategy="freqcache", freqcache_config=random_weight_settings("freqcache", settings)
            ).eval()
            shares = []
            for first, second in pairs:
                model.freqcache.reset()
                for index in (first, second):
                    model.generate(**build_prompt(processor, walk.image(index)), max_new_tokens=1, do_sample=False)
                current = model.freqcache.last_step.images[-1]
                shares.append(current.n_reused / current.n_tokens)
            print(f"{gap:>3} apart, {name:<17} mean reuse {statistics.mean(shares):.3f}, "
                  f"pairs with reuse {sum(s > 0 for s in shares)}/{len(shares)}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
