"""The measurements behind the `default` preset (docs/default-preset.md), on the office walk.

    python benchmarks/calibrate_default.py

Consecutive steps are every 3rd frame (close to a VLN-CE agent's 25 cm / 15 degree steps) and
every frame; unrelated pairs are frames 60 and 150 apart, in other parts of the office.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from freqcache_hf.frequency import FrequencyConfig, analyze
from freqcache_hf.testing import OfficeWalk

CORRIDOR = [*range(20, 31), *range(185, 196)]
KITCHEN = [*range(155, 161), *range(358, 367)]


def quantiles(values: torch.Tensor | np.ndarray) -> str:
    x = np.asarray(values, dtype=np.float64)
    return "  ".join(
        f"{name} {np.percentile(x, q):.3f}"
        for name, q in [("min", 0), ("p10", 10), ("med", 50), ("p90", 90), ("max", 100)]
    )


def main() -> None:
    walk = OfficeWalk()
    frames = torch.stack([walk.frame(i) for i in range(len(walk))])
    n = len(walk)
    pairs = {
        "consecutive, step 3": torch.arange(0, n - 3, 3),
        "consecutive, step 1": torch.arange(0, n - 1),
        "unrelated, 60 apart": torch.arange(0, n - 60),
        "unrelated, 150 apart": torch.arange(0, n - 150),
    }
    offsets = {
        "consecutive, step 3": 3,
        "consecutive, step 1": 1,
        "unrelated, 60 apart": 60,
        "unrelated, 150 apart": 150,
    }
    default = FrequencyConfig.default()
    # Statistics before any flush decision: every threshold opened.
    open_config = default.replace(tau_mig=0.0, min_confidence=0.0, min_match_share=0.0)

    print("## Module I statistics per kind of pair (default conditioning unless noted)")
    plans = {}
    for name, idx in pairs.items():
        plans[name] = plan = analyze(frames[idx], frames[idx + offsets[name]], open_config)
        paper = analyze(frames[idx], frames[idx + offsets[name]], FrequencyConfig.paper())
        print(f"\n{name} ({len(idx)} pairs)")
        print(f"  Sim_freq (paper: raw, with DC) {quantiles(paper.sim_freq)}")
        print(f"  Sim_freq (default)             {quantiles(plan.sim_freq)}")
        print(f"  correlation peak               {quantiles(plan.confidence)}")
        print(
            f"  share of aligned tokens past the gate (change <= {default.token_change_max}) "
            f"{quantiles(plan.match_share)}"
        )

    print("\n## Share of pairs flushed, per rule")
    rules = {
        "paper: Sim_freq(raw) < 0.12": None,
        f"Sim_freq < {default.tau_mig}": lambda p: p.sim_freq < default.tau_mig,
        f"peak < {default.min_confidence}": lambda p: p.confidence < default.min_confidence,
        f"gate share < {default.min_match_share}": lambda p: p.match_share < default.min_match_share,
        "default (any of the three)": lambda p: (
            (p.sim_freq < default.tau_mig)
            | (p.confidence < default.min_confidence)
            | (p.match_share < default.min_match_share)
        ),
    }
    print(f"{'rule':34}" + "".join(f"{name:>24}" for name in pairs))
    for rule, test in rules.items():
        row = []
        for name, idx in pairs.items():
            if test is None:
                flushed = analyze(frames[idx], frames[idx + offsets[name]], FrequencyConfig.paper()).flushed
            else:
                flushed = test(plans[name])
            row.append(f"{flushed.float().mean().item():>24.2f}")
        print(f"{rule:34}" + "".join(row))

    print("\n## Gate threshold: share of aligned tokens past it (median over pairs)")
    step3, far = plans["consecutive, step 3"], plans["unrelated, 150 apart"]
    print(f"  change of aligned tokens, consecutive step 3: {quantiles(step3.token_change[step3.align_mask])}")
    for threshold in (0.04, 0.06, 0.08, 0.10, 0.12):

        def share(p, t=threshold):
            aligned = p.align_mask.flatten(1)
            return ((p.token_change.flatten(1) <= t) & aligned).sum(1) / aligned.sum(1).clamp_min(1)

        print(
            f"  <= {threshold:.2f}: consecutive step 3 {share(step3).median():.3f}"
            f"   unrelated {share(far).median():.3f}"
        )

    print("\n## Module III: entropy and alpha, plain corridor vs cluttered kitchen")
    for preset in ("paper", "default"):
        config = FrequencyConfig.preset(preset)
        for label, indices in (("corridor", CORRIDOR), ("kitchen", KITCHEN), ("whole walk", range(n))):
            f = frames[list(indices)]
            plan = analyze(f, f, config)
            analysed = (f.shape[-2] // config.spectrum_scale) * (f.shape[-1] // config.spectrum_scale)
            norm = plan.entropy / math.log(analysed)
            print(f"  {preset:8} {label:10} entropy(nats) {quantiles(plan.entropy)}")
            print(f"  {'':8} {'':10} entropy/log N {quantiles(norm)}")
            print(f"  {'':8} {'':10} alpha         {quantiles(plan.alpha)}")
    log_n = FrequencyConfig.default(entropy_norm="log_n")
    print(f"  log_n normalisation alone, whole walk: alpha {quantiles(analyze(frames, frames, log_n).alpha)}")

    print("\n## Reuse of the default preset, every 3rd frame")
    plan = analyze(frames[pairs["consecutive, step 3"]], frames[pairs["consecutive, step 3"] + 3])
    ratio = plan.n_reused.float() / plan.n_tokens
    print(f"  reused share {quantiles(ratio)}  mean {ratio.mean():.3f}; flushed {plan.flushed.float().mean():.2f}")
    paper_plan = analyze(
        frames[pairs["consecutive, step 3"]], frames[pairs["consecutive, step 3"] + 3], FrequencyConfig.paper()
    )
    ratio = paper_plan.n_reused.float() / paper_plan.n_tokens
    print(f"  paper preset: reused share {quantiles(ratio)}  mean {ratio.mean():.3f}")


if __name__ == "__main__":
    main()
