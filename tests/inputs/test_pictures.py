"""The pictures at the sizes the CLI writes: every strategy drawn and told apart, legends off the
data, step 0 alone drawn as nothing to compare, masks with their legend and size."""

from __future__ import annotations

import re

import numpy as np
import pytest
from PIL import Image

from freqcache_cli.figures import bench_figure
from freqcache_hf.plotting import COLOURS, WIDTH, mask_figure
from freqcache_nav.figures import PATH_COLOURS, eval_figure, trajectory_figure

NAMES = ["none", "freqcache", "freqcache-paper", "freqcache-no-edge", "visual", "naive-freq"]


def has_colour(image: Image.Image, colour: tuple[int, int, int], box: tuple[int, int, int, int] | None = None) -> bool:
    pixels = np.asarray(image.crop(box) if box else image)[..., :3]
    return bool((np.abs(pixels.astype(int) - colour).sum(-1) <= 6).any())


def bench_results(measured: list[int], kl: float = 1e-3) -> tuple[dict, list[dict]]:
    strategies = {
        name: {
            "mean_reuse": 0.0 if name == "none" else 0.4,
            "kl_mean": 0.0 if name == "none" else kl,
            "median_latency_ms": 2730.0 if name == "none" else 1200.0,
            "speedup": 2.3,
        }
        for name in NAMES
    }  # fmt: skip  (every strategy but none on one point)
    rows = [{"strategy": name, "step": step, "latency_ms": 10.0} for name in NAMES for step in range(3)]
    return {"steps": 3, "measured_steps": measured, "strategies": strategies}, rows


def test_coinciding_strategies_each_keep_a_visible_marker():
    figure = bench_figure(*bench_results([1, 2]))
    assert figure.size == (2 * WIDTH, 420)
    left = (0, 0, WIDTH, 420)
    for index, _ in enumerate(NAMES):
        assert has_colour(figure, COLOURS[index], left), NAMES[index]  # drawn, not hidden under another


def test_a_bench_of_step_0_alone_draws_no_points():
    figure = bench_figure(*bench_results([0, 0], kl=5e-14))
    plot_area = (110, 60, WIDTH - 24, 300)
    assert not any(has_colour(figure, COLOURS[index], plot_area) for index in range(len(NAMES)))


def test_eval_figure_draws_every_strategy_and_its_interval():
    summaries = [{"strategy": name, "episodes": 40, "sr": 0.6, "mean_reuse": 0.3 * k, "current_reuse": 0.1 * k,
                  "delta_sr": 0.0, "delta_sr_ci": [0.0, 0.0]} for k, name in enumerate(NAMES[:3])]  # fmt: skip
    figure = eval_figure(summaries)
    assert figure.size == (2 * WIDTH, 420)
    for index in range(3):
        assert has_colour(figure, COLOURS[index])


def test_trajectory_shows_every_path_beside_equal_ones_and_a_legend():
    from freqcache_nav.task import make_episode

    episode = make_episode("test", 0)
    path = [[episode.start[0], episode.start[1]], [episode.start[0] + 0.5, episode.start[1]]]
    paths = {"none": path, "freqcache": path, "visual": path}
    outcomes = {"none": "success", "freqcache": "success", "visual": "failure: ran out of steps"}
    figure = trajectory_figure(episode, paths, outcomes)
    room_bottom = 30 + int(1.45 * 70) + int(episode.depth * 70)
    for colour in PATH_COLOURS[:2]:  # freqcache and visual, although on none's path
        assert has_colour(figure, colour, (0, 0, figure.width, room_bottom))
        assert has_colour(figure, colour, (0, room_bottom + 20, figure.width, figure.height))  # the legend


@pytest.mark.parametrize("resized", [(384, 384), None])
def test_masks_carry_their_legend_step_and_size(resized):
    frame = Image.new("RGB", (392, 392), (120, 120, 120))
    figure = mask_figure(frame, None, step=3, resized=resized)
    assert figure.height == 392 + 40 and figure.width >= 392
    strip = (0, 392, figure.width, 432)
    for colour in ((0, 200, 0), (255, 210, 0), (230, 0, 0)):
        assert has_colour(figure, colour, strip)


