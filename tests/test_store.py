"""The episode's frame store and the depth bound: every frame computed once, reuse bounded."""

from __future__ import annotations

import pytest
import torch
from transformers import Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401
from freqcache_hf import FreqCacheError
from freqcache_hf.checkpoints import random_weight_settings
from freqcache_hf.kv.config import CacheConfig
from freqcache_hf.kv.depth import fill_computed, reuse_allowed
from freqcache_hf.kv.store import FrameStore
from freqcache_hf.prompts import InternNavPrompts, sample_history
from freqcache_hf.testing import stock_kv

INSTRUCTION = "Walk along the corridor and stop at the second door on the left."
GEN = {"max_new_tokens": 3, "do_sample": False, "output_logits": True, "return_dict_in_generate": True}
FRAME_TOKENS = 196  # the bundled frames at 392x392


def load(tiny_model_dir, config=None, **store):
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir, cache_strategy="freqcache", freqcache_config=random_weight_settings("freqcache", config)
    ).eval()
    if store:
        model.freqcache.configure(**store)
    return model


def episode(processor, frames, steps: int, max_history: int = 3):
    """Processor inputs of InternNav's prompts, step by step, on frames 0, 3, 6, ..."""
    prompts = InternNavPrompts(INSTRUCTION, num_history=max_history, seed=0)
    for t in range(steps):
        messages, images = prompts.step(frames.image(3 * t))
        text = processor.apply_chat_template(messages, add_generation_prompt=True)
        yield processor(text=[text], images=images, return_tensors="pt")


def max_logit_difference(a, b) -> float:
    return max((x - y).abs().max().item() for x, y in zip(a.logits, b.logits, strict=True))


@pytest.mark.parametrize(
    "settings",
    [{"max_bytes": -1}, {"max_bytes": "1GB"}, {"max_bytes": True}, {"location": "gpu"}, {"max_depth": -1},
     {"max_depth": 1.5}, {"depth_action": "frame"}],
)  # fmt: skip
def test_bad_store_settings_are_one_line_errors(settings, tiny_model_dir):
    with pytest.raises(ValueError, match="cache setting"):
        CacheConfig(**settings)
    model = load(tiny_model_dir)
    with pytest.raises(FreqCacheError, match="cache setting"):
        model.freqcache.configure(**settings)
    with pytest.raises(FreqCacheError, match="unknown setting 'budget' for strategy 'freqcache'"):
        model.freqcache.configure(budget=1)


def kv_of(n_tokens: int, fill: float) -> list[tuple[torch.Tensor, torch.Tensor]]:
    return [(torch.full((1, 2, n_tokens, 4), fill), torch.full((1, 2, n_tokens, 4), -fill)) for _ in range(3)]


def test_the_store_evicts_the_least_recently_used_beyond_its_budget():
    one = 3 * 2 * (2 * 4 * 4 * 4)  # 3 layers, keys and values, 2 heads x 4 tokens x 4 dims, fp32
    store = FrameStore(CacheConfig(max_bytes=2 * one))
    positions, depth = torch.zeros(3, 4, dtype=torch.long), torch.zeros(4, dtype=torch.long)
    for key in ("a", "b"):
        store.put(key, kv_of(4, 1.0), slice(0, 4), positions, depth, (2, 2))
    assert store.nbytes == 2 * one and len(store) == 2
    store.get("a")  # now "b" is the least recently used
    store.put("c", kv_of(6, 2.0), slice(2, 6), torch.arange(18).view(3, 6), torch.arange(6), (2, 2))
    assert "b" not in store and {"a", "c"} <= set(store.entries)
    entry = store.get("c")
    assert entry.kv[0][0].shape == (1, 2, 4, 4) and torch.equal(entry.positions, torch.arange(18).view(3, 6)[:, 2:6])
    assert torch.equal(entry.origin_depth, torch.arange(2, 6))
    store.config = CacheConfig(max_bytes=one)
    store.shrink()
    assert list(store.entries) == ["c"] and store.nbytes == one
    off = FrameStore(CacheConfig(max_bytes=0))
    off.put("a", kv_of(4, 1.0), slice(0, 4), positions, depth, (2, 2))
    assert len(off) == 0 and off.nbytes == 0


