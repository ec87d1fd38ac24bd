"""The `analyze` entry point: layouts, batching, devices and bad input."""

from __future__ import annotations

from dataclasses import fields

import pytest
import torch

from freqcache_hf.frequency import FrequencyConfig, FrequencyPlan, analyze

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
