"""The layout of a prompt: its tokens, positions, and where its images sit."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class ImageSpan:
    """One image's visual tokens: ``length = h * w`` positions from ``start``, row-major."""

    start: int
    grid: tuple[int, int]

    @property
    def length(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def end(self) -> int:
        return self.start + self.length


@dataclass
class PromptLayout:
    """Token ids ``(L,)``, M-RoPE position ids ``(3, L)`` and image spans of one prompt."""

    input_ids: torch.Tensor
    position_ids: torch.Tensor
    images: list[ImageSpan]

    @property
    def length(self) -> int:
        return int(self.input_ids.shape[0])

    @property
    def prefix_length(self) -> int:
        """Positions before the first image: text whose K/V depend on nothing that changes."""
        return self.images[0].start if self.images else self.length

    @property
    def n_visual(self) -> int:
        return sum(span.length for span in self.images)


def find_images(input_ids: torch.Tensor, image_token_id: int, grids: list[tuple[int, int]]) -> list[ImageSpan]:
    """Image spans from the runs of image placeholder tokens, checked against the grids."""
    is_image = (input_ids == image_token_id).to(torch.int8)
    edges = torch.diff(torch.cat([is_image.new_zeros(1), is_image, is_image.new_zeros(1)]))
    starts = torch.nonzero(edges == 1).flatten().tolist()
    ends = torch.nonzero(edges == -1).flatten().tolist()
    if len(starts) != len(grids):
        raise ValueError(f"the prompt has {len(starts)} image runs but image_grid_thw describes {len(grids)} images")
    spans = []
    for start, end, grid in zip(starts, ends, grids, strict=True):
        if end - start != grid[0] * grid[1]:
            raise ValueError(f"an image run of {end - start} tokens does not match its grid {grid}")
        spans.append(ImageSpan(start=start, grid=grid))
    return spans
