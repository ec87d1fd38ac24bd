"""The prompt's pixels as FreqCache reads them: the image processor's normalisation, its patches
undone back into frames (what the strategy analyses), and each image's identity (its key).

Nothing here imports Transformers."""

from __future__ import annotations

import functools
import itertools
import json
from pathlib import Path
from typing import Any

import torch

# Qwen2-VL's image processor normalises with OpenAI CLIP's statistics unless configured otherwise.
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def normalisation(checkpoint: str | Path | None) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """image_mean / image_std of the checkpoint's image processor (``processor_config.json`` in
    Transformers 5, ``preprocessor_config.json`` before), CLIP's when neither is there."""
    if checkpoint is not None:
        for name, section in (("processor_config.json", "image_processor"), ("preprocessor_config.json", None)):
            path = Path(checkpoint) / name
            if path.is_file():
                values = json.loads(path.read_text())
                values = values.get(section, {}) if section else values
                if "image_mean" in values:
                    return tuple(values["image_mean"]), tuple(values.get("image_std", CLIP_STD))
    return CLIP_MEAN, CLIP_STD


def frames_from_pixel_values(
    pixel_values: torch.Tensor,
    image_grid_thw: torch.Tensor,
    vision: Any,
    mean: tuple[float, ...],
    std: tuple[float, ...],
) -> list[torch.Tensor]:
    """Undo the Qwen2-VL image processor: each image as ``(3, H, W)`` in [0, 1], as resized.

    The processor cuts the normalised image into patches and orders them as
    (t, h/m, w/m, m, m, channel, temporal, p, p); this inverts that permutation. ``vision``: the
    model's vision config (``patch_size``, ``spatial_merge_size``, ``temporal_patch_size``);
    ``mean``, ``std``: the image processor's normalisation.
    """
    patch_size, merge_size = vision.patch_size, vision.spatial_merge_size
    temporal_patch_size = vision.temporal_patch_size
    frames = []
    offset = 0
    mean_t = torch.tensor(mean, device=pixel_values.device).view(3, 1, 1)
    std_t = torch.tensor(std, device=pixel_values.device).view(3, 1, 1)
    for t, h, w in image_grid_thw.tolist():
        count = t * h * w
        patches = pixel_values[offset : offset + count]
        offset += count
        patches = patches.reshape(
            t, h // merge_size, w // merge_size, merge_size, merge_size, 3, temporal_patch_size, patch_size, patch_size
        )
        # The first temporal copy of the first frame only: a still image repeats it.
        patches = patches[0, :, :, :, :, :, 0].float()
        image = patches.permute(4, 0, 2, 5, 1, 3, 6).reshape(3, h * patch_size, w * patch_size)
        frames.append(torch.addcmul(mean_t, image, std_t).clamp_(0.0, 1.0))
    return frames


def image_slices(pixel_values: torch.Tensor, image_grid_thw: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Each image's rows of ``pixel_values`` with its (t, h, w) patch grid."""
    counts = image_grid_thw.prod(-1).tolist()
    return list(zip(torch.split(pixel_values, counts), image_grid_thw, strict=True))


def image_keys(pixel_values: torch.Tensor, image_grid_thw: torch.Tensor) -> list[tuple]:
    """Each image's identity from its processed pixels: its (t, h, w) grid and two sums of its
    pixels' bit patterns wrapping in 32 bits, with fixed pseudo-random odd weights: every value
    weighted by its patch's weight times its column's (a bilinear form, which a swap of values
    between patches or columns changes), and each column's sum over the patches weighted by
    the column. Equal pixels give equal keys wherever the image sits in a prompt; one changed
    pixel always changes the key, several change it except with negligible probability. One
    pass over the pixels per run of same-sized images (a robot's prompt: one run of up to nine)."""
    grids = image_grid_thw.tolist()
    counts = [t * h * w for t, h, w in grids]
    rows = pixel_values.reshape(pixel_values.shape[0], -1)
    if rows.shape[0] != sum(counts):
        raise ValueError(f"pixel_values has {rows.shape[0]} patches but image_grid_thw describes {sum(counts)}")
    bits = rows.view(torch.int32) if rows.element_size() == 4 else rows.float().view(torch.int32)
    sums: list[tuple[int, int]] = []
    start = 0
    for count, run in itertools.groupby(counts):
        images = len(list(run))
        block = bits[start : start + images * count].view(images, count, -1)
        patch_weights, column_weights = _weights(count, block.shape[2], str(bits.device))
        over_patches = _over_patches(block, patch_weights, integer_matmul=bits.device.type == "cpu")
        pair = (over_patches * column_weights).sum(2, dtype=torch.int32)
        sums += map(tuple, pair.tolist())
        start += images * count
    return [(*grid, *pair) for grid, pair in zip(grids, sums, strict=True)]


def _over_patches(block: torch.Tensor, patch_weights: torch.Tensor, integer_matmul: bool) -> torch.Tensor:
    """``(images, 2, columns)``: each column's sum over the patches of ``block`` ``(images,
    patches, columns)``, weighted by ``patch_weights`` ``(2, patches)`` (a row of weights, a
    row of ones). Integer sums wrap, so either way gives the same bits: one integer product
    that reads the pixels once (CPU), or a weighted sum and a plain one (CUDA has no integer
    matmul)."""
    if integer_matmul:
        return patch_weights @ block
    weighted = (block * patch_weights[0, :, None]).sum(1, dtype=torch.int32)
    return torch.stack([weighted, block.sum(1, dtype=torch.int32)], dim=1)


@functools.lru_cache(maxsize=8)
def _weights(patches: int, columns: int, device: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The keys' fixed odd weights: ``(2, patches)`` (the patches' weights, then ones) and
    ``(columns,)``. Cached: read-only."""
    generator = torch.Generator().manual_seed(20251213)
    odd = torch.randint(0, 2**30, (patches + columns,), generator=generator, dtype=torch.int32) * 2 + 1
    patch_rows = torch.stack([odd[:patches], torch.ones(patches, dtype=torch.int32)])
    return patch_rows.to(device), odd[patches:].to(device)
