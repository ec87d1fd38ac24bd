"""The CLI's pictures, drawn with PIL (no plotting library needed): ``bench.png`` (reuse against
fidelity, and step latency, per strategy), ``eval.png`` (success rate and reuse per strategy),
``trajectory.png`` (one episode from above) and the ``--save-masks`` frames.

Every picture keeps its legends and labels off the data, rounds its ticks, and gives each
strategy a colour and a marker of its own, so that coinciding strategies stay visible.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # PIL loads when a figure is drawn
    from PIL import Image, ImageDraw

COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]  # fmt: skip
MARKERS = ("circle", "square", "triangle", "diamond", "down", "plus", "cross", "star")
# Paths on the room plan: none first as a wide pale band, then dark colours no object has.
PATH_BAND = (190, 190, 190)
PATH_COLOURS = [(0, 0, 0), (255, 127, 14), (23, 190, 207), (227, 119, 194), (140, 86, 75), (188, 189, 34)]
BLACK, GREY = (0, 0, 0), (90, 90, 90)
WIDTH, HEIGHT, MARGIN = 640, 420, 60
# KL below this is float rounding of two equal computations (a step with nothing reused gives
# 1e-14), drawn in its own strip under the log axis, not as a decade of its own.
KL_FLOOR = 1e-9
Box = tuple[float, float, float, float]
Ticks = Sequence[tuple[float, str]]


def font(size: int = 12) -> Any:
    """PIL's own font at ``size`` pixels (its small bitmap font where FreeType is missing)."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, ImportError, OSError):
        return ImageFont.load_default()


def nice_ticks(low: float, high: float, most: int = 6) -> list[tuple[float, str]]:
    """Round ticks (a step of 1, 2 or 5 times a power of ten) from at or below ``low`` to at or
    above ``high``."""
    span = (high - low) or abs(high) or 1.0
    raw = span / max(1, most - 1)
    power = 10 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw * (1 - 1e-9))
    first, last = math.floor(low / step + 1e-9), math.ceil(high / step - 1e-9)
    decimals = max(0, -math.floor(math.log10(step) + 1e-9))
    return [(k * step, f"{k * step:.{decimals}f}") for k in range(first, max(last, first + 1) + 1)]


def integer_ticks(low: int, high: int, most: int = 6) -> list[tuple[float, str]]:
    """Whole numbers from ``low`` to ``high``, at most ``most`` of them (every n-th)."""
    every = max(1, math.ceil((high - low) / (most - 1)))
    return [(float(v), str(v)) for v in range(low, high + 1, every)]


def log_kl_axis(values: Sequence[float]) -> tuple[list[float | None], tuple[float, float], list[tuple[float, str]]]:
    """Where each KL value sits on a log10 axis (None: below ``KL_FLOOR``, drawn apart), the
    axis range and its ticks: whole decades (``1e-4``), at most seven."""
    logs = [math.log10(v) if v >= KL_FLOOR else None for v in values]
    shown = [v for v in logs if v is not None] or [math.log10(KL_FLOOR)]
    low, high = math.floor(min(shown)), max(math.ceil(max(shown)), math.floor(min(shown)) + 1)
    ticks = [(v, f"1e{int(v)}") for v, _ in integer_ticks(low, high, most=7)]
    return logs, (float(low), float(high)), ticks


def _axes(draw: ImageDraw.ImageDraw, box: tuple[int, int, int, int], title: str, xlabel: str, ylabel: str,
          xrange: tuple[float, float], yrange: tuple[float, float],
          yticks: Ticks | None = None, xticks: Ticks | None = None) -> Callable[..., tuple[float, float]]:  # fmt: skip
    """A framed plot area with its title above, the x label below and the y label above the
    y ticks; returns the data-to-pixel mapping."""
    left, top, right, bottom = box
    small, label_font = font(11), font(12)
    draw.rectangle(box, outline=BLACK)
    draw.text((left, top - 34), title, fill=BLACK, font=font(13))
    draw.text(((left + right) / 2 - draw.textlength(xlabel, font=label_font) / 2, bottom + 22), xlabel, fill=BLACK,
              font=label_font)  # fmt: skip
    draw.text((left - 50, top - 17), ylabel, fill=BLACK, font=label_font)

    def to_pixel(x: float, y: float) -> tuple[float, float]:
        span_x = (xrange[1] - xrange[0]) or 1.0
        span_y = (yrange[1] - yrange[0]) or 1.0
        return left + (x - xrange[0]) / span_x * (right - left), bottom - (y - yrange[0]) / span_y * (bottom - top)

    for value, label in xticks if xticks is not None else nice_ticks(*xrange):
        x, _ = to_pixel(value, yrange[0])
        draw.line([(x, bottom), (x, bottom + 4)], fill=BLACK)
        draw.text((x - draw.textlength(label, font=small) / 2, bottom + 6), label, fill=BLACK, font=small)
    for value, label in yticks if yticks is not None else nice_ticks(*yrange):
        _, y = to_pixel(xrange[0], value)
        draw.line([(left - 4, y), (left, y)], fill=BLACK)
        draw.text((left - 7 - draw.textlength(label, font=small), y - 6), label, fill=BLACK, font=small)
    return to_pixel