@pytest.mark.parametrize("mixed", [False, True])
def test_a_stored_image_is_a_copy_of_its_span_of_every_layer(mixed):
    """One copy for all layers where they are alike, one per tensor where not (a bf16 layer
    among fp32 ones): the same values either way, kept apart from the cache they came from."""
    kv = [(torch.randn(1, 2, 6, 4), torch.randn(1, 2, 6, 4)) for _ in range(3)]
    if mixed:
        kv[1] = (kv[1][0].bfloat16(), kv[1][1].bfloat16())
    expected = [(k[:, :, 2:5].clone(), v[:, :, 2:5].clone()) for k, v in kv]
    store = FrameStore(CacheConfig())
    store.put("a", kv, slice(2, 5), torch.zeros(3, 6, dtype=torch.long), torch.zeros(6, dtype=torch.long), (1, 3))
    for k, v in kv:
        k.fill_(9.0)
        v.fill_(9.0)
    entry = store.get("a")
    kept, wanted = [t for pair in entry.kv for t in pair], [t for pair in expected for t in pair]
    assert all(torch.equal(a, b) and a.dtype == b.dtype for a, b in zip(kept, wanted, strict=True))
    assert entry.nbytes == sum(t.numel() * t.element_size() for t in wanted)


def test_a_computed_position_is_as_deep_as_the_deepest_before_it():
    depth = torch.tensor([0, 2, 0, 1, 0, 3])
    origin = torch.tensor([0, 1, 0, 0, 0, 2])
    computed = torch.tensor([False, False, True, False, True, True])
    fill_computed(depth, origin, computed)
    assert depth.tolist() == [0, 2, 2, 1, 2, 2]
    assert origin.tolist() == [0, 1, 2, 0, 2, 2]
    assert reuse_allowed(torch.tensor([0, 1, 2]), 2).tolist() == [True, True, False]
    assert reuse_allowed(torch.tensor([5]), None).all()


def test_a_frame_that_left_the_history_comes_back_from_the_store(frames, processor, tiny_model_dir):
    # With 3 history frames, frame 2 (t = 2) is history at t = 3, not at t = 4, history again at t = 5.
    assert [2 in sample_history(t, 3) for t in (3, 4, 5)] == [True, False, True]
    model = load(tiny_model_dir)
    for step, inputs in enumerate(episode(processor, frames, 6)):
        model.generate(**inputs, **GEN)
        record = model.freqcache.last_step
        assert record.store_images == min(step + 1, 6) and record.store_bytes > 0
        assert sum(record.image_sources.values()) == len(record.images)
    assert [image.source for image in record.images[:-1]] == ["exact", "store", "last prompt"]
    assert record.image_sources == {"last prompt": 2, "store": 1, "strategy": 1, "recomputed": 0}
    assert record.images[1].vision_cached and record.images[1].n_reused == FRAME_TOKENS


def test_a_stored_frame_matches_recomputation_at_layer_0(frames, processor, stock_model, tiny_model_dir):
    # Layer 0's K/V depend on nothing but the token and its position: frame 2's K/V, computed at
    # t = 2 (nothing reused in the current frame) and moved in from the store at t = 5, must
    # equal what the stock model computes at the new position.
    model = load(tiny_model_dir, {"alpha_min": 0.0, "alpha_max": 0.0})
    for inputs in episode(processor, frames, 6):
        model.generate(**inputs, **GEN)
    session = model.freqcache.sessions["default"]
    assert session.last_step.images[1].source == "store"
    span = session.cached.images[1]
    keys, values = session.kv[0]
    reference_keys, reference_values = stock_kv(stock_model, inputs)
    where = slice(span.start, span.end)
    assert torch.allclose(keys[:, :, where], reference_keys[:, :, where], atol=1e-5)
    assert torch.allclose(values[:, :, where], reference_values[:, :, where], atol=1e-6)


def test_depth_bound_0_approximates_nothing_and_equals_stock(frames, processor, stock_model, tiny_model_dir):
    model = load(tiny_model_dir, max_depth=0)  # the default strategy: it would reuse, the bound says no
    for inputs in episode(processor, frames, 6):
        got = model.generate(**inputs, **GEN)
        expected = stock_model.generate(**inputs, **GEN)
        assert torch.equal(got.sequences, expected.sequences)
        assert max_logit_difference(got, expected) < 1e-5
        record = model.freqcache.last_step
        assert all(image.depth == 0 for image in record.images)
        assert all(image.source == "exact" or image.n_reused == 0 for image in record.images)


def test_the_default_has_no_depth_bound(tiny_model_dir):
    # Chosen on val at 8 history frames with the margin check on (docs/default-preset.md, section 12).
    assert CacheConfig().max_depth is None and load(tiny_model_dir).freqcache.config.max_depth is None


def test_the_depth_bound_holds_over_an_episode(frames, processor, tiny_model_dir):
    unbounded, bounded = load(tiny_model_dir, max_depth=None), load(tiny_model_dir, max_depth=2)
    deepest, reused = 0, 0
    for inputs in episode(processor, frames, 10):
        unbounded.generate(**inputs, **GEN)
        bounded.generate(**inputs, **GEN)
        deepest = max(deepest, *(image.depth for image in unbounded.freqcache.last_step.images))
        assert all(image.depth <= 2 for image in bounded.freqcache.last_step.images)
        reused += bounded.freqcache.last_step.n_reused
    assert deepest > 2  # without the bound the chain grows: each step reads the last one's frame
    assert reused > 0