def test_a_mask_says_what_its_frame_and_its_prompt_reused():
    from types import SimpleNamespace

    from freqcache_cli.runner import mask_counts

    history, current = SimpleNamespace(n_reused=196, n_tokens=196), SimpleNamespace(n_reused=39, n_tokens=196)
    record = SimpleNamespace(images=[history] * 4 + [current], n_reused=823, n_tokens=980)
    counts = mask_counts(record)
    assert counts == "this frame: 39 of 196 reused; the prompt: 823 of 980 visual tokens (4 history frames included)"
    frame = Image.new("RGB", (392, 392), (120, 120, 120))
    figure = mask_figure(frame, None, step=4, resized=None, counts=counts)
    assert figure.height == 392 + 56 and has_colour(figure, (0, 0, 0), (0, 432, figure.width, figure.height))


def test_the_eval_figure_names_its_split_and_a_blind_control():
    from freqcache_cli.evaluate import EvalOptions, figure_title

    summaries = [{"episodes": 16, "interrupted": False}]
    options = EvalOptions(episodes=16, split="val", blank_current=True, history=8)
    title = figure_title(summaries, options)
    assert "16 val episodes from #0" in title and "CONTROL: current view grey" in title
    assert "CONTROL: every frame grey" in figure_title(summaries, EvalOptions(blank=True, split="val", history=0))
    cut = figure_title([{"episodes": 3, "interrupted": True}], EvalOptions(episodes=16, history=0))
    assert "(interrupted: 3 of 16)" in cut


def test_the_interval_shows_as_a_diamond_even_where_it_is_a_point():
    summaries = [{"strategy": name, "episodes": 40, "sr": 0.0, "mean_reuse": 0.3, "current_reuse": 0.1,
                  "delta_sr": 0.0, "delta_sr_ci": [0.0, 0.0]} for name in ("none", "freqcache")]  # fmt: skip
    figure = eval_figure(summaries, "40 test episodes")
    bar_row = np.asarray(figure.crop((140, 230, 170, 340)))[..., :3]  # freqcache's row, at SR 0
    assert int((bar_row.sum(-1) == 0).sum()) >= 60  # a black diamond, not a hairline


# --- bench.png's labels, ticks and markers ------------------------------------------------------


def test_labels_of_coinciding_points_do_not_overlap():
    from PIL import ImageDraw, ImageFont

    from freqcache_hf.plotting import overlaps, place_labels

    draw = ImageDraw.Draw(Image.new("RGB", (640, 420)))
    names = ["freqcache", "freqcache-paper", "freqcache-no-migration", "freqcache-no-edge",
             "freqcache-fixed-budget", "visual"]  # fmt: skip
    bounds = (80.0, 48.0, 620.0, 360.0)
    boxes = place_labels(draw, [(150.0, 200.0)] * 6, names, ImageFont.load_default(), bounds)
    for k, box in enumerate(boxes):
        assert bounds[0] <= box[0] and box[2] <= bounds[2] and bounds[1] <= box[1] and box[3] <= bounds[3]
        assert not any(overlaps(box, other) for other in boxes[k + 1 :]), (k, boxes)


@pytest.mark.parametrize("values", [[0.0, 6.9e-4, 1.3e-3, 3.3e-4, 1.2e-2, 1.5e-3], [0.0, 0.0], [2e-5, 3e-1]])
def test_kl_ticks_are_whole_decades(values):
    from freqcache_cli.figures import log_kl_axis

    logs, (low, high), ticks = log_kl_axis(values)
    assert all(re.fullmatch(r"1e-?\d+", label) for _, label in ticks), ticks
    assert all(low <= value <= high for value, _ in ticks) and all(low <= y <= high for y in logs if y is not None)
    assert [y is None for y in logs] == [v < 1e-9 for v in values]  # exact values are drawn apart, not as a decade
    assert 2 <= len(ticks) <= 7


def test_bench_figure_draws_coinciding_strategies(tmp_path):
    from freqcache_cli.figures import bench_figure

    names = ["none", "freqcache", "freqcache-paper", "freqcache-no-edge", "visual", "naive-freq"]
    values = {"median_latency_ms": 12.0, "speedup": 1.0}
    results = {"steps": 3, "measured_steps": [1, 2],
               "strategies": {name: {"mean_reuse": 0.0 if name == "none" else 0.1, "kl_mean": 0.0 if name == "none"
                                     else 1e-3, **values} for name in names}}  # fmt: skip
    rows = [{"strategy": name, "step": step, "latency_ms": 10.0 + step} for name in names for step in range(3)]
    assert bench_figure(results, rows).size == (1280, 420)
