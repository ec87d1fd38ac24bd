"""Per-patch, position-wise similarities: the paper's naive frequency baseline and a visual one."""

from __future__ import annotations

import torch


def block_amplitude_similarity(blocks_prev: torch.Tensor, blocks_cur: torch.Tensor) -> torch.Tensor:
    """Cosine similarity ``(B, N)`` of each block's 2-D FFT amplitude spectrum with the block at
    the same position in the previous frame (the paper's naive baseline; DC included)."""
    a_prev = torch.fft.rfft2(blocks_prev).abs().flatten(-2)
    a_cur = torch.fft.rfft2(blocks_cur).abs().flatten(-2)
    return torch.nn.functional.cosine_similarity(a_prev, a_cur, dim=-1, eps=1e-12)


def block_pixel_similarity(blocks_prev: torch.Tensor, blocks_cur: torch.Tensor) -> torch.Tensor:
    """Cosine similarity ``(B, N)`` of each block's raw pixel vector (all channels) with the block
    at the same position in the previous frame (VLA-Cache-style visual matching).

    Args:
        blocks_prev, blocks_cur: ``(B, N, ...)`` blocks, any trailing shape.
    """
    return torch.nn.functional.cosine_similarity(blocks_prev.flatten(2), blocks_cur.flatten(2), dim=-1, eps=1e-12)
