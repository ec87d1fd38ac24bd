"""The bench and eval figures, drawn with PIL (no plotting library needed): reuse against
fidelity per strategy, and latency per step; success rate and reuse per strategy; a trajectory."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # PIL loads when a figure is drawn
    from PIL import Image, ImageDraw

COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]  # fmt: skip
WIDTH, HEIGHT, MARGIN = 640, 420, 60
Box = tuple[float, float, float, float]
Ticks = Sequence[tuple[float, str]]


def linear_ticks(low: float, high: float, fmt: Callable[[float], str] = lambda v: f"{v:.3g}") -> list:
    """Five evenly spaced ticks from ``low`` to ``high``."""
    return [(low + k / 4 * (high - low), fmt(low + k / 4 * (high - low))) for k in range(5)]


def integer_ticks(low: int, high: int, most: int = 6) -> list[tuple[float, str]]:
    """Whole numbers from ``low`` to ``high``, at most ``most`` of them (every n-th)."""
    every = max(1, math.ceil((high - low) / (most - 1)))
    return [(float(v), str(v)) for v in range(low, high + 1, every)]


def log_kl_axis(values: Sequence[float]) -> tuple[list[float], tuple[float, float], list[tuple[float, str]]]:
    """Where each KL value sits on a log10 axis, the axis range and its ticks: whole decades
    (``1e-4``), at most six; an exact match (KL 0) sits one decade under the smallest positive
    value, on the axis's floor, ticked ``0``."""
    positive = [v for v in values if v > 0]
    floor = math.floor(math.log10(min(positive))) - 1 if positive else -12
    logs = [math.log10(v) if v > 0 else float(floor) for v in values]
    low, high = math.floor(min(logs)), max(math.ceil(max(logs)), math.floor(min(logs)) + 1)
    ticks = [(v, f"1e{int(v)}") for v, _ in integer_ticks(low, high)]
    if any(v <= 0 for v in values):
        ticks = [(float(floor), "0"), *((v, label) for v, label in ticks if v > floor)]
    return logs, (float(low), float(high)), ticks


