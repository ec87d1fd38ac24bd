"""Position-wise baselines: no migration, no edges, no adaptive budget.

``naive-freq`` is the paper's naive frequency baseline: per-patch FFT amplitude similarity at
the same position against a fixed threshold, reusing every patch above it (static reuse).
``visual`` is VLA-Cache-style visual-domain caching: per-patch pixel cosine similarity at the same
position, a threshold, and at most the top-k most similar patches. Their defaults are ours (the
paper gives no values for its baseline); pass ``threshold`` / ``top_k`` to change them.
"""

from __future__ import annotations

import torch

from freqcache_hf.frequency import block_amplitude_similarity, block_pixel_similarity, to_blocks, to_luminance
from freqcache_hf.selection.base import ReuseStrategy, TokenPlan


def _grid(frame: torch.Tensor, block: int) -> tuple[int, int]:
    height, width = frame.shape[-2:]
    if height % block or width % block:
        raise ValueError(f"frame size {height}x{width} is not a multiple of the block size {block}")
    return height // block, width // block


def _check_similarity_threshold(strategy: str, what: str, threshold: float) -> None:
    """Both baselines compare non-negative vectors, so their cosine lies in [0, 1]: a threshold
    above 1 would never let a token through."""
    if not 0.0 <= threshold <= 1.0:
        raise ValueError(
            f"threshold of strategy {strategy!r} is {what} of non-negative values, in [0, 1]; {threshold} "
            + ("would reuse nothing" if threshold > 1 else "is below its range")
        )


def _position_wise(similarity: torch.Tensor, grid: tuple[int, int], reuse: torch.Tensor) -> TokenPlan:
    h, w = grid
    source = torch.arange(h * w, device=similarity.device).view(h, w)
    return TokenPlan(reuse_mask=reuse.view(h, w), source_index=source, flushed=False,
                     stats={"mean_similarity": float(similarity.mean())})  # fmt: skip


class NaiveFreqStrategy(ReuseStrategy):
    """Reuse every token whose 28x28 block's FFT amplitude matches the same block before."""

    name = "naive-freq"

    def __init__(self, threshold: float = 0.95, block_size: int = 28) -> None:
        _check_similarity_threshold(self.name, "an amplitude cosine", threshold)
        self.threshold, self.block_size = threshold, block_size

    def plan(self, prev_frame: torch.Tensor, cur_frame: torch.Tensor) -> TokenPlan:
        grid = _grid(cur_frame, self.block_size)
        prev_l, _ = to_luminance(prev_frame)
        cur_l, _ = to_luminance(cur_frame)
        similarity = block_amplitude_similarity(to_blocks(prev_l, self.block_size), to_blocks(cur_l, self.block_size))[
            0
        ]
        return _position_wise(similarity, grid, similarity >= self.threshold)


class VisualStrategy(ReuseStrategy):
    """Reuse the ``top_k`` most similar tokens (pixel cosine at the same position) above ``threshold``."""

    name = "visual"

    def __init__(self, threshold: float = 0.99, top_k: float = 0.5, block_size: int = 28) -> None:
        _check_similarity_threshold(self.name, "a pixel cosine", threshold)
        if not 0.0 <= top_k <= 1.0:
            raise ValueError(f"top_k of strategy 'visual' is a share of the tokens in [0, 1], got {top_k}")
        self.threshold, self.top_k, self.block_size = threshold, top_k, block_size

    def plan(self, prev_frame: torch.Tensor, cur_frame: torch.Tensor) -> TokenPlan:
        grid = _grid(cur_frame, self.block_size)
        blocks = [self._rgb_blocks(frame) for frame in (prev_frame, cur_frame)]
        similarity = block_pixel_similarity(*blocks)[0]
        k = int(self.top_k * similarity.numel())
        keyed = torch.where(similarity >= self.threshold, similarity, torch.full_like(similarity, -2.0))
        order = torch.argsort(keyed, descending=True, stable=True)[:k]
        reuse = torch.zeros_like(similarity, dtype=torch.bool)
        reuse[order] = keyed[order] >= self.threshold
        return _position_wise(similarity, grid, reuse)

    def _rgb_blocks(self, frame: torch.Tensor) -> torch.Tensor:
        """``(1, N, 3, P, P)`` blocks of a ``(3, H, W)`` frame, row-major."""
        channels = [to_blocks(frame[None, c].float(), self.block_size) for c in range(frame.shape[0])]
        return torch.stack(channels, dim=2)
