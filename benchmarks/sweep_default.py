"""Choose the default preset by outcome: sweep the settings that control reuse on the val split.

    .venv/bin/python benchmarks/sweep_default.py [--episodes 30] [--out benchmarks/out/sweep]

Each point is a FreqCache setting of ``token_change_max`` (the token gate), ``alpha_max`` (the
budget's ceiling) and ``max_reuse_age``; every point drives the same val episodes as ``none``
with the shipped policy (``freqcache eval``'s machinery: SR, reuse, System 2's answer agreement, ΔSR with
its paired 95 % interval). Beside it, each point's flush rate on unrelated office frames (60 and
150 apart, docs/default-preset.md section 2) and on consecutive ones (every 3rd frame).

The rule (issue 11): the highest-reuse point whose ΔSR interval includes 0, whose answer
agreement is at least 0.98 and whose unrelated-frame flush rate stays within 0.02 of the current
default's. Writes sweep.jsonl (episode and summary records, one summary per point) and
sweep.png (reuse against SR and against agreement).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import torch
from PIL import Image, ImageDraw

from freqcache_cli.evaluate import EvalOptions
from freqcache_hf import Settings, make_controller
from freqcache_hf.frequency import FrequencyConfig, analyze
from freqcache_hf.plotting import COLOURS, HEIGHT, MARGIN, WIDTH, Axes
from freqcache_hf.plotting import font as plot_font
from freqcache_hf.testing import OfficeWalk, find_office_dir
from freqcache_nav.evaluate import Loaded, load, run_strategy_episode, summarise

# token_change_max, alpha_max and max_reuse_age as issue 11 named them; entropy_ref and alpha_min
# because on the task's 168 px MiniWorld views (flat walls, a checkered floor) the normalised
# entropy is 0.71-0.75, far above the office-calibrated 0.40, so the budget sits at alpha_min
# (2-3 of 36 tokens) whatever alpha_max or the gate say.
GRID: list[dict[str, Any]] = [
    {},  # the current default
    {"token_change_max": 0.16, "alpha_max": 0.9},
    {"entropy_ref": 0.75},
    {"entropy_ref": 0.75, "alpha_max": 0.9},
    {"entropy_ref": 0.75, "alpha_max": 0.9, "token_change_max": 0.16},
    {"entropy_ref": 0.75, "alpha_max": 0.9, "max_reuse_age": 2},
    {"alpha_min": 0.5, "alpha_max": 0.9},
]


def label(settings: dict[str, Any]) -> str:
    return ",".join(f"{k}={v}" for k, v in settings.items()) or "default"


def office_flush_rates(settings: dict[str, Any]) -> dict[str, float]:
    """Share of office frame pairs flushed: consecutive (3 apart) and unrelated (60, 150 apart)."""
    if find_office_dir() is None:
        return {}
    walk = OfficeWalk()
    frames = torch.stack([walk.frame(i) for i in range(len(walk))])
    config = FrequencyConfig.default(**{k: v for k, v in settings.items() if k != "max_reuse_age"})
    rates = {}
    for name, offset in (("consecutive_3", 3), ("unrelated_60", 60), ("unrelated_150", 150)):
        idx = torch.arange(0, len(walk) - offset, 3 if offset == 3 else 1)
        rates[name] = float(analyze(frames[idx], frames[idx + offset], config).flushed.float().mean())
    return rates


def choose(summaries: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The highest-reuse point that passes the rule (see the module docstring)."""
    default = next(s for s in summaries if s["strategy"] == "default")
    floor = default["flush"].get("unrelated_150", 0.0) - 0.02

    def passes(s: dict[str, Any]) -> bool:
        low, high = s["delta_sr_ci"]
        return low <= 0.0 <= high and s["agreement"] >= 0.98 and s["flush"].get("unrelated_150", 1.0) >= floor

    candidates = [s for s in summaries if s["strategy"] != "none" and passes(s)]
    return max(candidates, key=lambda s: s["mean_reuse"], default=None)