def draw_marker(draw: ImageDraw.ImageDraw, kind: str, x: float, y: float, colour: tuple, r: float = 6) -> None:
    """An outlined marker (so that one under another still shows its edge)."""
    shapes = {
        "triangle": [(x, y - r), (x + r, y + r * 0.8), (x - r, y + r * 0.8)],
        "down": [(x, y + r), (x + r, y - r * 0.8), (x - r, y - r * 0.8)],
        "diamond": [(x, y - r), (x + r, y), (x, y + r), (x - r, y)],
        "star": [(x + r * math.cos(a) * (1 if k % 2 == 0 else 0.45), y - r * math.sin(a) * (1 if k % 2 == 0 else 0.45))
                 for k, a in enumerate(math.pi / 2 + k * math.pi / 5 for k in range(10))],
    }  # fmt: skip
    if kind == "circle":
        draw.ellipse([x - r, y - r, x + r, y + r], outline=colour, width=2)
    elif kind == "square":
        draw.rectangle([x - r, y - r, x + r, y + r], outline=colour, width=2)
    elif kind == "plus":
        draw.line([(x - r, y), (x + r, y)], fill=colour, width=3)
        draw.line([(x, y - r), (x, y + r)], fill=colour, width=3)
    elif kind == "cross":
        draw.line([(x - r, y - r), (x + r, y + r)], fill=colour, width=3)
        draw.line([(x - r, y + r), (x + r, y - r)], fill=colour, width=3)
    else:
        draw.polygon(shapes[kind], outline=colour, width=2)


def _overlaps(a: Box, b: Box) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def place_labels(
    draw: ImageDraw.ImageDraw, points: Sequence[tuple[float, float]], labels: Sequence[str], font: Any, bounds: Box
) -> list[Box]:
    """A box for each label near its point, none overlapping another or any point's marker, all
    inside ``bounds``: tried at the point's right, then its left, then further up and down in
    steps of a line (greedy, in order)."""
    markers = [(x - 7, y - 7, x + 7, y + 7) for x, y in points]
    placed: list[Box] = []
    for (x, y), label in zip(points, labels, strict=True):
        width, height = draw.textlength(label, font=font), 13.0
        candidates = []
        for shift in range(0, 60):
            dy = (shift + 1) // 2 * (height + 2) * (1 if shift % 2 else -1)
            candidates += [(x + 10, y - height / 2 + dy), (x - 10 - width, y - height / 2 + dy)]
        chosen = None
        for cx, cy in candidates:
            box = (cx, cy, cx + width, cy + height)
            inside = bounds[0] <= box[0] and box[2] <= bounds[2] and bounds[1] <= box[1] and box[3] <= bounds[3]
            if inside and not any(_overlaps(box, other) for other in [*placed, *markers]):
                chosen = box
                break
        placed.append(chosen or (x + 10, y - height / 2, x + 10 + width, y + height / 2))
    return placed


def _style(names: Sequence[str]) -> dict[str, tuple[tuple[int, int, int], str]]:
    return {name: (COLOURS[i % len(COLOURS)], MARKERS[i % len(MARKERS)]) for i, name in enumerate(names)}


def bench_figure(results: dict[str, Any], rows: list[dict[str, Any]]) -> Image.Image:
    """Left: mean reuse (x) against the mean KL divergence from full compute (y, log scale), one
    marker per strategy, each named (moved apart where points coincide, with a line back);
    KL under ``KL_FLOOR`` sits in a strip of its own below the axis. Right: each strategy's
    median step latency (ms) over the measured steps, with its speedup against none."""
    from PIL import Image, ImageDraw

    from freqcache_hf.cli.table import step_span

    image = Image.new("RGB", (2 * WIDTH, HEIGHT), "white")
    draw = ImageDraw.Draw(image)
    names = list(results["strategies"])
    style = _style(names)
    summary = results["strategies"]
    span = step_span(results) if "measured_steps" in results else "steps 1..N"
    only_step_0 = results.get("measured_steps", [1])[0] == 0
    _fidelity_panel(draw, names, summary, style, span, only_step_0)
    _latency_panel(draw, names, summary, style, span)
    return image


