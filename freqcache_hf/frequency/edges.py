"""Module II: block-wise 2-D DCT energy (Eq. 3-4, 3-5) and the refresh mask (Eq. 4-3)."""

from __future__ import annotations

import functools
import math

import torch


def to_blocks(frames: torch.Tensor, block_size: int) -> torch.Tensor:
    """Cut ``(B, H, W)`` frames into ``(B, N, P, P)`` blocks in row-major token order."""
    batch, height, width = frames.shape
    h, w = height // block_size, width // block_size
    blocks = frames.reshape(batch, h, block_size, w, block_size).permute(0, 1, 3, 2, 4)
    return blocks.reshape(batch, h * w, block_size, block_size)


@functools.lru_cache(maxsize=8)
def dct_matrix(size: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Orthonormal DCT-II matrix D, so that D @ X @ D.T is the 2-D DCT of a block X. Cached:
    treat the result as read-only."""
    n = torch.arange(size, dtype=torch.float64)
    k = n[:, None]
    matrix = torch.cos(math.pi * (2 * n[None, :] + 1) * k / (2 * size)) * math.sqrt(2.0 / size)
    matrix[0] /= math.sqrt(2.0)
    return matrix.to(device=device, dtype=torch.float32)


def high_pass_filter(size: int, cutoff: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Eq. 3-4: H(u, v) = 0 where u < cutoff and v < cutoff, 1 elsewhere."""
    keep = torch.ones(size, size, dtype=torch.float32, device=device)
    keep[:cutoff, :cutoff] = 0.0
    return keep


def block_dct_energy(blocks: torch.Tensor, cutoff: int) -> torch.Tensor:
    """Eq. 3-5: E = sum over (u, v) of (H(u, v) * DCT(p)(u, v))^2 for each block ``(B, N)``.

    The orthonormal DCT preserves energy (Parseval), so E is the block's total energy minus that
    of the cutoff x cutoff low-frequency corner, which only the first ``cutoff`` DCT rows produce:
    (cutoff / P)^2 of the work of a full transform, same result. The block mean goes first: it
    only feeds the DC coefficient, which H(u, v) drops anyway, and left in it would make the
    subtraction cancel catastrophically in float32.
    """
    blocks = blocks - blocks.mean(dim=(-2, -1), keepdim=True)
    low_rows = dct_matrix(blocks.shape[-1], blocks.device)[:cutoff]
    low = low_rows @ blocks @ low_rows.T
    total = blocks.square().sum(dim=(-2, -1))
    return (total - low.square().sum(dim=(-2, -1))).clamp_min(0.0)


def block_dct(blocks: torch.Tensor) -> torch.Tensor:
    """The full 2-D DCT-II of each block, D @ X @ D.T."""
    dct = dct_matrix(blocks.shape[-1], blocks.device)
    return dct @ blocks @ dct.T


def refresh_mask(energy: torch.Tensor, edge_lambda: float) -> torch.Tensor:
    """Eq. 4-3: E > mu_E + lambda * sigma_E, with the statistics over each frame's N tokens."""
    mu = energy.mean(dim=-1, keepdim=True)
    sigma = energy.std(dim=-1, keepdim=True, unbiased=False)
    return energy > mu + edge_lambda * sigma