def test_the_image_action_leaves_recomputed_images_at_the_bound(frames, processor, tiny_model_dir):
    # A recomputed image is as deep as what precedes it, so once the chain reaches the bound,
    # images recomputed for it come out at the bound (what "prompt" avoids).
    model = load(tiny_model_dir, max_depth=2)
    assert model.freqcache.config.depth_action == "image"  # the default (docs/default-preset.md, section 10)
    at_the_bound = 0
    for inputs in episode(processor, frames, 10):
        model.generate(**inputs, **GEN)
        images = model.freqcache.last_step.images
        at_the_bound += sum(image.n_reused == 0 and image.depth == 2 and "depth bound" in image.recomputed
                            for image in images)  # fmt: skip
    assert at_the_bound > 0


def test_the_prompt_action_starts_depths_again_at_0(frames, processor, tiny_model_dir):
    # A step whose reuse would pass the bound recomputes from the first approximate position:
    # every image from there is recomputed at depth 0, and the next step reuses them again.
    model = load(tiny_model_dir, max_depth=2, depth_action="prompt")
    hits, reused_after = 0, 0
    hit_last = False
    for inputs in episode(processor, frames, 12):
        model.generate(**inputs, **GEN)
        record = model.freqcache.last_step
        assert all(image.depth <= 2 for image in record.images)
        if hit_last:
            reused_after += record.n_reused
        hit_last = any("depth bound" in image.recomputed for image in record.images)
        if hit_last:
            hits += 1
            recomputed = [image for image in record.images if image.source != "exact"]
            assert all(image.n_reused == 0 and image.depth == 0 for image in recomputed)
            assert all(image.depth == 0 for image in record.images)
    assert hits > 0 and reused_after > 0


def test_the_store_keeps_to_its_budget_and_0_turns_it_off(frames, processor, tiny_model_dir):
    model = load(tiny_model_dir)
    for inputs in episode(processor, frames, 2):
        model.generate(**inputs, **GEN)
    one_frame = model.freqcache.last_step.store_bytes // 2
    budget = 2 * one_frame
    small, off = load(tiny_model_dir, max_bytes=budget), load(tiny_model_dir, max_bytes=0)
    for inputs in episode(processor, frames, 6):
        small.generate(**inputs, **GEN)
        off.generate(**inputs, **GEN)
        assert small.freqcache.last_step.store_bytes <= budget
        assert off.freqcache.last_step.store_images == off.freqcache.last_step.store_bytes == 0
    assert small.freqcache.last_step.store_images == 2
    # Off: frame 2, not in the last prompt, is recomputed (what the engine did before the store).
    assert [image.source for image in off.freqcache.last_step.images[:-1]] == ["exact", None, "last prompt"]


def test_the_host_location_runs_on_cpu(frames, processor, tiny_model_dir):
    # On a CPU both locations are the same memory, so this checks the setting's plumbing and its
    # answers only; the pinned copies and non-blocking transfers need CUDA (not tested here).
    device, host = load(tiny_model_dir), load(tiny_model_dir, location="host")
    for inputs in episode(processor, frames, 6):
        a, b = device.generate(**inputs, **GEN), host.generate(**inputs, **GEN)
        assert torch.equal(a.sequences, b.sequences)
        assert max_logit_difference(a, b) == 0.0
    entries = host.freqcache.sessions["default"].store.entries.values()
    assert all(k.device.type == "cpu" for entry in entries for k, _ in entry.kv)
    assert host.freqcache.last_step.images[1].source == "store"


def test_reset_empties_the_store_and_keeps_its_settings(frames, processor, tiny_model_dir):
    model = load(tiny_model_dir, max_bytes=10**9)
    for inputs in episode(processor, frames, 2):
        model.generate(**inputs, **GEN)
    model.freqcache.reset("default")
    session = model.freqcache.sessions["default"]
    assert len(session.store) == 0 and session.store.config.max_bytes == 10**9


def test_one_lru_bounds_by_count_or_by_size():
    from freqcache_hf.kv.lru import Lru

    by_count = Lru(2)
    for key in "abc":
        by_count.put(key, key.upper())
    assert list(by_count.entries) == ["b", "c"] and by_count.total == 2
    assert by_count.get("b") == "B" and list(by_count.entries) == ["c", "b"]  # b is now the most recent
    by_size = Lru(5, size=len)
    by_size.put("x", "xxx")
    by_size.put("y", "yy")
    by_size.put("x", "x")  # replacing counts the new size only
    assert by_size.total == 3 and list(by_size.entries) == ["y", "x"]
    by_size.budget = 1
    by_size.shrink()
    assert list(by_size.entries) == ["x"] and by_size.total == 1
