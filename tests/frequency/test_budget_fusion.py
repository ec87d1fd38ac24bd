"""Module III (entropy, alpha_t) and the fusion of Alg. 1."""

from __future__ import annotations

import math

import pytest
import torch

from freqcache_hf.frequency import FrequencyConfig, analyze, k_reuse, reuse_budget, select_reused, spectral_entropy

CORRIDOR = [*range(20, 31), *range(185, 196)]  # plain walls and doors
KITCHEN = [*range(155, 161), *range(358, 367)]  # coffee counter, long tables and chairs


def analyse_frames(office, indices, config=None):
    frames = torch.stack([office.frame(i) for i in indices])
    return analyze(frames, frames, config)


def test_kitchen_has_higher_entropy_and_lower_alpha_than_corridor(office):
    corridor = analyse_frames(office, CORRIDOR)
    kitchen = analyse_frames(office, KITCHEN)
    assert kitchen.entropy.min() > corridor.entropy.max()
    assert kitchen.alpha.max() < corridor.alpha.min()
    # The default's calibration makes alpha span most of its range between the two.
    config = FrequencyConfig.default()
    span = config.alpha_max - config.alpha_min
    assert corridor.alpha.max() - kitchen.alpha.min() > 0.5 * span


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_alpha_stays_within_its_bounds(office, preset):
    config = FrequencyConfig.preset(preset)
    plan = analyse_frames(office, range(0, len(office), 4), config)
    assert (plan.alpha >= config.alpha_min - 1e-6).all()
    assert (plan.alpha <= config.alpha_max + 1e-6).all()
    n = plan.n_tokens
    assert torch.equal(plan.k_reuse, torch.floor(plan.alpha * n + 1e-6).long())


def test_budget_formula_limits():
    config = FrequencyConfig.paper()
    # Eq. 4-4 literally: Psi = 0 gives alpha_max, a large Psi gives alpha_min.
    alpha = reuse_budget(torch.tensor([0.0, 50.0]), 1000, config)
    assert alpha.tolist() == pytest.approx([config.alpha_max, config.alpha_min])
    assert k_reuse(torch.tensor([0.5, 0.08]), 196).tolist() == [98, 15]


def test_entropy_of_a_single_frequency_and_of_white_noise():
    height = width = 64
    y = torch.arange(height, dtype=torch.float32)[:, None]
    tone = torch.cos(2 * math.pi * 4 * y / height).expand(height, width).contiguous()
    spec = torch.fft.rfft2(tone[None])
    # Two conjugate bins of equal power: entropy log 2.
    assert spectral_entropy(spec.abs(), width, include_dc=False).item() == pytest.approx(math.log(2), abs=1e-4)
    noise = torch.fft.rfft2(torch.randn(1, height, width, generator=torch.Generator().manual_seed(0)))
    assert spectral_entropy(noise.abs(), width, include_dc=False).item() > 0.9 * math.log(height * width)


def test_reused_set_is_the_lowest_energy_candidates(office):
    frames = torch.stack([office.frame(i) for i in range(0, 120, 3)])
    plan = analyze(frames[:-1], frames[1:])
    for b in range(plan.batch_size):
        p = plan[b]
        candidates = p.align_mask & ~p.edge_mask
        if p.token_change is not None:
            candidates &= p.token_change <= FrequencyConfig.default().token_change_max
        assert p.n_candidates.item() == candidates.sum().item()
        assert not (p.reuse_mask & ~candidates).any()
        expected = 0 if p.flushed else min(p.k_reuse.item(), p.n_candidates.item())
        assert p.n_reused.item() == expected
        if 0 < expected < p.n_candidates.item():
            assert p.energy[p.reuse_mask].max() <= p.energy[candidates & ~p.reuse_mask].min()


def test_select_reused_directly():
    energy = torch.tensor([[5.0, 1.0, 3.0, 2.0, 4.0, 0.5]])
    candidates = torch.tensor([[True, True, True, True, False, False]])
    reused = select_reused(candidates, energy, torch.tensor([2]), torch.tensor([False]))
    assert reused.tolist() == [[False, True, False, True, False, False]]
    everything = select_reused(candidates, energy, torch.tensor([10]), torch.tensor([False]))
    assert everything.tolist() == candidates.tolist()
    flushed = select_reused(candidates, energy, torch.tensor([10]), torch.tensor([True]))
    assert not flushed.any()