def _fidelity_panel(draw: Any, names: list[str], summary: dict, style: dict, span: str, only_step_0: bool) -> None:
    """Reuse against KL on a log axis; KL under ``KL_FLOOR`` (exact, up to rounding) in a band
    of its own below the lowest decade, set off by a dashed line."""
    box = (MARGIN + 40, 56, WIDTH - 20, HEIGHT - MARGIN)
    logs, (low, high), yticks = log_kl_axis([summary[name]["kl_mean"] for name in names])
    exact_y, band_top = low - 0.7, low - 0.4
    ticks = [*yticks, (exact_y, "exact")]
    to_pixel = _axes(draw, box, f"reuse vs fidelity ({span})", "mean reuse of visual tokens",
                     "KL to full compute (log)", (0.0, 1.0), (low - 1.0, high), yticks=ticks)  # fmt: skip
    _, y_band = to_pixel(0.0, band_top)
    for x in range(int(box[0]), int(box[2]), 8):
        draw.line([(x, y_band), (x + 4, y_band)], fill=GREY)
    _axis_break(draw, box[0], y_band)
    draw.text((box[2] - 150, y_band + 3), f"KL < {KL_FLOOR:.0e}: equal to full compute", fill=GREY, font=font(10))
    if only_step_0:
        note = "step 0 only: every strategy computed everything, nothing to compare"
        draw.text((box[0] + 10, box[1] + 10), note, fill=GREY, font=font(12))
        return
    points = [to_pixel(summary[name]["mean_reuse"], exact_y if log_kl is None else log_kl)
              for name, log_kl in zip(names, logs, strict=True)]  # fmt: skip
    for name, (x, y) in zip(names, points, strict=True):
        draw_marker(draw, style[name][1], x, y, style[name][0])
    inner = (box[0] + 2, box[1] + 2, box[2] - 2, box[3] - 2)
    label_font = font(11)
    for name, (x, y), label in zip(names, points, place_labels(draw, points, names, label_font, inner), strict=True):
        middle = (label[1] + label[3]) / 2
        if abs(middle - y) > 9:  # moved away from its point: a leader line back to it
            draw.line([(x, y), (label[0] if label[0] > x else label[2], middle)], fill=style[name][0])
        draw.text((label[0], label[1]), name, fill=style[name][0], font=label_font)


def _latency_panel(draw: Any, names: list[str], summary: dict, style: dict, span: str) -> None:
    label_font, left = font(11), WIDTH + 170
    box = (left, 56, 2 * WIDTH - 90, HEIGHT - MARGIN)
    latencies = [summary[name]["median_latency_ms"] for name in names]
    ticks = nice_ticks(0.0, max(latencies) * 1.05)
    to_pixel = _axes(draw, box, f"median step latency ({span})", "ms per step (lower is faster)", "",
                     (0.0, ticks[-1][0]), (0.0, float(len(names))), yticks=[], xticks=ticks)  # fmt: skip
    for index, name in enumerate(names):
        x0, y0 = to_pixel(0.0, len(names) - index - 0.2)
        x1, y1 = to_pixel(summary[name]["median_latency_ms"], len(names) - index - 0.8)
        draw.rectangle([x0, y0, x1, y1], fill=style[name][0])
        draw_marker(draw, style[name][1], left - 12, (y0 + y1) / 2, style[name][0], r=5)
        draw.text((left - 22 - draw.textlength(name, font=label_font), (y0 + y1) / 2 - 7), name, fill=BLACK,
                  font=label_font)  # fmt: skip
        value = f"{summary[name]['median_latency_ms']:.1f}  ({summary[name]['speedup']:.2f}x)"
        draw.text((x1 + 4, (y0 + y1) / 2 - 7), value, fill=BLACK, font=label_font)


def _axis_break(draw: Any, x: float, y: float) -> None:
    """The y axis cut at ``y`` (a gap and two slashes across it): the log scale stops there and
    the band below is not a decade of its own."""
    draw.rectangle([x - 6, y - 4, x + 6, y + 4], fill="white")
    for dy in (-4, 4):
        draw.line([(x - 7, y + dy + 3), (x + 7, y + dy - 3)], fill=BLACK, width=2)


