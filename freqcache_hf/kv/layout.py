"""The layout of a prompt: its tokens, positions, and where its images sit."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass(frozen=True)
class ImageSpan:
    """One image's visual tokens: ``length = h * w`` positions from ``start``, row-major; ``key``
    is the picture's identity (equal keys: the same pixels)."""

    start: int
    grid: tuple[int, int]
    key: tuple = ()

    @property
    def length(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def end(self) -> int:
        return self.start + self.length


@dataclass
class PromptLayout:
    """Token ids ``(L,)``, M-RoPE position ids ``(3, L)`` and image spans of one token sequence
    (a prompt, or a prompt followed by tokens generated for it)."""

    input_ids: torch.Tensor
    position_ids: torch.Tensor
    images: list[ImageSpan] = field(default_factory=list)

    @property
    def length(self) -> int:
        return int(self.input_ids.shape[0])

    @property
    def n_visual(self) -> int:
        return sum(span.length for span in self.images)

    def truncate(self, length: int) -> PromptLayout:
        """The first ``length`` positions (images that end after them are dropped)."""
        images = [span for span in self.images if span.end <= length]
        return PromptLayout(self.input_ids[:length], self.position_ids[:, :length], images)

    def extend(self, input_ids: torch.Tensor) -> PromptLayout:
        """This sequence followed by text tokens ``input_ids`` (generated ones), whose M-RoPE
        positions continue one by one from the last position, as the stock decode places them."""
        start = int(self.position_ids[:, -1].max()) + 1
        steps = torch.arange(input_ids.shape[0], device=self.position_ids.device) + start
        positions = torch.cat([self.position_ids, steps.expand(3, -1).to(self.position_ids.dtype)], dim=1)
        return PromptLayout(torch.cat([self.input_ids, input_ids.to(self.input_ids.device)]), positions, self.images)


def find_images(
    input_ids: torch.Tensor, image_token_id: int, grids: list[tuple[int, int]], keys: list[tuple] | None = None
) -> list[ImageSpan]:
    """Image spans from the runs of image placeholder tokens, checked against the grids."""
    is_image = (input_ids == image_token_id).to(torch.int8)
    edges = torch.diff(torch.cat([is_image.new_zeros(1), is_image, is_image.new_zeros(1)]))
    starts = torch.nonzero(edges == 1).flatten().tolist()
    ends = torch.nonzero(edges == -1).flatten().tolist()
    if len(starts) != len(grids):
        raise ValueError(f"the prompt has {len(starts)} image runs but image_grid_thw describes {len(grids)} images")
    keys = keys if keys is not None else [()] * len(grids)
    spans = []
    for start, end, grid, key in zip(starts, ends, grids, keys, strict=True):
        if end - start != grid[0] * grid[1]:
            raise ValueError(f"an image run of {end - start} tokens does not match its grid {grid}")
        spans.append(ImageSpan(start=start, grid=grid, key=key))
    return spans
