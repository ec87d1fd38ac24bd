"""The frontier of the model-aware checks (issue 33): current-view reuse against System 2's answer
agreement and ΔSR, one curve per check, on closed-loop val episodes.

    .venv/bin/python benchmarks/frontier_checks.py [--episodes 15] [--processes 2] [--history 0]
        [--out benchmarks/out/frontier]

Every point is an arm of one ``freqcache eval`` run (the same episodes, the same policy, paired
against ``none``); the command it runs is printed first, so any point can be rerun alone. The
points open the frequency modules' budget (``alpha_min`` 0.5, ``alpha_max`` 0.9: on the task's
views the entropy budget otherwise sits at alpha_min, 2-3 of 36 tokens) and then let one gate
decide: the pixel gate alone (``token_change_max``), or with it loose (0.3) the embedding check
(``min_feature_cosine``), the first-layer deviation check (``kv_recompute_share``), the margin
check (``min_answer_margin``, ``now`` and one ``next``) or two together. Today's default is a
point of its own. Writes frontier.jsonl (eval's records) and frontier.png; prints the table and
the point the outcome rule picks: the highest current-view reuse whose ΔSR interval holds 0 and
whose agreement is at least 0.98.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

from PIL import Image, ImageDraw

from freqcache_hf.plotting import COLOURS, HEIGHT, MARGIN, WIDTH, Axes
from freqcache_hf.plotting import font as plot_font

OPEN = {"alpha_min": 0.5, "alpha_max": 0.9, "min_answer_margin": None}  # one gate at a time decides
LOOSE = {**OPEN, "token_change_max": 0.3}
FIRST = {"margin_tokens": 1}  # these points read the first answer token alone, as measured
CURVES: dict[str, dict[str, dict[str, Any]]] = {
    "default": {"default": {}},
    "pixel gate": {f"px{round(t * 100):02d}": {**OPEN, "token_change_max": t} for t in (0.08, 0.16, 0.3)},
    "embedding": {f"cos{round(c * 100)}": {**LOOSE, "min_feature_cosine": c} for c in (0.95, 0.97, 0.99)},
    "kv deviation": {f"kv{round(s * 100)}": {**LOOSE, "kv_recompute_share": s} for s in (0.25, 0.5)},
    "margin": {f"m{m}": {**LOOSE, **FIRST, "min_answer_margin": m} for m in (1, 2, 4)},
    "margin next": {"m2next": {**LOOSE, **FIRST, "min_answer_margin": 2, "margin_action": "next"}},
    "embedding+margin": {"cos97m1": {**LOOSE, **FIRST, "min_feature_cosine": 0.97, "min_answer_margin": 1},
                         "cos95m2": {**LOOSE, **FIRST, "min_feature_cosine": 0.95, "min_answer_margin": 2}},
}  # fmt: skip


def eval_command(args: argparse.Namespace, jsonl: Path) -> list[str]:
    """The one ``freqcache eval`` that runs every point as a labelled arm."""
    arms, sets = ["none"], []
    for points in CURVES.values():
        for label, settings in points.items():
            arms.append(f"{label}=freqcache")
            sets += [arg for key, value in settings.items() for arg in ("--set", f"{label}.{key}={value}")]
    freqcache = str(Path(sys.executable).with_name("freqcache"))
    command = [freqcache, "eval", "--split", "val", "--episodes", str(args.episodes), "--seed", str(args.seed),
               "--strategies", ",".join(arms), *sets, "--json", str(jsonl),
               "--processes", str(args.processes)]  # fmt: skip
    if args.history is not None:
        command += ["--history", str(args.history)]
    if args.model is not None:
        command += ["--model", str(args.model)]
    return command


def passes(s: dict[str, Any]) -> bool:
    low, high = s["delta_sr_ci"]
    return low <= 0.0 <= high and s["agreement"] >= 0.98


def figure(summaries: dict[str, dict[str, Any]], title: str) -> Image.Image:
    """Reuse of the current view on x, agreement on y, one curve per check."""
    font = plot_font(11)
    image = Image.new("RGB", (WIDTH, HEIGHT), "white")
    draw = ImageDraw.Draw(image)
    box = (MARGIN + 20, 48, WIDTH - 20, HEIGHT - MARGIN)
    low = min(0.85, *(s["agreement"] for s in summaries.values()))
    to_pixel = Axes(box, title, "current-view reuse", "answer agreement", (0.0, 1.0), (low, 1.0)).draw(draw)
    _, y98 = to_pixel(0.0, 0.98)
    draw.line([(box[0], y98), (box[2], y98)], fill=(170, 170, 170))
    for index, (curve, points) in enumerate(CURVES.items()):
        colour = COLOURS[index % len(COLOURS)]
        placed = {p: to_pixel(summaries[p]["current_reuse"], summaries[p]["agreement"]) for p in points}
        if len(placed) > 1:
            draw.line(sorted(placed.values()), fill=colour, width=2)
        for label, (x, y) in placed.items():
            draw.ellipse([x - 4, y - 4, x + 4, y + 4], fill=colour)
            draw.text((x + 5, y - 12), label, fill=colour, font=font)
        draw.text((box[0] + 6, box[3] - 14 - 12 * index), curve, fill=colour, font=font)
    return image


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=15)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--processes", type=int, default=1)
    parser.add_argument("--history", type=int, default=None, help="History frames (default: the policy's).")
    parser.add_argument("--model", type=Path, default=None, help="Policy checkpoint (default: the shipped one).")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out/frontier"))
    parser.add_argument("--table-only", action="store_true", help="Table and figure from OUT's frontier.jsonl.")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    jsonl = args.out / "frontier.jsonl"
    if not args.table_only:
        command = eval_command(args, jsonl)
        print(" ".join(command), flush=True)
        subprocess.run(command, check=True)
    summaries, history = {}, None
    for line in jsonl.read_text().splitlines():
        record = json.loads(line)
        if record["type"] == "summary":
            summaries[record["strategy"]] = record
        else:
            history = record["history"]
    print(f"\n{'curve':<17} {'point':<8} {'cur.':>6} {'reuse':>6} {'agree':>6} {'SR':>5} {'ΔSR [95% CI]':>22} "
          f"{'speed':>6} rule")  # fmt: skip
    none = summaries["none"]
    print(f"{'':<17} {'none':<8} {0:>6.3f} {0:>6.3f} {1:>6.3f} {none['sr']:>5.2f}")
    for curve, points in CURVES.items():
        for label in points:
            s = summaries[label]
            low, high = s["delta_sr_ci"]
            print(f"{curve:<17} {label:<8} {s['current_reuse']:>6.3f} {s['mean_reuse']:>6.3f} {s['agreement']:>6.3f} "
                  f"{s['sr']:>5.2f} {s['delta_sr']:>+6.2f} [{low:+.2f}, {high:+.2f}] {s['speedup']:>5.2f}x "
                  f"{'passes' if passes(s) else '-'}")  # fmt: skip
    points = [label for curve in CURVES.values() for label in curve]
    chosen = max((p for p in points if passes(summaries[p])), key=lambda p: summaries[p]["current_reuse"], default=None)
    settings = {label: point for curve in CURVES.values() for label, point in curve.items()}
    print(f"\nchosen by the rule: {chosen} {settings[chosen]}" if chosen else "\nno point passes")
    figure(summaries, f"val, {args.episodes} episodes, history {history}").save(args.out / "frontier.png")


if __name__ == "__main__":
    main()
