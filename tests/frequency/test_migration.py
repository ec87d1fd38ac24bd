"""Module I: token shifts, alignment masks and source indices recovered from known shifts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from freqcache_hf.frequency import FrequencyConfig, analyze

P = 28
SIZE = 392
GRID = SIZE // P


def crop_pair(big: torch.Tensor, dy: int, dx: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Two SIZE x SIZE windows of one image; content moves by (dy, dx) pixels from prev to cur."""
    height, width = big.shape[-2:]
    y0, x0 = (height - SIZE) // 2, (width - SIZE) // 2
    prev = big[:, y0 : y0 + SIZE, x0 : x0 + SIZE]
    cur = big[:, y0 - dy : y0 - dy + SIZE, x0 - dx : x0 - dx + SIZE]
    return prev, cur


def expected_source(di: int, dj: int) -> np.ndarray:
    """Written out token by token, independently of the library's vectorised version."""
    source = np.full((GRID, GRID), -1)
    for i in range(GRID):
        for j in range(GRID):
            si, sj = i - di, j - dj
            if 0 <= si < GRID and 0 <= sj < GRID:
                source[i, j] = si * GRID + sj
    return source


@pytest.fixture(scope="module")
def big_image(office) -> torch.Tensor:
    # One real frame upscaled so that 392-px windows can move by a quarter of their width.
    return office.frame(100, size=(672, 588))


# Whole-block shifts along both axes, both signs, up to 3 tokens (84 px, over a fifth of 392).
WHOLE_SHIFTS = [(0, 1), (0, -1), (0, 3), (0, -3), (1, 0), (-1, 0), (3, 0), (-3, 0), (2, -3), (-3, 2), (3, 3)]


@pytest.mark.parametrize("preset", ["default", "paper"])
@pytest.mark.parametrize(("di", "dj"), WHOLE_SHIFTS)
def test_whole_block_shift_gives_exact_token_shift_mask_and_sources(big_image, preset, di, dj):
    prev, cur = crop_pair(big_image, P * di, P * dj)
    plan = analyze(prev, cur, FrequencyConfig.preset(preset))
    assert plan.shift.tolist() == [di, dj]
    source = expected_source(di, dj)
    assert np.array_equal(plan.source_index.numpy(), source)
    assert np.array_equal(plan.align_mask.numpy(), source >= 0)
    assert torch.allclose(plan.shift_px, torch.tensor([P * di, P * dj], dtype=torch.float32), atol=1.0)


@pytest.mark.parametrize(("di", "dj"), WHOLE_SHIFTS)
def test_whole_block_shift_passes_the_token_gate(big_image, di, dj):
    # Same content, moved: every aligned token matches its source exactly.
    prev, cur = crop_pair(big_image, P * di, P * dj)
    plan = analyze(prev, cur)
    assert not plan.flushed
    assert plan.match_share.item() == pytest.approx(1.0)
    aligned_change = plan.token_change[plan.align_mask]
    assert aligned_change.max().item() < 1e-4


@pytest.mark.parametrize(("dy", "dx"), [(0, 38), (0, -50), (38, 0), (-50, 0), (17, -66), (-10, 10)])
def test_fractional_shift_gives_nearest_token_shift(big_image, dy, dx):
    prev, cur = crop_pair(big_image, dy, dx)
    plan = analyze(prev, cur)
    assert plan.shift.tolist() == [round(dy / P), round(dx / P)]
    assert torch.allclose(plan.shift_px, torch.tensor([dy, dx], dtype=torch.float32), atol=2.0)
    assert np.array_equal(plan.source_index.numpy(), expected_source(round(dy / P), round(dx / P)))


