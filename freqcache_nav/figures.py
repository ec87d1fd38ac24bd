"""The navigation harness's figures: ``eval.png`` (success rate with ΔSR's paired interval, and
reuse, per strategy) and ``trajectory.png`` (one episode from above), on the library's drawing
toolkit (:mod:`freqcache_hf.plotting`) and the task's own constants."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

from freqcache_hf.names import NO_STRATEGY
from freqcache_hf.plotting import BLACK, GREY, HEIGHT, MARGIN, WIDTH, Axes, font, nice_ticks, style
from freqcache_nav.task import OBJECT_RADIUS, SUCCESS_DISTANCE

if TYPE_CHECKING:
    from PIL import Image

# Paths on the room plan: none first as a wide pale band, then dark colours no object has.
PATH_BAND = (190, 190, 190)
PATH_COLOURS = [(0, 0, 0), (255, 127, 14), (23, 190, 207), (227, 119, 194), (140, 86, 75), (188, 189, 34)]


def eval_figure(summaries: list[dict[str, Any]], run: str = "") -> Image.Image:
    """``freqcache eval``: success rate per strategy with ΔSR against none and its paired 95 %
    interval (a black bar around none's SR plus ΔSR, a diamond at the strategy's own SR, so that a
    point interval shows too), and the share of visual tokens reused per strategy (all images,
    and the current view apart). ``run``: what the episodes were (split, control), in the title."""
    from PIL import Image, ImageDraw

    image = Image.new("RGB", (2 * WIDTH, HEIGHT), "white")
    draw = ImageDraw.Draw(image)
    draw.text((150, 6), run, fill=BLACK, font=font(13))
    colours = {name: colour for name, (colour, _) in style([s["strategy"] for s in summaries]).items()}
    reference = next(s["sr"] for s in summaries if s["strategy"] == NO_STRATEGY)
    title = "success rate (black: the 95% CI of dSR around none's SR; diamond: the strategy's)"
    for s, row in _strategy_rows(draw, summaries, 0, title, "success rate"):
        _sr_bar(draw, row, s, reference, colours[s["strategy"]])
    title = "share of visual tokens reused (dark: all images, light: current view)"
    for s, row in _strategy_rows(draw, summaries, 1, title, "reused share"):
        _reuse_bars(draw, row, s, colours[s["strategy"]])
    return image


class _Row(NamedTuple):
    """One strategy's row of a panel: the panel's data-to-pixel mapping, the row's top and bottom
    (data units) and the panel's right edge (pixels), where the row's text goes."""

    to_pixel: Callable[[float, float], tuple[float, float]]
    top: float
    bottom: float
    right: float


def _strategy_rows(draw: Any, summaries: list[dict[str, Any]], panel: int, title: str, xlabel: str) -> Any:
    """Panel ``panel`` (0: left, 1: right) drawn, each strategy's name at its row; yields each
    summary with its row."""
    left = panel * WIDTH + 150
    box = (left, 56, (panel + 1) * WIDTH - (150 if panel == 0 else 30), HEIGHT - MARGIN)
    n = len(summaries)
    to_pixel = Axes(box, title, xlabel, "", (0.0, 1.0), (0.0, float(n)), xticks=nice_ticks(0.0, 1.0), yticks=[]).draw(
        draw
    )
    label_font = font(11)
    for index, s in enumerate(summaries):
        row = _Row(to_pixel, n - index - 0.15, n - index - 0.85, box[2])
        y_mid = to_pixel(0.0, (row.top + row.bottom) / 2)[1]
        name = s["strategy"]
        draw.text((left - 8 - draw.textlength(name, font=label_font), y_mid - 7), name, fill=BLACK, font=label_font)
        yield s, row


def _sr_bar(draw: Any, row: _Row, s: dict[str, Any], reference: float, colour: tuple) -> None:
    x0, y0 = row.to_pixel(0.0, row.top)
    x1, y1 = row.to_pixel(s["sr"], row.bottom)
    draw.rectangle([x0, y0, x1, y1], fill=colour)
    y_mid = (y0 + y1) / 2
    text = f"{s['sr']:.2f}"
    if s["strategy"] != NO_STRATEGY:
        low, high = (min(1.0, max(0.0, reference + d)) for d in s["delta_sr_ci"])
        xl, xh = row.to_pixel(low, 0)[0], row.to_pixel(high, 0)[0]
        for line_colour, width in (((255, 255, 255), 7), (BLACK, 3)):  # a white halo keeps it visible on the bar
            draw.line([(xl, y_mid), (xh, y_mid)], fill=line_colour, width=width)
            for x in (xl, xh):  # end caps
                draw.line([(x, y_mid - 11), (x, y_mid + 11)], fill=line_colour, width=width)
        xs = row.to_pixel(s["sr"], 0)[0]
        diamond = [(xs, y_mid - 8), (xs + 8, y_mid), (xs, y_mid + 8), (xs - 8, y_mid)]
        draw.polygon(diamond, fill=BLACK, outline=(255, 255, 255), width=2)
        d_low, d_high = s["delta_sr_ci"]
        text += f"  dSR {s['delta_sr']:+.2f} [{d_low:+.2f}, {d_high:+.2f}]"
    draw.text((row.right + 6, y_mid - 7), text, fill=BLACK, font=font(11))


def _reuse_bars(draw: Any, row: _Row, s: dict[str, Any], colour: tuple) -> None:
    x0, y0 = row.to_pixel(0.0, row.top)
    x1, y1 = row.to_pixel(s["mean_reuse"], (row.top + row.bottom) / 2)
    draw.rectangle([x0, y0, x1, y1], fill=colour)
    x2, y2 = row.to_pixel(s["current_reuse"], row.bottom)
    draw.rectangle([x0, y1, x2, y2], fill=tuple(int(c + (255 - c) * 0.55) for c in colour))
    text = f"{s['mean_reuse']:.2f} / {s['current_reuse']:.2f}"
    draw.text((max(x1, x2) + 4, y1 - 7), text, fill=BLACK, font=font(11))


def trajectory_figure(episode: Any, paths: dict[str, list[list[float]]], outcomes: dict[str, str] | None = None,
                      scale: float = 70.0) -> Image.Image:  # fmt: skip
    """One episode from above: the room, its objects (box square, ball circle, key triangle; the
    goals ringed with their success region and numbered in order), each strategy's path (none a
    wide grey band under the others, each other path offset a little, so that equal paths show
    side by side; start a square, the end a dot where it stopped, a cross where it ran out of
    steps), a 1 m scale and a legend with each path's outcome (``outcomes``: strategy -> words)."""
    from PIL import Image, ImageDraw

    pad, ring = 30, int((SUCCESS_DISTANCE + OBJECT_RADIUS) * scale)  # the goal's ring may reach past the walls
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
    ring = f"ring: the goal's success region ({SUCCESS_DISTANCE:g} m from its surface), numbered in order"
    rows = [[("start", "start"), ("stopped", "stop"), ("ran out of steps", "cross")],
            [("box", "box"), ("ball", "ball"), ("key", "key"), (ring, None)]]  # fmt: skip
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
            ring = (SUCCESS_DISTANCE + OBJECT_RADIUS) * scale  # success: within SUCCESS_DISTANCE of its surface
            draw.ellipse([x - ring, y - ring, x + ring, y + ring], outline=BLACK)
            draw.text((x - 3, y - 6), str(episode.goals.index(k) + 1), fill=(255, 255, 255), font=font(12))
