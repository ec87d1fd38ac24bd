"""Frame preparation and global spectra: Eq. 3-2 (amplitude, phase), Eq. 3-3 (Sim_freq).

Every function takes a batch of luminance frames ``(B, H, W)`` in float32 and works on any device.
"""

from __future__ import annotations

import functools
import math
from typing import Literal

import torch

# ITU-R BT.601 luma weights, the ones PIL's "L" mode uses.
_LUMA = (0.299, 0.587, 0.114)


def to_luminance(frames: torch.Tensor) -> tuple[torch.Tensor, bool]:
    """Bring frames into the library's working form: float32 luminance ``(B, H, W)`` in [0, 1].

    Accepted layouts: ``(H, W)`` luminance, ``(C, H, W)`` with C = 1 (luminance) or 3 (RGB), and
    the same batched, ``(B, C, H, W)``. Integer tensors are read as 8-bit (divided by 255).

    Returns:
        The batch and whether the input had a batch dimension.
    """
    if not isinstance(frames, torch.Tensor):
        raise TypeError(f"frames must be a torch.Tensor, got {type(frames).__name__}")
    if frames.ndim == 2:
        frames, batched = frames[None, None], False
    elif frames.ndim == 3:
        if frames.shape[0] not in (1, 3):
            raise ValueError(
                f"a 3-D frame must be (1, H, W) or (3, H, W), got {tuple(frames.shape)}; "
                "pass a batch of luminance frames as (B, 1, H, W)"
            )
        frames, batched = frames[None], False
    elif frames.ndim == 4:
        if frames.shape[1] not in (1, 3):
            raise ValueError(f"a 4-D batch must be (B, 1, H, W) or (B, 3, H, W), got {tuple(frames.shape)}")
        batched = True
    else:
        raise ValueError(f"frames must have 2, 3 or 4 dimensions, got shape {tuple(frames.shape)}")

    frames = frames.to(torch.float32) if frames.dtype.is_floating_point else frames.to(torch.float32) / 255.0
    if frames.shape[1] == 3:
        # One small matrix product: much faster on CPU than three scaled adds.
        weights = torch.tensor(_LUMA, dtype=torch.float32, device=frames.device)
        luminance = torch.tensordot(weights, frames, dims=([0], [1]))
    else:
        luminance = frames[:, 0]
    return luminance, batched


WindowKind = Literal["none", "hann", "tukey"]


@functools.lru_cache(maxsize=16)
def window_2d(
    kind: WindowKind, height: int, width: int, taper: float = 0.5, device: torch.device | str | None = None
) -> torch.Tensor:
    """Separable 2-D window ``(H, W)``. ``hann`` tapers all of each axis; ``tukey`` is flat in the
    middle and tapers ``taper / 2`` of each side with a half cosine, so shifted content keeps
    more weight; ``none`` is all ones. Cached: treat the result as read-only."""
    if kind == "none":
        return torch.ones(height, width, dtype=torch.float32, device=device)
    if kind == "hann":
        wy = torch.hann_window(height, periodic=False, dtype=torch.float32, device=device)
        wx = torch.hann_window(width, periodic=False, dtype=torch.float32, device=device)
    elif kind == "tukey":
        wy, wx = _tukey(height, taper, device), _tukey(width, taper, device)
    else:
        raise ValueError(f"unknown window {kind!r}; choose none, hann or tukey")
    return wy[:, None] * wx[None, :]


def _tukey(length: int, taper: float, device: torch.device | str | None) -> torch.Tensor:
    x = torch.linspace(0.0, 1.0, length, dtype=torch.float64)
    window = torch.ones(length, dtype=torch.float64)
    if taper > 0:
        rising = x < taper / 2
        falling = x > 1 - taper / 2
        window[rising] = 0.5 * (1 + torch.cos(2 * math.pi / taper * (x[rising] - taper / 2)))
        window[falling] = 0.5 * (1 + torch.cos(2 * math.pi / taper * (x[falling] - 1 + taper / 2)))
    return window.to(device=device, dtype=torch.float32)


def downsample(frames: torch.Tensor, scale: int) -> torch.Tensor:
    """Average-pool ``(B, H, W)`` frames by ``scale`` (a crop to multiples of it first)."""
    if scale == 1:
        return frames
    # A sum of strided views (scale^2 of them): several times faster on CPU than a reshaped
    # mean or avg_pool2d, which reduce over strided axes.
    _, height, width = frames.shape
    rows, cols = height // scale * scale, width // scale * scale
    pooled = sum(frames[:, dy:rows:scale, dx:cols:scale] for dy in range(scale) for dx in range(scale))
    return pooled / (scale * scale)


def prepare(frames: torch.Tensor, window: WindowKind, taper: float = 0.5) -> torch.Tensor:
    """Condition frames for a global FFT: with a window, subtract the mean and multiply by it.
    Without one the image border dominates the cross-power spectrum."""
    if window == "none":
        return frames
    height, width = frames.shape[-2:]
    centred = frames - frame_sum(frames, keepdim=True) / (height * width)
    return centred * window_2d(window, height, width, taper, frames.device)


def frame_sum(values: torch.Tensor, keepdim: bool = False) -> torch.Tensor:
    """Sum over the last two axes, row by row and then the rows' sums: each reduction runs whole
    in one thread, so the analysis is the same bits at any torch thread count (one reduction
    over a large frame is split between threads, whose partial sums round differently)."""
    row_sums = values.sum(dim=-1, keepdim=keepdim)  # (..., H, 1), or (..., H)
    return row_sums.sum(dim=-2 if keepdim else -1, keepdim=keepdim)


def spectrum(frames: torch.Tensor) -> torch.Tensor:
    """Complex 2-D spectrum of real frames, one-sided along the last axis (``rfft2``)."""
    return torch.fft.rfft2(frames.contiguous())  # torch 2.6's MKL FFT fails on expanded (stride-0) input


def sim_freq(amp_prev: torch.Tensor, amp_cur: torch.Tensor, width: int, include_dc: bool) -> torch.Tensor:
    """Eq. 3-3: cosine similarity of the two global amplitude spectra, one value per pair ``(B,)``.

    Takes ``rfft2`` amplitudes of frames ``width`` pixels wide; bins are weighted by how often
    they stand in the full spectrum, so the cosine equals that of the full spectra.
    """
    weight = rfft_weights(amp_prev.shape[-2], amp_prev.shape[-1], width, amp_prev.device, include_dc)
    dot = frame_sum(weight * amp_prev * amp_cur)
    norm_prev = frame_sum(weight * amp_prev.square()).sqrt()
    norm_cur = frame_sum(weight * amp_cur.square()).sqrt()
    return dot / (norm_prev * norm_cur).clamp_min(1e-12)


@functools.lru_cache(maxsize=32)
def rfft_weights(
    rows: int, cols: int, width: int, device: torch.device | str | None = None, include_dc: bool = True
) -> torch.Tensor:
    """How many times each bin of an ``rfft2`` spectrum ``(rows, cols)`` stands in the full one;
    0 at DC unless ``include_dc``. Cached: treat the result as read-only.

    Column 0 (and column width/2 for even widths) is its own mirror; every other column also
    stands for its conjugate.
    """
    weight = torch.full((rows, cols), 2.0, dtype=torch.float32, device=device)
    weight[:, 0] = 1.0
    if width % 2 == 0:
        weight[:, -1] = 1.0
    if not include_dc:
        weight[0, 0] = 0.0
    return weight
