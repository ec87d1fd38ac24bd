"""Image identities (``freqcache_hf.pixels.image_keys``): equal pixels give equal keys wherever
the image sits, and the changes a flat-shaded frame makes easy are seen: one value, a swap of
values between patches, a rectangle of changes that keeps every patch's and column's sum."""

from __future__ import annotations

import pytest
import torch

from freqcache_hf.pixels import image_keys

GRID = torch.tensor([[1, 4, 4]])  # 16 patches


def image(seed: int) -> torch.Tensor:
    levels = torch.linspace(-1.8, 2.1, 12)  # a few shading levels, as a simulator's flat colours
    return levels[torch.randint(0, 12, (16, 1176), generator=torch.Generator().manual_seed(seed))]


def key(pixels: torch.Tensor) -> tuple:
    return image_keys(pixels, GRID)[0]


def test_an_image_has_one_key_wherever_it_sits_and_whatever_its_neighbours():
    a, b, c = image(0), image(1), image(2)
    keys = image_keys(torch.cat([a, b, c]), torch.tensor([[1, 4, 4]] * 3))
    assert keys == [key(a), key(b), key(c)] and len(set(keys)) == 3
    assert image_keys(torch.cat([c, a]), torch.tensor([[1, 4, 4]] * 2)) == [key(c), key(a)]
    small = image(3)[:4]
    mixed = image_keys(torch.cat([a, small]), torch.tensor([[1, 4, 4], [1, 2, 2]]))
    assert mixed == [key(a), image_keys(small, torch.tensor([[1, 2, 2]]))[0]]


def test_one_changed_value_changes_the_key():
    a = image(0)
    for patch, column in [(0, 0), (7, 600), (15, 1175)]:
        changed = a.clone()
        changed[patch, column] = torch.nextafter(changed[patch, column], torch.tensor(9.0))
        assert key(changed) != key(a)


@pytest.mark.parametrize("swap", ["within a patch", "between patches"])
def test_changes_that_keep_patch_and_column_sums_change_the_key(swap):
    a = image(0)
    x, y = a[0, 0].item(), a[0, 0].item() + 0.5
    a[0, 0], a[0, 1], a[1, 0], a[1, 1] = x, y, y, x
    b = a.clone()
    if swap == "within a patch":
        b[0, 0], b[0, 1] = a[0, 1], a[0, 0]
    else:  # patch 0's (x, y) and patch 1's (y, x) trade places: every patch and column sum the same
        b[0, :2], b[1, :2] = a[1, :2], a[0, :2]
    assert key(b) != key(a)


def test_bfloat16_pixels_and_a_mismatched_grid():
    a = image(0)
    assert key(a.bfloat16()) == key(a.bfloat16().clone()) != key(image(1).bfloat16())
    with pytest.raises(ValueError, match="17 patches but image_grid_thw describes 16"):
        image_keys(torch.cat([a, a[:1]]), GRID)


def test_the_key_is_the_bilinear_form_and_both_ways_of_summing_give_its_bits():
    from freqcache_hf.pixels import _over_patches, _weights

    pixels = torch.cat([image(0), image(1)])
    bits = pixels.view(torch.int32).view(2, 16, 1176)
    patch_rows, columns = _weights(16, 1176, "cpu")
    # The reference in 64-bit integers, wrapped to 32 bits at the end.
    wide = bits.long()
    bilinear = (wide * patch_rows[0].long()[:, None] * columns.long()).sum((1, 2))
    by_column = (wide.sum(1) * columns.long()).sum(1)
    wrap = [((v + 2**31) % 2**32) - 2**31 for v in torch.stack([bilinear, by_column], 1).flatten().tolist()]
    keys = image_keys(pixels, torch.tensor([[1, 4, 4]] * 2))
    assert [k[3:] for k in keys] == [tuple(wrap[:2]), tuple(wrap[2:])]
    assert torch.equal(_over_patches(bits, patch_rows, True), _over_patches(bits, patch_rows, False))