def test_residual_policy_token_gate_judges_each_token(big_image):
    # The documented policy: the nearest token shift is taken and the residual is left to the
    # per-token gate. A 10-px residual makes textured tokens fail it; only tokens whose source
    # block still matches are candidates, and the paper preset ignores the residual altogether.
    config = FrequencyConfig.default()
    exact = analyze(*crop_pair(big_image, 0, 28), config)
    residual = analyze(*crop_pair(big_image, 0, 38), config)
    assert residual.shift.tolist() == exact.shift.tolist() == [0, 1]
    assert residual.match_share < exact.match_share
    passed = residual.align_mask & (residual.token_change <= config.token_change_max)
    candidates = passed & ~residual.edge_mask
    assert residual.n_candidates.item() == candidates.sum().item()
    assert (residual.reuse_mask & ~passed).sum() == 0

    paper = analyze(*crop_pair(big_image, 0, 38), FrequencyConfig.paper())
    assert paper.token_change is None
    assert paper.n_candidates.item() == (paper.align_mask & ~paper.edge_mask).sum().item()


def test_repeated_frame_does_not_flush(office):
    frame = office.frame(50)
    plan = analyze(frame, frame)
    assert not plan.flushed
    assert plan.shift.tolist() == [0, 0]
    assert plan.sim_freq.item() == pytest.approx(1.0, abs=1e-5)
    assert plan.confidence.item() == pytest.approx(1.0, abs=1e-3)
    assert plan.align_mask.all()
    assert plan.n_reused.item() == min(plan.k_reuse.item(), plan.n_candidates.item()) > 0


def test_unrelated_frames_flush(office):
    # A corridor frame against the kitchen counter: a scene cut.
    plan = analyze(office.frame(25), office.frame(157))
    assert plan.flushed
    assert plan.n_reused.item() == 0
    assert not plan.reuse_mask.any()


def test_the_scene_cut_keeps_its_own_threshold(office):
    # The default's candidate gate is loose (token_change_max 0.3); counted at that threshold the
    # same scene cut would pass for a step, so the cut counts at cut_change_max (0.08).
    config = FrequencyConfig.default()
    assert config.token_change_max > config.cut_change_max
    assert not analyze(office.frame(25), office.frame(157), config.replace(cut_change_max=0.3)).flushed


@pytest.mark.slow
def test_flush_rates_on_the_walk(office):
    # Measured rates of the default preset (docs/default-preset.md): frames 150 apart, in other
    # parts of the office, nearly always flush; consecutive steps (every 3rd frame) rarely do.
    frames = torch.stack([office.frame(i) for i in range(len(office))])
    far = torch.arange(0, len(office) - 150)
    near = torch.arange(0, len(office) - 3, 3)
    far_rate = analyze(frames[far], frames[far + 150]).flushed.float().mean().item()
    near_rate = analyze(frames[near], frames[near + 3]).flushed.float().mean().item()
    assert far_rate >= 0.85
    assert near_rate <= 0.2


def test_shift_sign_follows_camera_yaw(office):
    # At 1-frame steps phase correlation tracks the pose-derived yaw shift (sign included).
    idx = torch.arange(0, len(office) - 1)
    frames = torch.stack([office.frame(i) for i in range(len(office))])
    plan = analyze(frames[idx], frames[idx + 1])
    truth = np.array([office.yaw_shift_px(i, i + 1) for i in idx.tolist()])
    estimate = plan.shift_px[:, 1].numpy()
    assert np.corrcoef(estimate, truth)[0, 1] > 0.9
    assert np.median(np.abs(estimate - truth)) < P / 2


def test_paper_sim_freq_never_reaches_tau_mig(office):
    # DESIGN.md section 4: with the DC term, tau_mig = 0.12 cannot fire on real frames.
    frames = torch.stack([office.frame(i) for i in range(0, len(office), 3)])
    plan = analyze(frames[:-1], frames[1:], FrequencyConfig.paper())
    assert plan.sim_freq.min().item() > 0.5
    assert not plan.flushed.any()


def test_source_index_of_kept_shifts_is_a_fresh_tensor_each_time():
    from freqcache_hf.frequency.migration import source_index

    shift = torch.tensor([[1, -2], [0, 0], [9, 9]])
    first = source_index(shift, (4, 5))
    assert first[1].flatten().tolist() == list(range(20)) and bool((first[2] == -1).all())
    assert first[0, 1, 0].item() == 0 * 5 + 2 and first[0, 0].eq(-1).all()  # row 0 has no source row
    first.fill_(7)
    assert torch.equal(source_index(shift, (4, 5))[1].flatten(), torch.arange(20))
