"""Paired statistics of ΔSR: the bootstrap behind its confidence interval and McNemar's exact test."""

from __future__ import annotations

import math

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


def mcnemar_exact_p(treated: list[float], control: list[float]) -> float:
    """McNemar's exact two-sided p of paired successes: under no difference, the episodes where
    only one arm succeeded split as a fair coin (binomial, p = 1/2); 1.0 when there are none."""
    if len(treated) != len(control):
        raise ValueError("McNemar's test needs the same episodes on both sides")
    gained = sum(1 for t, c in zip(treated, control, strict=True) if t and not c)
    lost = sum(1 for t, c in zip(treated, control, strict=True) if c and not t)
    discordant = gained + lost
    if discordant == 0:
        return 1.0
    tail = sum(math.comb(discordant, k) for k in range(min(gained, lost) + 1)) / 2**discordant
    return min(1.0, 2 * tail)
