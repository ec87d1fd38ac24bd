"""Benchmark of the frequency library (not a test): speed of `analyze` and shift accuracy.

    python benchmarks/bench_frequency.py [--repeats 200]

Prints, for CPU (and CUDA when present), the median time of `analyze` per frame pair at 392x392
and 448x448, one pair and a batch of 9; then the accuracy of the estimated horizontal shift
against the yaw-derived shift of the office walk's camera poses at steps of 1 and 3 frames.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np
import torch

from freqcache_hf.frequency import FrequencyConfig, analyze
from freqcache_hf.testing import OfficeWalk


def time_analyze(prev: torch.Tensor, cur: torch.Tensor, config: FrequencyConfig, repeats: int) -> float:
    """Median wall time of one `analyze` call, in ms (synchronising CUDA around each call)."""
    cuda = prev.is_cuda
    for _ in range(10):
        analyze(prev, cur, config)
    samples = []
    for _ in range(repeats):
        if cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        analyze(prev, cur, config)
        if cuda:
            torch.cuda.synchronize()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples) * 1e3


def speed(walk: OfficeWalk, repeats: int) -> None:
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    print(
        f"\n## analyze time per frame pair (median of {repeats}; torch {torch.__version__}, "
        f"{torch.get_num_threads()} CPU threads)"
    )
    print(f"{'device':8} {'preset':8} {'size':8} {'batch':>5} {'ms/call':>9} {'ms/pair':>9}")
    for device in devices:
        for preset in ("default", "paper"):
            config = FrequencyConfig.preset(preset)
            for size in (392, 448):
                frames = torch.stack([walk.frame(i, size=(size, size)) for i in range(0, 30, 3)]).to(device)
                for batch in (1, 9):
                    prev, cur = (frames[0], frames[1]) if batch == 1 else (frames[:-1], frames[1:])
                    ms = time_analyze(prev, cur, config, repeats if batch == 1 else max(20, repeats // 5))
                    print(f"{device:8} {preset:8} {size}x{size:<4} {batch:>5} {ms:>9.2f} {ms / batch:>9.2f}")


def accuracy(walk: OfficeWalk) -> None:
    frames = torch.stack([walk.frame(i) for i in range(len(walk))])
    print("\n## horizontal shift vs the pose-derived yaw shift (392x392 frames)")
    print(
        f"{'preset':8} {'step':>4} {'pairs':>5} {'corr':>6} {'median |err| px':>16} "
        f"{'within 14 px':>13} {'median |truth| px':>18}"
    )
    for preset in ("default", "paper"):
        config = FrequencyConfig.preset(preset)
        for step in (1, 3):
            idx = torch.arange(0, len(walk) - step, step)
            plan = analyze(frames[idx], frames[idx + step], config)
            estimate = plan.shift_px[:, 1].numpy()
            truth = np.array([walk.yaw_shift_px(i, i + step) for i in idx.tolist()])
            error = np.abs(estimate - truth)
            print(
                f"{preset:8} {step:>4} {len(idx):>5} {np.corrcoef(estimate, truth)[0, 1]:>6.2f} "
                f"{np.median(error):>16.1f} {np.mean(error < 14):>13.2f} {np.median(np.abs(truth)):>18.1f}"
            )


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo where there is one."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    print(
        f"machine: {cpu_name()}, {os.cpu_count()} cores; "
        f"cuda: {torch.cuda.get_device_name() if torch.cuda.is_available() else 'none'}"
    )
    walk = OfficeWalk()
    speed(walk, args.repeats)
    accuracy(walk)


if __name__ == "__main__":
    main()
