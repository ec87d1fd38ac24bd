"""The bench figure, drawn with PIL (no plotting library needed): reuse against fidelity per
strategy, and latency per step."""

from __future__ import annotations

import math
from typing import Any

from PIL import Image, ImageDraw, ImageFont

COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]  # fmt: skip
WIDTH, HEIGHT, MARGIN = 640, 420, 60
KL_FLOOR = 1e-12  # where an exact match (KL 0) is drawn on the log axis


def _axes(draw: ImageDraw.ImageDraw, box: tuple[int, int, int, int], title: str, xlabel: str, ylabel: str,
          xrange: tuple[float, float], yrange: tuple[float, float], font: Any,
          ytick: Any = lambda v: f"{v:.3g}", xtick: Any = lambda v: f"{v:.2g}") -> Any:  # fmt: skip
    left, top, right, bottom = box
    draw.rectangle(box, outline=(0, 0, 0))
    draw.text((left, top - 18), title, fill=(0, 0, 0), font=font)
    draw.text(((left + right) // 2 - 40, bottom + 22), xlabel, fill=(0, 0, 0), font=font)
    draw.text((left - MARGIN + 4, top - 32), ylabel, fill=(0, 0, 0), font=font)
    for k in range(5):
        fx, fy = k / 4, k / 4
        x = left + fx * (right - left)
        y = bottom - fy * (bottom - top)
        draw.line([(x, bottom), (x, bottom + 4)], fill=(0, 0, 0))
        draw.text((x - 12, bottom + 6), xtick(xrange[0] + fx * (xrange[1] - xrange[0])), fill=(0, 0, 0), font=font)
        draw.line([(left - 4, y), (left, y)], fill=(0, 0, 0))
        draw.text((left - 52, y - 6), ytick(yrange[0] + fy * (yrange[1] - yrange[0])), fill=(0, 0, 0), font=font)

    def to_pixel(x: float, y: float) -> tuple[float, float]:
        span_x = (xrange[1] - xrange[0]) or 1.0
        span_y = (yrange[1] - yrange[0]) or 1.0
        return left + (x - xrange[0]) / span_x * (right - left), bottom - (y - yrange[0]) / span_y * (bottom - top)

    return to_pixel


def bench_figure(results: dict[str, Any], rows: list[dict[str, Any]]) -> Image.Image:
    """Left: mean reuse (x) against the mean KL divergence from full compute (y, log scale), one
    point per strategy. Right: step latency (ms) per step, one line per strategy."""
    font = ImageFont.load_default()
    image = Image.new("RGB", (2 * WIDTH, HEIGHT), "white")
    draw = ImageDraw.Draw(image)
    names = list(results["strategies"])
    colour = {name: COLOURS[i % len(COLOURS)] for i, name in enumerate(names)}

    summary = results["strategies"]
    log_kl = {name: math.log10(max(summary[name]["kl_mean"], KL_FLOOR)) for name in names}
    low, high = math.floor(min(log_kl.values())), math.ceil(max(log_kl.values()))
    to_pixel = _axes(draw, (MARGIN + 20, 48, WIDTH - 20, HEIGHT - MARGIN), "reuse vs fidelity (steps 1..N)",
                     "mean reuse of visual tokens", "KL to full compute (log)", (0.0, 1.0),
                     (float(low), float(max(high, low + 1))), font, ytick=lambda v: f"1e{v:.1f}")  # fmt: skip
    for index, name in enumerate(names):
        x, y = to_pixel(summary[name]["mean_reuse"], log_kl[name])
        draw.ellipse([x - 5, y - 5, x + 5, y + 5], fill=colour[name])
        draw.text((x + 7, y - 6 + 10 * (index % 2)), name, fill=colour[name], font=font)

    steps = sorted({row["step"] for row in rows})
    latencies = [row["latency_ms"] for row in rows]
    xrange = (float(steps[0]), float(max(steps[-1], 1)))
    to_pixel = _axes(draw, (WIDTH + MARGIN + 20, 48, 2 * WIDTH - 20, HEIGHT - MARGIN), "latency per step",
                     "step", "ms", xrange, (0.0, max(latencies) * 1.05), font)  # fmt: skip
    for index, name in enumerate(names):
        points = [to_pixel(row["step"], row["latency_ms"]) for row in rows if row["strategy"] == name]
        points.sort()
        if len(points) > 1:
            draw.line(points, fill=colour[name], width=2)
        draw.text((2 * WIDTH - 170, 48 + 14 * index), name, fill=colour[name], font=font)
    return image


def eval_figure(summaries: list[dict[str, Any]]) -> Image.Image:
    """``freqcache eval``: success rate per strategy (whiskers: none's SR + the 95 % interval of
    ΔSR) and mean reuse of visual tokens per strategy."""
    font = ImageFont.load_default()
    image = Image.new("RGB", (2 * WIDTH, HEIGHT), "white")
    draw = ImageDraw.Draw(image)
    reference = next(s["sr"] for s in summaries if s["strategy"] == "none")
    panels = (("success rate (whiskers: none + 95% CI of dSR)", "sr"), ("mean reuse of visual tokens", "mean_reuse"))
    for panel, (title, key) in enumerate(panels):
        box = (panel * WIDTH + MARGIN + 20, 48, (panel + 1) * WIDTH - 20, HEIGHT - MARGIN)
        to_pixel = _axes(draw, box, title, "", "", (0.0, float(len(summaries))), (0.0, 1.0), font, xtick=lambda v: "")
        for index, summary in enumerate(summaries):
            colour = COLOURS[index % len(COLOURS)]
            x0, y0 = to_pixel(index + 0.2, 0.0)
            x1, y1 = to_pixel(index + 0.8, summary[key])
            draw.rectangle([x0, y1, x1, y0], fill=colour)
            draw.text((x0, y0 + 30 + 10 * (index % 2)), summary["strategy"], fill=colour, font=font)
            draw.text((x0, y1 - 12), f"{summary[key]:.2f}", fill=(0, 0, 0), font=font)
            if key == "sr" and summary["strategy"] != "none":
                low, high = (min(1.0, max(0.0, reference + d)) for d in summary["delta_sr_ci"])
                xm = (x0 + x1) / 2
                draw.line([to_pixel(index + 0.5, low), to_pixel(index + 0.5, high)], fill=(0, 0, 0), width=2)
                for level in (low, high):
                    _, y = to_pixel(0, level)
                    draw.line([(xm - 6, y), (xm + 6, y)], fill=(0, 0, 0), width=2)
    return image


def trajectory_figure(episode: Any, paths: dict[str, list[list[float]]], scale: float = 70.0) -> Image.Image:
    """One episode from above: the room, its objects (goals ringed, numbered in order) and each
    strategy's path (start: the square)."""
    font = ImageFont.load_default()
    pad = 30
    width, height = int(episode.width * scale) + 2 * pad, int(episode.depth * scale) + 2 * pad + 16 * len(paths)
    image = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(image)

    def px(x: float, z: float) -> tuple[float, float]:
        return pad + x * scale, pad + z * scale

    draw.rectangle([px(0, 0), px(episode.width, episode.depth)], outline=(0, 0, 0), width=2)
    draw.text((pad, 8), episode.instruction, fill=(0, 0, 0), font=font)
    fills = {"blue": (40, 80, 220), "green": (30, 160, 60), "grey": (128, 128, 128), "purple": (140, 60, 170),
             "red": (220, 30, 30), "yellow": (220, 190, 0)}  # fmt: skip
    for k, obj in enumerate(episode.objects):
        x, y = px(obj.x, obj.z)
        r = 0.3 * scale
        shape = draw.rectangle if obj.kind == "box" else draw.ellipse
        shape([x - r, y - r, x + r, y + r], fill=fills[obj.colour])
        if k in episode.goals:
            ring = (1.0 + 0.45) * scale  # the success radius around the object's surface
            draw.ellipse([x - ring, y - ring, x + ring, y + ring], outline=(0, 0, 0))
            draw.text((x - 3, y - 5), str(episode.goals.index(k) + 1), fill=(255, 255, 255), font=font)
    for index, (name, path) in enumerate(paths.items()):
        colour = COLOURS[index % len(COLOURS)]
        points = [px(x, z) for x, z in path]
        if len(points) > 1:
            draw.line(points, fill=colour, width=3)
        x, y = points[0]
        draw.rectangle([x - 5, y - 5, x + 5, y + 5], outline=colour, width=2)
        draw.text((pad, height - 16 * (len(paths) - index)), f"{name}: {len(path) - 1} moves", fill=colour, font=font)
    return image
