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
          ytick: Any = lambda v: f"{v:.3g}") -> Any:  # fmt: skip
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
        draw.text((x - 12, bottom + 6), f"{xrange[0] + fx * (xrange[1] - xrange[0]):.2g}", fill=(0, 0, 0), font=font)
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
