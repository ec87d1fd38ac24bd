"""Module I geometry: phase correlation (Eq. 4-1), token shift, each token's source (Eq. 4-2's
alignment: a token is aligned where its source lies inside the previous grid).

Sign convention used throughout: a shift (dy, dx) means that content at (y, x) in the previous
frame appears at (y + dy, x + dx) in the current one. A camera turning right moves the content
left, dx < 0. The source of current token (i, j) is previous token (i - di, j - dj).
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from freqcache_hf.frequency.spectra import rfft_weights

# Offsets (dy, dx) of the peak and its neighbours: the peak, y - 1, y + 1, x - 1, x + 1.
_NEIGHBOURS = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]])
_TINY = np.float32(1e-12)


def phase_correlation(
    spec_prev: torch.Tensor,
    spec_cur: torch.Tensor,
    width: int,
    subpixel: bool = True,
    lowpass_sigma: float | None = None,
    amplitudes: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 4-1 on ``rfft2`` spectra of conditioned frames (mean removed, windowed).

    The cross-power spectrum is normalised to unit magnitude, so the inverse transform is a
    correlation surface whose peak is 1 for a pure circular shift and near 0 for unrelated frames.
    The paper writes F(prev) * conj(F(cur)), whose peak sits at minus the shift; we conjugate
    the previous frame instead so the peak sits at the shift itself.

    ``lowpass_sigma`` (cycles per pixel) weights the unit cross-power spectrum with a Gaussian:
    motion blur and parallax decorrelate the high frequencies of real frames, whose unit-magnitude
    noise otherwise buries the peak. The surface is rescaled so a pure shift still peaks at 1.
    ``amplitudes``, |F(prev)| and |F(cur)| when the caller has them, save a complex abs.

    Returns:
        ``shift_px`` ``(B, 2)`` as (dy, dx) in pixels, and ``confidence`` ``(B,)``, the peak height.
    """
    amp_prev, amp_cur = amplitudes if amplitudes is not None else (spec_prev.abs(), spec_cur.abs())
    # |F(cur) F(prev)*| = |F(cur)| |F(prev)|, so no abs of the product is needed.
    scale = 1.0 / (amp_prev * amp_cur).clamp_min(1e-12)
    if lowpass_sigma:
        scale = scale * _gaussian_gain(spec_prev.shape[-2], width, lowpass_sigma, str(scale.device))
    cross = spec_cur * spec_prev.conj() * scale
    surface = torch.fft.irfft2(cross, s=(spec_prev.shape[-2], width))
    batch, height, _ = surface.shape

    # The peak and its four circular neighbours, read back in one gather: a handful of numbers
    # a pair, whose arithmetic costs less in NumPy than a tensor operation each (the same
    # float32 operations in the same order, so the same bits).
    flat = surface.reshape(batch, -1)
    peak = flat.argmax(dim=1).cpu().numpy()
    peak = np.stack([peak // width, peak % width], axis=1)  # (B, 2) as (y, x)
    around = (peak[:, None, :] + _NEIGHBOURS) % (height, width)  # (B, 5, 2)
    index = torch.from_numpy(around[..., 0] * width + around[..., 1]).to(surface.device)
    samples = flat.gather(1, index).cpu().numpy()  # the peak, then (minus, plus) along y, then x
    shift = peak.astype(np.float32)
    if subpixel:
        shift = shift + _parabola_offset(samples[:, 1::2], samples[:, :1], samples[:, 2::2])
    # Peaks past the half-way point are negative shifts (the surface is circular).
    size = np.array([height, width], dtype=np.float32)
    shift = np.where(shift > size / 2, shift - size, shift)
    return torch.from_numpy(shift).to(surface.device), torch.from_numpy(samples[:, 0].copy()).to(surface.device)


@functools.lru_cache(maxsize=16)
def _gaussian_gain(height: int, width: int, sigma: float, device: str) -> torch.Tensor:
    """exp(-|f|^2 / (2 sigma^2)) on the ``rfft2`` frequency grid, f in cycles per pixel, divided
    by its full-spectrum mean so that a pure shift still peaks at 1. Cached, read-only."""
    fy = torch.fft.fftfreq(height, device=device)[:, None]
    fx = torch.fft.rfftfreq(width, device=device)[None, :]
    gain = torch.exp(-(fy.square() + fx.square()) / (2.0 * sigma**2))
    return gain / ((rfft_weights(height, gain.shape[1], width, device) * gain).sum() / (height * width))


def _parabola_offset(left: np.ndarray, centre: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Vertex of the parabola through three float32 samples, relative to the centre, in
    [-0.5, 0.5] (0 where the samples do not curve down)."""
    curvature = left - np.float32(2.0) * centre + right
    offset = np.float32(0.5) * (left - right) / np.where(np.abs(curvature) > _TINY, curvature, np.float32(1.0))
    return np.where(curvature < -_TINY, np.clip(offset, np.float32(-0.5), np.float32(0.5)), np.float32(0.0))


def token_shift(shift_px: torch.Tensor, block_size: int) -> torch.Tensor:
    """The nearest whole-token shift ``(B, 2)`` (long) of a pixel shift."""
    return torch.round(shift_px / block_size).to(torch.long)


def source_index(shift: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Flat row-major index ``(B, h, w)`` of each token's source in the previous grid, -1 if none."""
    grids = [_shifted_sources(di, dj, *grid, str(shift.device)) for di, dj in shift.tolist()]
    return torch.stack(grids)


@functools.lru_cache(maxsize=256)
def _shifted_sources(di: int, dj: int, h: int, w: int, device: str) -> torch.Tensor:
    """``source_index`` of one shift (a camera's few shifts recur step after step). Cached:
    ``torch.stack`` copies it."""
    src_i = torch.arange(h, device=device).view(h, 1) - di
    src_j = torch.arange(w, device=device).view(1, w) - dj
    inside = (src_i >= 0) & (src_i < h) & (src_j >= 0) & (src_j < w)
    return torch.where(inside, src_i * w + src_j, torch.full_like(src_i * w + src_j, -1))


def token_change(blocks_prev: torch.Tensor, blocks_cur: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
    """Per-token change against its aligned source block (the optional gate the paper lacks).

    Args:
        blocks_prev, blocks_cur: ``(B, N, p, p)`` luminance blocks in row-major token order.
        source: ``(B, h, w)`` flat source indices, -1 where a token has no source.

    Returns:
        ``(B, h, w)`` mean absolute luminance difference between each block and its source block,
        after removing the mean brightness change over the aligned pairs (auto-exposure changes
        are global); +inf where there is no source.
    """
    batch = blocks_cur.shape[0]
    has_source = source.reshape(batch, -1) >= 0
    gather = source.reshape(batch, -1).clamp_min(0)
    src_blocks = blocks_prev[torch.arange(batch, device=source.device)[:, None], gather]
    difference = blocks_cur - src_blocks
    block_offset = difference.mean(dim=(-2, -1))
    offset = (block_offset * has_source).sum(1) / has_source.sum(1).clamp_min(1)
    change = (difference - offset.view(-1, 1, 1, 1)).abs().mean(dim=(-2, -1))
    change = torch.where(has_source, change, torch.full_like(change, float("inf")))
    return change.view(source.shape)
