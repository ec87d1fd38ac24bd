"""Module II: block DCT energy, the high-pass filter and the refresh mask."""

from __future__ import annotations

import math

import pytest
import torch

from freqcache_hf.frequency import FrequencyConfig, analyze, block_dct, block_dct_energy, dct_matrix, high_pass_filter

P = 28


def test_dct_matrix_is_orthonormal_and_matches_the_definition():
    d = dct_matrix(8).double()
    assert torch.allclose(d @ d.T, torch.eye(8, dtype=torch.float64), atol=1e-6)
    # DCT-II of a block computed straight from the cosine sum.
    x = torch.rand(8, 8, dtype=torch.float64)
    n = torch.arange(8, dtype=torch.float64)
    direct = torch.zeros(8, 8, dtype=torch.float64)
    for u in range(8):
        for v in range(8):
            cu = math.sqrt(1 / 8) if u == 0 else math.sqrt(2 / 8)
            cv = math.sqrt(1 / 8) if v == 0 else math.sqrt(2 / 8)
            basis = torch.cos(math.pi * (2 * n[:, None] + 1) * u / 16) * torch.cos(
                math.pi * (2 * n[None, :] + 1) * v / 16
            )
            direct[u, v] = cu * cv * (x * basis).sum()
    assert torch.allclose(block_dct(x[None, None].float())[0, 0].double(), direct, atol=1e-5)


def test_energy_equals_eq_3_5_on_the_full_transform():
    blocks = torch.rand(2, 5, P, P)
    cutoff = max(1, P // 4)
    full = block_dct(blocks)
    expected = (full * high_pass_filter(P, cutoff)).square().sum(dim=(-2, -1))
    assert torch.allclose(block_dct_energy(blocks, cutoff), expected, rtol=1e-4, atol=1e-4)


def test_high_pass_filter_zeroes_the_low_quadrant():
    h = high_pass_filter(P, 7)
    assert h[:7, :7].sum() == 0
    assert h.sum() == P * P - 49


def test_flat_blocks_have_no_energy():
    assert torch.allclose(block_dct_energy(torch.full((1, 3, P, P), 0.4), 7), torch.zeros(1, 3), atol=1e-6)


@pytest.mark.parametrize("column", [0, 5, 13])
def test_one_sharp_vertical_edge_marks_its_column(column):
    frame = torch.full((392, 392), 0.2)
    frame[:, column * P + 11 :] = 0.8  # the step lies inside token column `column`
    plan = analyze(frame, frame)
    expected = torch.zeros(14, 14, dtype=torch.bool)
    expected[:, column] = True
    assert torch.equal(plan.edge_mask, expected)
    assert not plan.reuse_mask[:, column].any()


def test_refresh_mask_follows_lambda():
    frame = torch.rand(392, 392)
    config = FrequencyConfig.default()
    loose = analyze(frame, frame, config.replace(edge_lambda=-10.0)).edge_mask
    strict = analyze(frame, frame, config.replace(edge_lambda=10.0)).edge_mask
    plan = analyze(frame, frame, config)
    e = plan.energy
    assert torch.equal(plan.edge_mask, e > e.mean() + config.edge_lambda * e.std(unbiased=False))
    assert loose.all() and not strict.any()