def eval_figure(summaries: list[dict[str, Any]], run: str = "") -> Image.Image:
    """``freqcache eval``: success rate per strategy with ΔSR against none and its paired 95 %
    interval (a black bar around none's SR plus ΔSR, a diamond at the strategy's own SR, so that a
    point interval shows too), and the share of visual tokens reused per strategy (all images,
    and the current view apart). ``run``: what the episodes were (split, control), in the title."""
    from PIL import Image, ImageDraw

    image = Image.new("RGB", (2 * WIDTH, HEIGHT), "white")
    draw = ImageDraw.Draw(image)
    names = [s["strategy"] for s in summaries]
    style = _style(names)
    reference = next(s["sr"] for s in summaries if s["strategy"] == "none")
    label_font, ticks = font(11), nice_ticks(0.0, 1.0)
    draw.text((150, 6), run, fill=BLACK, font=font(13))
    for panel in (0, 1):
        left = panel * WIDTH + 150
        box = (left, 56, (panel + 1) * WIDTH - (150 if panel == 0 else 30), HEIGHT - MARGIN)
        title = "success rate (black: the 95% CI of dSR around none's SR; diamond: the strategy's)" if panel == 0 else (
            "share of visual tokens reused (dark: all images, light: current view)")  # fmt: skip
        xlabel = "success rate" if panel == 0 else "reused share"
        to_pixel = _axes(draw, box, title, xlabel, "", (0.0, 1.0), (0.0, float(len(names))), yticks=[], xticks=ticks)
        for index, s in enumerate(summaries):
            top, bottom = len(names) - index - 0.15, len(names) - index - 0.85
            colour = style[s["strategy"]][0]
            y_mid = to_pixel(0.0, (top + bottom) / 2)[1]
            draw.text((left - 8 - draw.textlength(s["strategy"], font=label_font), y_mid - 7), s["strategy"],
                      fill=BLACK, font=label_font)  # fmt: skip
            if panel == 0:
                _sr_bar(draw, to_pixel, s, reference, (top, bottom), colour, box[2])
            else:
                x0, y0 = to_pixel(0.0, top)
                x1, y1 = to_pixel(s["mean_reuse"], (top + bottom) / 2)
                draw.rectangle([x0, y0, x1, y1], fill=colour)
                x2, y2 = to_pixel(s["current_reuse"], bottom)
                draw.rectangle([x0, y1, x2, y2], fill=tuple(int(c + (255 - c) * 0.55) for c in colour))
                draw.text((max(x1, x2) + 4, y_mid - 7), f"{s['mean_reuse']:.2f} / {s['current_reuse']:.2f}",
                          fill=BLACK, font=label_font)  # fmt: skip
    return image


def _sr_bar(draw: Any, to_pixel: Callable, s: dict, reference: float, rows: tuple[float, float], colour: tuple,
            right: float) -> None:  # fmt: skip
    label_font = font(11)
    top, bottom = rows
    x0, y0 = to_pixel(0.0, top)
    x1, y1 = to_pixel(s["sr"], bottom)
    draw.rectangle([x0, y0, x1, y1], fill=colour)
    y_mid = (y0 + y1) / 2
    text = f"{s['sr']:.2f}"
    if s["strategy"] != "none":
        low, high = (min(1.0, max(0.0, reference + d)) for d in s["delta_sr_ci"])
        xl, xh = to_pixel(low, 0)[0], to_pixel(high, 0)[0]
        for colour, width in (((255, 255, 255), 7), (BLACK, 3)):  # a white halo keeps it visible on the bar
            draw.line([(xl, y_mid), (xh, y_mid)], fill=colour, width=width)
            for x in (xl, xh):  # end caps
                draw.line([(x, y_mid - 11), (x, y_mid + 11)], fill=colour, width=width)
        xs = to_pixel(s["sr"], 0)[0]
        diamond = [(xs, y_mid - 8), (xs + 8, y_mid), (xs, y_mid + 8), (xs - 8, y_mid)]
        draw.polygon(diamond, fill=BLACK, outline=(255, 255, 255), width=2)
        d_low, d_high = s["delta_sr_ci"]
        text += f"  dSR {s['delta_sr']:+.2f} [{d_low:+.2f}, {d_high:+.2f}]"
    draw.text((right + 6, y_mid - 7), text, fill=BLACK, font=label_font)


