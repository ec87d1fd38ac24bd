"""The command line's own figure: ``bench.png`` (reuse against fidelity, and step latency, per
strategy), on the library's drawing toolkit (:mod:`freqcache_hf.plotting`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from freqcache_hf.plotting import (
    BLACK,
    GREY,
    HEIGHT,
    MARGIN,
    WIDTH,
    Axes,
    draw_marker,
    font,
    integer_ticks,
    nice_ticks,
    place_labels,
    style,
)

if TYPE_CHECKING:
    from PIL import Image

# KL below this is float rounding of two equal computations (a step with nothing reused gives
# 1e-14), drawn in its own strip under the log axis, not as a decade of its own.
KL_FLOOR = 1e-9


def log_kl_axis(values: Sequence[float]) -> tuple[list[float | None], tuple[float, float], list[tuple[float, str]]]:
    """Where each KL value sits on a log10 axis (None: below ``KL_FLOOR``, drawn apart), the
    axis range and its ticks: whole decades (``1e-4``), at most seven."""
    logs = [math.log10(v) if v >= KL_FLOOR else None for v in values]
    shown = [v for v in logs if v is not None] or [math.log10(KL_FLOOR)]
    low, high = math.floor(min(shown)), max(math.ceil(max(shown)), math.floor(min(shown)) + 1)
    ticks = [(v, f"1e{int(v)}") for v, _ in integer_ticks(low, high, most=7)]
    return logs, (float(low), float(high)), ticks


def bench_figure(results: dict[str, Any], rows: list[dict[str, Any]]) -> Image.Image:
    """Left: mean reuse (x) against the mean KL divergence from full compute (y, log scale), one
    marker per strategy, each named (moved apart where points coincide, with a line back);
    KL under ``KL_FLOOR`` sits in a strip of its own below the axis. Right: each strategy's
    median step latency (ms) over the measured steps, with its speedup against none."""
    from PIL import Image, ImageDraw

    from freqcache_cli.table import step_span

    image = Image.new("RGB", (2 * WIDTH, HEIGHT), "white")
    draw = ImageDraw.Draw(image)
    names = list(results["strategies"])
    styles = style(names)
    summary = results["strategies"]
    span = step_span(results) if "measured_steps" in results else "steps 1..N"
    only_step_0 = results.get("measured_steps", [1])[0] == 0
    _fidelity_panel(draw, names, summary, styles, span, only_step_0)
    _latency_panel(draw, names, summary, styles, span)
    return image


def _fidelity_panel(draw: Any, names: list[str], summary: dict, style: dict, span: str, only_step_0: bool) -> None:
    """Reuse against KL on a log axis; KL under ``KL_FLOOR`` (exact, up to rounding) in a band
    of its own below the lowest decade, set off by a dashed line."""
    box = (MARGIN + 40, 56, WIDTH - 20, HEIGHT - MARGIN)
    logs, (low, high), yticks = log_kl_axis([summary[name]["kl_mean"] for name in names])
    exact_y, band_top = low - 0.7, low - 0.4
    ticks = [*yticks, (exact_y, "exact")]
    to_pixel = Axes(box, f"reuse vs fidelity ({span})", "mean reuse of visual tokens", "KL to full compute (log)",
                    (0.0, 1.0), (low - 1.0, high), yticks=ticks).draw(draw)  # fmt: skip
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
    to_pixel = Axes(box, f"median step latency ({span})", "ms per step (lower is faster)", "",
                    (0.0, ticks[-1][0]), (0.0, float(len(names))), xticks=ticks, yticks=[]).draw(draw)  # fmt: skip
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