def _axes(draw: ImageDraw.ImageDraw, box: tuple[int, int, int, int], title: str, xlabel: str, ylabel: str,
          xrange: tuple[float, float], yrange: tuple[float, float], font: Any,
          yticks: Ticks | None = None, xticks: Ticks | None = None) -> Any:  # fmt: skip
    left, top, right, bottom = box
    draw.rectangle(box, outline=(0, 0, 0))
    draw.text((left, top - 18), title, fill=(0, 0, 0), font=font)
    draw.text(((left + right) // 2 - 40, bottom + 22), xlabel, fill=(0, 0, 0), font=font)
    draw.text((left - MARGIN + 4, top - 32), ylabel, fill=(0, 0, 0), font=font)

    def to_pixel(x: float, y: float) -> tuple[float, float]:
        span_x = (xrange[1] - xrange[0]) or 1.0
        span_y = (yrange[1] - yrange[0]) or 1.0
        return left + (x - xrange[0]) / span_x * (right - left), bottom - (y - yrange[0]) / span_y * (bottom - top)

    for value, label in xticks if xticks is not None else linear_ticks(*xrange, fmt=lambda v: f"{v:.2g}"):
        x, _ = to_pixel(value, yrange[0])
        draw.line([(x, bottom), (x, bottom + 4)], fill=(0, 0, 0))
        width = draw.textlength(label, font=font)
        draw.text((x - width / 2, bottom + 6), label, fill=(0, 0, 0), font=font)
    for value, label in yticks if yticks is not None else linear_ticks(*yrange):
        _, y = to_pixel(xrange[0], value)
        draw.line([(left - 4, y), (left, y)], fill=(0, 0, 0))
        width = draw.textlength(label, font=font)
        draw.text((left - 7 - width, y - 6), label, fill=(0, 0, 0), font=font)
    return to_pixel


def _overlaps(a: Box, b: Box) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def place_labels(
    draw: ImageDraw.ImageDraw, points: Sequence[tuple[float, float]], labels: Sequence[str], font: Any, bounds: Box
) -> list[Box]:
    """A box for each label near its point, none overlapping another or any point's marker, all
    inside ``bounds``: tried at the point's right, then its left, then further up and down in
    steps of a line (greedy, in order)."""
    markers = [(x - 5, y - 5, x + 5, y + 5) for x, y in points]
    placed: list[Box] = []
    for (x, y), label in zip(points, labels, strict=True):
        width, height = draw.textlength(label, font=font), 11.0
        candidates = []
        for shift in range(0, 60):
            dy = (shift + 1) // 2 * (height + 2) * (1 if shift % 2 else -1)
            candidates += [(x + 8, y - height / 2 + dy), (x - 8 - width, y - height / 2 + dy)]
        chosen = None
        for cx, cy in candidates:
            box = (cx, cy, cx + width, cy + height)
            inside = bounds[0] <= box[0] and box[2] <= bounds[2] and bounds[1] <= box[1] and box[3] <= bounds[3]
            if inside and not any(_overlaps(box, other) for other in [*placed, *markers]):
                chosen = box
                break
        placed.append(chosen or (x + 8, y - height / 2, x + 8 + width, y + height / 2))
    return placed


def bench_figure(results: dict[str, Any], rows: list[dict[str, Any]]) -> Image.Image:
    """Left: mean reuse (x) against the mean KL divergence from full compute (y, log scale), one
    point per strategy, each named (names moved apart where points coincide, with a line back to
    the point). Right: step latency (ms) per step, one line per strategy."""
    from PIL import Image, ImageDraw, ImageFont

    from freqcache_hf.cli.bench import step_span

    font = ImageFont.load_default()
    image = Image.new("RGB", (2 * WIDTH, HEIGHT), "white")
    draw = ImageDraw.Draw(image)
    names = list(results["strategies"])
    colour = {name: COLOURS[i % len(COLOURS)] for i, name in enumerate(names)}

    summary = results["strategies"]
    logs, yrange, yticks = log_kl_axis([summary[name]["kl_mean"] for name in names])
    box = (MARGIN + 20, 48, WIDTH - 20, HEIGHT - MARGIN)
    span = step_span(results) if "measured_steps" in results else "steps 1..N"
    to_pixel = _axes(draw, box, f"reuse vs fidelity ({span})", "mean reuse of visual tokens",
                     "KL to full compute (log)", (0.0, 1.0), yrange, font, yticks=yticks)  # fmt: skip
    points = [to_pixel(summary[name]["mean_reuse"], log_kl) for name, log_kl in zip(names, logs, strict=True)]
    for name, (x, y) in zip(names, points, strict=True):
        draw.ellipse([x - 5, y - 5, x + 5, y + 5], fill=colour[name])
    inner = (box[0] + 2, box[1] + 2, box[2] - 2, box[3] - 2)
    for name, (x, y), label in zip(names, points, place_labels(draw, points, names, font, inner), strict=True):
        middle = (label[1] + label[3]) / 2
        if abs(middle - y) > 8:  # moved away from its point: a leader line back to it
            draw.line([(x, y), (label[0] if label[0] > x else label[2], middle)], fill=colour[name])
        draw.text((label[0], label[1] - 1), name, fill=colour[name], font=font)

    steps = sorted({row["step"] for row in rows})
    latencies = [row["latency_ms"] for row in rows]
    xrange = (float(steps[0]), float(max(steps[-1], 1)))
    to_pixel = _axes(draw, (WIDTH + MARGIN + 20, 48, 2 * WIDTH - 20, HEIGHT - MARGIN), "latency per step",
                     "step", "ms", xrange, (0.0, max(latencies) * 1.05), font,
                     xticks=integer_ticks(int(xrange[0]), int(xrange[1])))  # fmt: skip
    for index, name in enumerate(names):
        points = [to_pixel(row["step"], row["latency_ms"]) for row in rows if row["strategy"] == name]
        points.sort()
        if len(points) > 1:
            draw.line(points, fill=colour[name], width=2)
        else:
            x, y = points[0]
            draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=colour[name])
        draw.text((2 * WIDTH - 170, 48 + 14 * index), name, fill=colour[name], font=font)
    return image


def eval_figure(summaries: list[dict[str, Any]]) -> Image.Image:
    """``freqcache eval``: success rate per strategy (whiskers: none's SR + the 95 % interval of
    ΔSR) and mean reuse of visual tokens per strategy."""
    from PIL import Image, ImageDraw, ImageFont

    font = ImageFont.load_default()
    image = Image.new("RGB", (2 * WIDTH, HEIGHT), "white")
    draw = ImageDraw.Draw(image)
    reference = next(s["sr"] for s in summaries if s["strategy"] == "none")
    panels = (("success rate (whiskers: none + 95% CI of dSR)", "sr"), ("mean reuse of visual tokens", "mean_reuse"))
    for panel, (title, key) in enumerate(panels):
        box = (panel * WIDTH + MARGIN + 20, 48, (panel + 1) * WIDTH - 20, HEIGHT - MARGIN)
        to_pixel = _axes(draw, box, title, "", "", (0.0, float(len(summaries))), (0.0, 1.0), font, xticks=[])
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
    from PIL import Image, ImageDraw, ImageFont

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
