"""The paired bootstrap behind ΔSR's confidence interval."""

from __future__ import annotations

import numpy as np


def paired_bootstrap_ci(
    treated: list[float], control: list[float], samples: int = 10_000, level: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """Confidence interval of mean(treated - control) over paired episodes: resample the
    episodes (pairs kept together) ``samples`` times and take the central ``level`` share of
    the resampled means (percentile bootstrap)."""
    if len(treated) != len(control) or not treated:
        raise ValueError("the bootstrap needs the same, non-empty set of episodes on both sides")
    diff = np.asarray(treated, dtype=float) - np.asarray(control, dtype=float)
    rng = np.random.default_rng(seed)
    means = diff[rng.integers(0, len(diff), size=(samples, len(diff)))].mean(axis=1)
    tail = (1.0 - level) / 2
    return float(np.quantile(means, tail)), float(np.quantile(means, 1.0 - tail))