def figure(summaries: list[dict[str, Any]]) -> Image.Image:
    font = plot_font(11)
    image = Image.new("RGB", (2 * WIDTH, HEIGHT), "white")  # two panels, as the bench figure
    draw = ImageDraw.Draw(image)
    points = [s for s in summaries if s["strategy"] != "none"]
    for panel, (key, title) in enumerate((("sr", "SR against reuse (val)"), ("agreement", "answer agreement"))):
        box = (panel * WIDTH + MARGIN + 20, 48, (panel + 1) * WIDTH - 20, HEIGHT - MARGIN)
        low = min(0.9, min(s[key] for s in summaries)) if key == "agreement" else 0.0
        to_pixel = Axes(box, title, "mean reuse of visual tokens", key, (0.0, 1.0), (low, 1.0)).draw(draw)
        for index, s in enumerate(points):
            x, y = to_pixel(s["mean_reuse"], s[key])
            colour = COLOURS[index % len(COLOURS)]
            draw.ellipse([x - 4, y - 4, x + 4, y + 4], fill=colour)
            draw.text((x + 6, y - 6), str(index), fill=colour, font=font)
        if key == "agreement":  # the legend: point number -> settings
            for index, s in enumerate(points):
                at = (box[0] + 6, box[1] + 4 + 11 * index)
                draw.text(at, f"{index}: {s['strategy']}", fill=(60, 60, 60), font=font)
        if key == "sr":
            none = next(s for s in summaries if s["strategy"] == "none")
            _, y = to_pixel(0.0, none["sr"])
            draw.line([(box[0], y), (box[2], y)], fill=(160, 160, 160))
            draw.text((box[0] + 4, y - 12), f"none: {none['sr']:.2f}", fill=(100, 100, 100), font=font)
    return image


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--max-steps", type=int, default=120)
    parser.add_argument("--level", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out/sweep"))
    parser.add_argument("--model", type=Path, default=None, help="Policy checkpoint (default: the shipped one).")
    parser.add_argument("--points", type=int, default=len(GRID), help="Only the first N points of the grid.")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    options = EvalOptions(
        model=args.model, split="val", episodes=args.episodes, max_steps=args.max_steps, level=args.level
    )
    run = options.run()  # none alone: the grid's controllers share its model
    grid = GRID[: args.points]
    base = load(run)
    labels = [label(s) for s in grid]
    controllers = {
        lab: make_controller(base.model, Settings.parse("freqcache", s), options.model_dir)
        for lab, s in zip(labels, grid, strict=True)
    }
    loaded = Loaded(base.model, base.processor, controllers, base.system2)
    torch.set_num_threads(1)
    names = ["none", *labels]
    records = []
    with torch.no_grad():
        for index in range(options.seed, options.seed + options.episodes):
            for name in names:
                records.append(run_strategy_episode(loaded, name, index, run))
            print(f"episode {index} done", flush=True)
    summaries = summarise(records, names)
    for summary, settings in zip(summaries[1:], grid, strict=True):
        summary["settings"] = settings
        summary["flush"] = office_flush_rates(settings)
    summaries[0]["flush"] = {}
    with (args.out / "sweep.jsonl").open("w") as handle:
        for record in [*records, *summaries]:
            handle.write(json.dumps(record) + "\n")
    figure(summaries).save(args.out / "sweep.png")

    print(f"\n{'#':>2} {'point':<55} {'SR':>5} {'ΔSR [95% CI]':>22} {'reuse':>6} {'cur.':>6} {'agree':>6} {'speed':>5} "
          f"{'flush c3/u60/u150':>18}")  # fmt: skip
    for index, s in enumerate(summaries):
        low, high = s["delta_sr_ci"]
        flush = "/".join(f"{v:.2f}" for v in s["flush"].values()) or "-"
        print(f"{index - 1:>2} {s['strategy']:<55} {s['sr']:>5.2f} {s['delta_sr']:>+6.2f} [{low:+.2f}, {high:+.2f}] "
              f"{s['mean_reuse']:>6.3f} {s['current_reuse']:>6.3f}"
              f" {s['agreement']:>6.3f} {s['speedup']:>5.2f} {flush:>18}")  # fmt: skip
    chosen = choose(summaries)
    print(f"\nchosen by the rule: {chosen['strategy'] if chosen else 'none passes'}")


if __name__ == "__main__":
    main()
