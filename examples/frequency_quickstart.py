"""Quick start for the frequency library: plan the reuse between two frames of the office walk.

    python examples/frequency_quickstart.py [PREV.jpg CUR.jpg]

Without arguments it takes two frames three apart from the office walk (data/hololens-office).
Prints the plan and the token grid: R reused, E edge (refreshed), . recomputed, - no source.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from freqcache_hf.bundled import DEMO_FRAMES
from freqcache_hf.frequency import FrequencyConfig, analyze


def load(path: str | Path, size: tuple[int, int] = (392, 392)) -> torch.Tensor:
    image = Image.open(path).convert("RGB").resize(size, Image.Resampling.BICUBIC)
    return torch.from_numpy(np.asarray(image, dtype=np.float32) / 255.0).permute(2, 0, 1)


def main() -> None:
    if len(sys.argv) == 3:
        prev, cur = load(sys.argv[1]), load(sys.argv[2])
    else:
        prev, cur = load(DEMO_FRAMES / "0030.jpg"), load(DEMO_FRAMES / "0033.jpg")  # two bundled frames
    for preset in ("default", "paper"):
        plan = analyze(prev, cur, FrequencyConfig.preset(preset))
        print(
            f"{preset}: flushed={bool(plan.flushed)} shift={plan.shift.tolist()} tokens "
            f"({plan.shift_px[0]:.1f}, {plan.shift_px[1]:.1f}) px, peak={plan.confidence:.3f}, "
            f"Sim_freq={plan.sim_freq:.3f}, entropy={plan.entropy:.2f}, alpha={plan.alpha:.3f}, "
            f"candidates={int(plan.n_candidates)}, reused={int(plan.n_reused)}/{plan.n_tokens}"
        )
        for i in range(plan.grid[0]):
            row = ""
            for j in range(plan.grid[1]):
                if plan.reuse_mask[i, j]:
                    row += "R"
                elif plan.edge_mask[i, j]:
                    row += "E"
                elif not plan.align_mask[i, j]:
                    row += "-"
                else:
                    row += "."
            print("   ", row)


if __name__ == "__main__":
    main()