def trajectory_figure(episode: Any, paths: dict[str, list[list[float]]], outcomes: dict[str, str] | None = None,
                      scale: float = 70.0) -> Image.Image:  # fmt: skip
    """One episode from above: the room, its objects (box square, ball circle, key triangle; the
    goals ringed with their success region and numbered in order), each strategy's path (none a
    wide grey band under the others, each other path offset a little, so that equal paths show
    side by side; start a square, the end a dot where it stopped, a cross where it ran out of
    steps), a 1 m scale and a legend with each path's outcome (``outcomes``: strategy -> words)."""
    from PIL import Image, ImageDraw

    pad, ring = 30, int(1.45 * scale)  # the goal's ring may reach past the walls
    room_w, room_h = int(episode.width * scale), int(episode.depth * scale)
    width = max(room_w + 2 * ring, 560)
    top = 30 + ring
    height = top + room_h + ring + 16 * len(paths) + 44
    image = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(image)
    left = (width - room_w) / 2

    def px(x: float, z: float) -> tuple[float, float]:
        return left + x * scale, top + z * scale

    draw.rectangle([px(0, 0), px(episode.width, episode.depth)], outline=BLACK, width=2)
    draw.text((pad, 8), episode.instruction, fill=BLACK, font=font(13))
    draw.line([(width - pad - scale, 14), (width - pad, 14)], fill=BLACK, width=2)  # the scale bar
    draw.text((width - pad - scale - 28, 7), "1 m", fill=BLACK, font=font(11))
    _draw_objects(draw, episode, px, scale)
    outcomes = outcomes or {}
    legend_y = top + room_h + ring - 20
    for index, (name, path) in enumerate(paths.items()):
        colour = PATH_BAND if index == 0 else PATH_COLOURS[(index - 1) % len(PATH_COLOURS)]
        mark = BLACK if index == 0 else colour
        offset = 2.5 * index  # a strategy on none's path runs beside it, not hidden under it
        points = [(x + offset, y + offset) for x, y in (px(x, z) for x, z in path)]
        if len(points) > 1:
            draw.line(points, fill=colour, width=9 if index == 0 else 2, joint="curve")
        x, y = points[0]
        draw.rectangle([x - 5, y - 5, x + 5, y + 5], outline=mark, width=2)
        _end_marker(draw, points[-1], "ran out" in outcomes.get(name, ""), mark)
        y_line = legend_y + 16 * index
        draw.line([(pad, y_line + 7), (pad + 24, y_line + 7)], fill=colour, width=9 if index == 0 else 2)
        words = f"{name}: {len(path) - 1} moves" + (f", {outcomes[name]}" if name in outcomes else "")
        draw.text((pad + 32, y_line), words, fill=BLACK, font=font(12))
    _marker_legend(draw, (pad, legend_y + 16 * len(paths) + 6))
    return image


def _end_marker(draw: Any, point: tuple[float, float], ran_out: bool, colour: tuple) -> None:
    x, y = point
    if ran_out:
        draw.line([(x - 5, y - 5), (x + 5, y + 5)], fill=colour, width=2)
        draw.line([(x - 5, y + 5), (x + 5, y - 5)], fill=colour, width=2)
    else:
        draw.ellipse([x - 4, y - 4, x + 4, y + 4], fill=colour)


def _marker_legend(draw: Any, origin: tuple[float, float]) -> None:
    """Two lines of drawn symbols, each with its meaning (PIL's font has no symbol glyphs)."""
    x0, y = origin
    small = font(11)
    rows = [[("start", "start"), ("stopped", "stop"), ("ran out of steps", "cross")],
            [("box", "box"), ("ball", "ball"), ("key", "key"),
             ("ring: the goal's success region (1 m from its surface), numbered in order", None)]]  # fmt: skip
    for row in rows:
        x = x0
        for words, symbol in row:
            cx, cy = x + 6, y + 7
            if symbol == "start":
                draw.rectangle([cx - 5, cy - 5, cx + 5, cy + 5], outline=BLACK, width=2)
            elif symbol in ("stop", "cross"):
                _end_marker(draw, (cx, cy), symbol == "cross", BLACK)
            elif symbol is not None:
                _object_shape(draw, symbol, cx, cy, 5, (200, 200, 200))
            x += 16 if symbol is not None else 0
            draw.text((x, y), words, fill=GREY, font=small)
            x += draw.textlength(words, font=small) + 14
        y += 16


