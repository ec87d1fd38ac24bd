"""Pictures drawn with PIL, no plotting library: the small toolkit the command line's, the
navigation harness's and the benchmarks' figures share (axes, ticks, markers, labels kept off
the data, a colour and a marker per strategy), and the one picture of the library's own: a
plan's token mask over the frame (``mask_overlay``, ``mask_figure``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # PIL loads when a figure is drawn
    from PIL import Image, ImageDraw

COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]  # fmt: skip
MARKERS = ("circle", "square", "triangle", "diamond", "down", "plus", "cross", "star")
BLACK, GREY = (0, 0, 0), (90, 90, 90)
WIDTH, HEIGHT, MARGIN = 640, 420, 60
Box = tuple[float, float, float, float]
Ticks = Sequence[tuple[float, str]]
ToPixel = Callable[[float, float], tuple[float, float]]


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


@dataclass(frozen=True)
class Axes:
    """A framed plot area: ``box`` (left, top, right, bottom) in pixels, its title above, the x
    label below and the y label above the y ticks, the data ranges and their ticks (round ones
    by default, ``[]`` for none)."""

    box: tuple[float, float, float, float]
    title: str
    xlabel: str
    ylabel: str
    xrange: tuple[float, float]
    yrange: tuple[float, float]
    xticks: Ticks | None = None
    yticks: Ticks | None = None

    def to_pixel(self, x: float, y: float) -> tuple[float, float]:
        """Data coordinates to pixels."""
        left, top, right, bottom = self.box
        (x0, x1), (y0, y1) = self.xrange, self.yrange
        return left + (x - x0) / ((x1 - x0) or 1.0) * (right - left), bottom - (y - y0) / ((y1 - y0) or 1.0) * (
            bottom - top
        )

    def draw(self, draw: ImageDraw.ImageDraw) -> ToPixel:
        """Draw the frame, the labels and the ticks; return the data-to-pixel mapping."""
        left, top, right, bottom = self.box
        small, label_font = font(11), font(12)
        draw.rectangle(self.box, outline=BLACK)
        draw.text((left, top - 34), self.title, fill=BLACK, font=font(13))
        width = draw.textlength(self.xlabel, font=label_font)
        draw.text(((left + right) / 2 - width / 2, bottom + 22), self.xlabel, fill=BLACK, font=label_font)
        draw.text((left - 50, top - 17), self.ylabel, fill=BLACK, font=label_font)
        for value, label in self.xticks if self.xticks is not None else nice_ticks(*self.xrange):
            x, _ = self.to_pixel(value, self.yrange[0])
            draw.line([(x, bottom), (x, bottom + 4)], fill=BLACK)
            draw.text((x - draw.textlength(label, font=small) / 2, bottom + 6), label, fill=BLACK, font=small)
        for value, label in self.yticks if self.yticks is not None else nice_ticks(*self.yrange):
            _, y = self.to_pixel(self.xrange[0], value)
            draw.line([(left - 4, y), (left, y)], fill=BLACK)
            draw.text((left - 7 - draw.textlength(label, font=small), y - 6), label, fill=BLACK, font=small)
        return self.to_pixel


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


def overlaps(a: Box, b: Box) -> bool:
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
            if inside and not any(overlaps(box, other) for other in [*placed, *markers]):
                chosen = box
                break
        placed.append(chosen or (x + 10, y - height / 2, x + 10 + width, y + height / 2))
    return placed


def style(names: Sequence[str]) -> dict[str, tuple[tuple[int, int, int], str]]:
    """Each name's colour and marker, in order."""
    return {name: (COLOURS[i % len(COLOURS)], MARKERS[i % len(MARKERS)]) for i, name in enumerate(names)}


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
