"""The `analyze` entry point: layouts, batching, devices and bad input."""

from __future__ import annotations

from dataclasses import fields

import pytest
import torch

from freqcache_hf.frequency import FrequencyConfig, FrequencyPlan, analyze, frame_spectrum

PLAN_FIELDS = [
    "flushed", "shift", "shift_px", "confidence", "sim_freq", "entropy", "alpha", "k_reuse",
    "n_candidates", "align_mask", "edge_mask", "reuse_mask", "source_index",
]  # fmt: skip


@pytest.fixture(scope="module")
def pairs(office) -> tuple[torch.Tensor, torch.Tensor]:
    idx = list(range(30, 57, 3))  # a batch of 9
    frames = torch.stack([office.frame(i) for i in [*idx, idx[-1] + 3]])
    return frames[:-1], frames[1:]


def assert_plans_equal(a: FrequencyPlan, b: FrequencyPlan) -> None:
    for f in fields(FrequencyPlan):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if x is None or y is None:
            assert x is None and y is None
        elif x.dtype.is_floating_point:
            assert torch.allclose(x.cpu(), y.cpu(), rtol=1e-4, atol=1e-4, equal_nan=True), f.name
        else:
            assert torch.equal(x.cpu(), y.cpu()), f.name


def test_plan_has_the_promised_fields(pairs):
    plan = analyze(pairs[0][0], pairs[1][0])
    for name in PLAN_FIELDS:
        assert hasattr(plan, name)
    assert plan.grid == (14, 14)
    assert plan.align_mask.dtype == plan.edge_mask.dtype == plan.reuse_mask.dtype == torch.bool
    assert plan.source_index.dtype == torch.long
    assert plan.shift.shape == (2,)


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_batched_equals_looped(pairs, preset):
    config = FrequencyConfig.preset(preset)
    batched = analyze(*pairs, config)
    assert batched.batch_size == 9
    for b in range(9):
        assert_plans_equal(batched[b], analyze(pairs[0][b], pairs[1][b], config))


def test_layouts_agree(pairs):
    prev, cur = pairs[0][0], pairs[1][0]
    luma = torch.tensor([0.299, 0.587, 0.114]).view(3, 1, 1)
    prev_l, cur_l = (prev * luma).sum(0), (cur * luma).sum(0)
    reference = analyze(prev, cur)
    assert_plans_equal(analyze(prev_l, cur_l), reference)
    assert_plans_equal(analyze(prev_l[None], cur_l[None]), reference)
    assert_plans_equal(analyze(prev.double(), cur.double()), reference)
    prev_u8, cur_u8 = (prev * 255).round().to(torch.uint8), (cur * 255).round().to(torch.uint8)
    assert analyze(prev_u8, cur_u8).shift.tolist() == reference.shift.tolist()


def test_non_square_frames(office):
    prev, cur = office.frame(30, size=(448, 336)), office.frame(31, size=(448, 336))
    plan = analyze(prev, cur)
    assert plan.grid == (12, 16)
    assert plan.source_index.max() < 12 * 16


@pytest.mark.parametrize(
    ("prev_shape", "cur_shape", "message"),
    [
        ((3, 390, 392), (3, 390, 392), "not a multiple of the block size"),
        ((3, 392, 392), (3, 364, 392), "same layout and size"),
        ((5, 392, 392), (5, 392, 392), r"\(B, 1, H, W\)"),
        ((392,), (392,), "2, 3 or 4 dimensions"),
        ((2, 4, 392, 392), (2, 4, 392, 392), r"\(B, 3, H, W\)"),
    ],
)
def test_bad_input_is_a_clear_error(prev_shape, cur_shape, message):
    with pytest.raises(ValueError, match=message):
        analyze(torch.rand(prev_shape), torch.rand(cur_shape))


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_a_frame_spectrum_in_a_frames_place_gives_the_same_plan_bit_for_bit(pairs, preset):
    config = FrequencyConfig.preset(preset)
    prev, cur = pairs
    for k in range(prev.shape[0]):
        from_frames = analyze(prev[k], cur[k], config)
        kept = analyze(frame_spectrum(prev[k], config), frame_spectrum(cur[k], config), config)
        for f in fields(FrequencyPlan):
            x, y = getattr(from_frames, f.name), getattr(kept, f.name)
            assert (x is None and y is None) or torch.equal(x, y), f.name
    batched = analyze(frame_spectrum(prev, config), cur, config)
    assert torch.equal(batched.reuse_mask, analyze(prev, cur, config).reuse_mask)


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_the_plan_is_the_same_bits_at_any_thread_count(pairs, preset):
    """A reduction over a whole frame split between threads rounds otherwise: a server at one
    thread and a loop at two planned one step apart before the frame sums ran row by row."""
    config, (prev, cur) = FrequencyConfig.preset(preset), pairs
    threads = torch.get_num_threads()
    try:
        plans = []
        for count in (1, 3):
            torch.set_num_threads(count)
            plans.append([analyze(prev[k], cur[k], config) for k in range(3)])
    finally:
        torch.set_num_threads(threads)
    for one, three in zip(*plans, strict=True):
        for f in fields(FrequencyPlan):
            x, y = getattr(one, f.name), getattr(three, f.name)
            assert (x is None and y is None) or torch.equal(x, y), f.name


def test_a_frame_spectrum_made_under_other_settings_is_refused(pairs):
    prev, cur = pairs
    paper = frame_spectrum(prev[0], FrequencyConfig.paper())
    with pytest.raises(ValueError, match="other settings"):
        analyze(paper, cur[0], FrequencyConfig.default())
    with pytest.raises(ValueError, match="one batched, one not"):
        analyze(frame_spectrum(prev), cur[0])
    with pytest.raises(ValueError, match="without energies"):
        analyze(prev[0], frame_spectrum(cur[0], energy=False))
    plain = analyze(frame_spectrum(prev[0], energy=False), cur[0])  # a previous frame needs none
    assert torch.equal(plain.reuse_mask, analyze(prev[0], cur[0]).reuse_mask)


def test_bad_config_is_a_clear_error():
    with pytest.raises(ValueError, match="alpha_min"):
        FrequencyConfig(alpha_min=0.6, alpha_max=0.5)
    with pytest.raises(ValueError, match="unknown preset"):
        FrequencyConfig.preset("fast")
    with pytest.raises(ValueError, match="window"):
        FrequencyConfig(window="gauss")  # type: ignore[arg-type]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available")
def test_cuda_matches_cpu(pairs):
    cpu = analyze(*pairs)
    gpu = analyze(pairs[0].cuda(), pairs[1].cuda())
    assert gpu.reuse_mask.is_cuda
    assert_plans_equal(gpu, cpu)