def _object_shape(draw: Any, kind: str, x: float, y: float, r: float, fill: tuple) -> None:
    if kind == "box":
        draw.rectangle([x - r, y - r, x + r, y + r], fill=fill, outline=BLACK)
    elif kind == "ball":
        draw.ellipse([x - r, y - r, x + r, y + r], fill=fill, outline=BLACK)
    else:
        draw.polygon([(x, y - r), (x + r, y + r * 0.8), (x - r, y + r * 0.8)], fill=fill, outline=BLACK)


def _draw_objects(draw: Any, episode: Any, px: Callable, scale: float) -> None:
    fills = {"blue": (40, 80, 220), "green": (30, 160, 60), "grey": (128, 128, 128), "purple": (140, 60, 170),
             "red": (220, 30, 30), "yellow": (220, 190, 0)}  # fmt: skip
    for k, obj in enumerate(episode.objects):
        x, y = px(obj.x, obj.z)
        r = 0.3 * scale
        _object_shape(draw, obj.kind, x, y, r, fills[obj.colour])
        if k in episode.goals:
            ring = (1.0 + 0.45) * scale  # the success radius around the object's surface
            draw.ellipse([x - ring, y - ring, x + ring, y + ring], outline=BLACK)
            draw.text((x - 3, y - 6), str(episode.goals.index(k) + 1), fill=(255, 255, 255), font=font(12))


MASK_COLOURS = {"reused": (0, 200, 0, 90), "edge, refreshed": (255, 210, 0, 120), "recomputed": (230, 0, 0, 130)}


def mask_overlay(image: Image.Image, plan: Any, block: int = 28) -> Image.Image:
    """The frame with its token grid coloured: reused green, edge (refreshed) yellow, other
    recomputed red, as in the paper's Fig. 7, each cell outlined. ``plan`` None (step 0, or any
    step the strategy made no plan for: a full recompute): every token recomputed."""
    from PIL import Image, ImageDraw

    overlay = Image.new("RGBA", image.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(overlay)
    if plan is None:
        h, w = max(1, image.height // block), max(1, image.width // block)
        reuse = [[False] * w for _ in range(h)]
    else:
        h, w = plan.reuse_mask.shape
        reuse = plan.reuse_mask.tolist()
    details = getattr(plan, "details", None)
    edges = details.edge_mask.tolist() if details is not None else [[False] * w for _ in range(h)]
    for i in range(h):
        for j in range(w):
            kind = "reused" if reuse[i][j] else "edge, refreshed" if edges[i][j] else "recomputed"
            cell = [j * block, i * block, (j + 1) * block - 1, (i + 1) * block - 1]
            fill = MASK_COLOURS[kind]
            draw.rectangle(cell, fill=fill, outline=(*fill[:3], min(255, fill[3] + 90)))  # the grid, in its colour
    return Image.alpha_composite(image.convert("RGBA"), overlay).convert("RGB")


def mask_figure(
    image: Image.Image, plan: Any, step: int, resized: tuple[int, int] | None, block: int = 28, counts: str = ""
) -> Image.Image:
    """``mask_overlay`` with a strip below: the step, the colours' legend, ``counts`` (what was
    reused, in this frame and in the whole prompt) and the size the model saw (``resized``: the
    ``--resize`` size the frame had before the processor's own resize to multiples of 28)."""
    from PIL import Image, ImageDraw

    overlaid = mask_overlay(image, plan, block)
    small = font(11)
    size = f"model input {image.width}x{image.height}"
    if resized is not None and tuple(resized) != image.size:
        size += f" (--resize {resized[0]}x{resized[1]}, rounded to multiples of {block})"
    measure = ImageDraw.Draw(overlaid)
    width = max(overlaid.width, *(int(measure.textlength(text, font=small)) + 8 for text in (size, counts)), 330)
    canvas = Image.new("RGB", (width, overlaid.height + (56 if counts else 40)), "white")
    canvas.paste(overlaid, (0, 0))
    draw = ImageDraw.Draw(canvas)
    x = 4
    draw.text((x, overlaid.height + 3), f"step {step}", fill=BLACK, font=font(12))
    x += 52
    for label, colour in MASK_COLOURS.items():
        draw.rectangle([x, overlaid.height + 5, x + 10, overlaid.height + 15], fill=colour[:3], outline=BLACK)
        draw.text((x + 14, overlaid.height + 3), label, fill=BLACK, font=small)
        x += 22 + draw.textlength(label, font=small)
    draw.text((4, overlaid.height + 21), size, fill=GREY, font=small)
    if counts:
        draw.text((4, overlaid.height + 37), counts, fill=BLACK, font=small)
    return canvas
