"""InternVLA-N1-style multi-frame prompts: history sampling, vision cache, history K/V moved by re-rotation."""

from __future__ import annotations

import pytest
import torch
from transformers import Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401
from freqcache_hf.checkpoints import random_weight_settings
from freqcache_hf.models.backends import backend
from freqcache_hf.prompts import navigation_messages, sample_history
from freqcache_hf.testing import stock_kv

INSTRUCTION = "Walk along the corridor and stop at the second door on the left."
GEN = {"max_new_tokens": 3, "do_sample": False, "output_logits": True, "return_dict_in_generate": True}


def episode_inputs(processor, frames, steps: int, max_history: int = 3, stride: int = 3):
    """Per step: the processor inputs of an InternVLA-N1 prompt with sampled history frames."""
    images = [frames.image(stride * t) for t in range(steps)]
    per_step = []
    for t in range(steps):
        history = [images[i] for i in sample_history(t, max_history)]
        messages = navigation_messages(INSTRUCTION, "internvla-n1", n_history=len(history))
        text = processor.apply_chat_template(messages, add_generation_prompt=True)
        per_step.append(processor(text=[text], images=[*history, images[t]], return_tensors="pt"))
    return per_step


def load(tiny_model_dir, config=None):
    return Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir, cache_strategy="freqcache", freqcache_config=random_weight_settings("freqcache", config)
    ).eval()


def test_history_is_sampled_like_internnav():
    assert sample_history(0) == []
    assert sample_history(3) == [0, 1, 2]
    assert sample_history(9) == [0, 1, 2, 3, 4, 5, 6, 8]
    assert sample_history(100) == [0, 14, 28, 42, 56, 70, 84, 99]
    assert len(sample_history(500)) == 8


def test_prompt_has_the_history_and_the_current_frame(processor):
    text = processor.apply_chat_template(
        navigation_messages("Go.", "internvla-n1", n_history=3), add_generation_prompt=True
    )
    assert text.count("<|image_pad|>") == 4
    assert "historical observations" in text and "current observation" in text
    no_history = processor.apply_chat_template(navigation_messages("Go.", "internvla-n1"), add_generation_prompt=True)
    assert no_history.count("<|image_pad|>") == 1 and "historical" not in no_history
    with pytest.raises(ValueError, match="internvla-n1"):
        navigation_messages("Go.", "qwen", n_history=2)


def test_with_reuse_disabled_equals_stock(frames, processor, stock_model, tiny_model_dir):
    model = load(tiny_model_dir, {"alpha_min": 0.0, "alpha_max": 0.0})
    model.freqcache.reuse_history = False
    for inputs in episode_inputs(processor, frames, 6):
        expected = stock_model.generate(**inputs, **GEN)
        got = model.generate(**inputs, **GEN)
        assert torch.equal(got.sequences, expected.sequences)
        assert max((a - b).abs().max().item() for a, b in zip(got.logits, expected.logits, strict=True)) < 1e-5
        # Only the exact prefix is reused (frame 0 stays first in the history): nothing approximated.
        assert all(image.source == "exact" or image.n_reused == 0 for image in model.freqcache.last_step.images)


def test_history_frames_reuse_their_kv_and_statistics_add_up(frames, processor, tiny_model_dir):
    model = load(tiny_model_dir)
    shown_before: set[int] = set()
    for step, inputs in enumerate(episode_inputs(processor, frames, 8)):
        model.generate(**inputs, **GEN)
        record = model.freqcache.last_step
        assert record.n_tokens == sum(image.n_tokens for image in record.images) == 196 * len(record.images)
        assert record.n_reused == sum(image.n_reused for image in record.images)
        assert [image.role for image in record.images] == ["history"] * (len(record.images) - 1) + ["current"]
        history = sample_history(step, 3)
        if step >= 1:  # step 1: the history sentence appears beside the first history frame
            assert record.full_recompute is None
            for frame, image in zip(history, record.images[:-1], strict=True):
                # A history frame that was in the last prompt (history or current) keeps its K/V:
                # exactly while everything before it is unchanged, else moved by re-rotation. One
                # that was not comes from the session's frame store: every frame was computed once.
                in_last = frame in shown_before
                assert image.source in (("exact", "last prompt") if in_last else ("store",))
                assert image.n_reused == 196
                assert image.vision_cached  # every history frame was seen at an earlier step
            assert record.images[0].source == ("exact" if step >= 2 else "last prompt")
            assert not record.images[-1].vision_cached
        shown_before = {*history, step}
    assert record.n_reused >= 196


def test_a_moved_history_frame_matches_recomputation_at_layer_0(frames, processor, stock_model, tiny_model_dir):
    # Step 3 shows frames 0, 1, 2 as history; frame 2 was the current frame of step 2, one slot
    # earlier in the prompt and 12 positions before. Its layer-0 K/V, moved by re-rotation, must
    # equal what the stock model computes at the new position (layer 0 depends on nothing but the
    # token and its position). The current frame reuses nothing here, so that frame 2's K/V were
    # computed, not themselves reused from frame 1, at step 2.
    steps = episode_inputs(processor, frames, 4)
    model = load(tiny_model_dir, {"alpha_min": 0.0, "alpha_max": 0.0})
    for inputs in steps[:3]:
        model.generate(**inputs, **GEN)
    before = model.freqcache.sessions["default"].cached.images[-1]
    model.generate(**steps[3], **GEN)
    session = model.freqcache.sessions["default"]
    moved = session.cached.images[2]
    assert session.last_step.images[2].source == "last prompt"
    assert moved.start != before.start  # it really moved
    reference_keys, reference_values = stock_kv(stock_model, steps[3])
    keys, values = session.kv[0]
    positions = slice(moved.start, moved.end)
    assert torch.allclose(keys[:, :, positions], reference_keys[:, :, positions], atol=1e-5)
    assert torch.allclose(values[:, :, positions], reference_values[:, :, positions], atol=1e-6)


def test_vision_features_are_computed_once_per_frame(frames, processor, tiny_model_dir, monkeypatch):
    model = load(tiny_model_dir)
    seen: list[int] = []
    original = backend().image_features

    def counted(model, pixel_values, image_grid_thw):
        seen.append(len(image_grid_thw))
        return original(model, pixel_values, image_grid_thw)

    monkeypatch.setattr(backend(), "image_features", counted)
    for inputs in episode_inputs(processor, frames, 6):
        model.generate(**inputs, max_new_tokens=1)
    assert seen == [1, 1, 1, 1, 1, 1]  # only each step's new current frame goes through the tower
