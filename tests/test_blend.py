"""The blend (cache setting ``blend_share``): reused K/V computed in another context corrected
as CacheBlend does, checked against stock Transformers (fp32, tiny random model)."""

from __future__ import annotations

import functools

import pytest
import torch
from transformers import Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401
from freqcache_hf.checkpoints import random_weight_settings
from freqcache_hf.kv.config import CacheConfig
from freqcache_hf.kv.engine import Decoder, blend_first_layer, blend_rest, most_deviating
from freqcache_hf.models.backends import backend
from freqcache_hf.prompts import InternNavPrompts

INSTRUCTION = "Walk along the corridor and stop at the second door on the left."
GEN = {"max_new_tokens": 3, "do_sample": False, "output_logits": True, "return_dict_in_generate": True}


def load(model_dir, **cache):
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        model_dir, cache_strategy="freqcache", freqcache_config=random_weight_settings("freqcache", None)
    ).eval()
    model.freqcache.configure(**cache)
    return model


@pytest.fixture(scope="module")
def deep(policy_model_dir):
    """The policy's architecture (4 layers, random weights): a blend needs a third layer to save work."""
    from transformers import AutoProcessor

    stock = Qwen2_5_VLForConditionalGeneration.from_pretrained(policy_model_dir).eval()
    assert len(backend().text_model(stock).layers) >= 3
    return stock, AutoProcessor.from_pretrained(policy_model_dir)


def episode(processor, frames, steps: int):
    """Processor inputs of InternNav's prompts with up to 3 history frames, on frames 0, 3, 6, ..."""
    prompts = InternNavPrompts(INSTRUCTION, num_history=3, seed=0)
    for t in range(steps):
        messages, images = prompts.step(frames.image(3 * t))
        text = processor.apply_chat_template(messages, add_generation_prompt=True)
        yield processor(text=[text], images=images, return_tensors="pt")


def stock_layers(model, inputs) -> list[tuple[torch.Tensor, torch.Tensor]]:
    with torch.no_grad():
        output = model(**inputs, use_cache=True)
    return backend().cache_kv(backend().output_cache(output))


@pytest.mark.parametrize("share", [-0.1, 1.5, "all"])
def test_a_bad_blend_share_is_a_one_line_error(share):
    with pytest.raises(ValueError, match="cache setting blend_share"):
        CacheConfig(blend_share=share)


def test_blend_is_off_by_default(tiny_model_dir):
    assert CacheConfig().blend_share is None and load(tiny_model_dir).freqcache.config.blend_share is None


def test_share_1_recomputes_every_reuse_after_the_exact_prefix_and_equals_stock(
    frames, processor, stock_model, tiny_model_dir
):
    model = load(tiny_model_dir, blend_share=1.0)
    blended = 0
    for inputs in episode(processor, frames, 6):
        got = model.generate(**inputs, **GEN)
        expected = stock_model.generate(**inputs, **GEN)
        assert torch.equal(got.sequences, expected.sequences)
        assert max((a - b).abs().max().item() for a, b in zip(got.logits, expected.logits, strict=True)) < 1e-4
        record = model.freqcache.last_step
        assert all(image.source == "exact" or image.n_reused == 0 for image in record.images)
        blended += record.recomputed.get("blend", 0)
    assert blended > 0  # moved frames were found, then recomputed by the blend


def test_share_1_equals_stock_on_a_deeper_model(frames, deep, policy_model_dir):
    stock_model, processor = deep
    model = load(policy_model_dir, blend_share=1.0)
    for inputs in episode(processor, frames, 4):
        got = model.generate(**inputs, **GEN)
        expected = stock_model.generate(**inputs, **GEN)
        assert torch.equal(got.sequences, expected.sequences)
        assert max((a - b).abs().max().item() for a, b in zip(got.logits, expected.logits, strict=True)) < 1e-4
    assert model.freqcache.last_step.recomputed.get("blend", 0) > 0


def test_share_0_makes_the_first_two_layers_exact_and_reuses_the_rest(frames, deep, policy_model_dir):
    # Every position's first layer K/V are exact; the blend computes the second layer's of the
    # reused positions in this prompt, so they are exact too; from the third layer on the reused
    # positions keep the K/V computed in another prompt (else nothing would be saved).
    stock_model, processor = deep
    model = load(policy_model_dir, blend_share=0.0)
    for inputs in episode(processor, frames, 5):
        model.generate(**inputs, **GEN)
    record = model.freqcache.last_step
    assert record.recomputed.get("blend", 0) == 0
    moved = [image for image in record.images if image.source in ("last prompt", "store")]
    assert moved and all(image.n_blended == image.n_reused for image in moved)
    session = model.freqcache.sessions["default"]
    n_prefill = session.prompt_length - 1
    reference = stock_layers(stock_model, inputs)
    for layer in (0, 1):
        for ours, stock in zip(session.kv[layer], reference[layer], strict=True):
            torch.testing.assert_close(ours[:, :, :n_prefill], stock[:, :, :n_prefill], atol=1e-4, rtol=1e-4)
    span = session.cached.images[record.images.index(moved[0])]
    deviation = (session.kv[2][1][:, :, span.start : span.end] - reference[2][1][:, :, span.start : span.end]).abs()
    assert deviation.max() > 1e-3


def test_the_positions_whose_second_layer_moved_most_are_recomputed(deep):
    # Every cached K/V is stock's but position 7's from the second layer on: the blend must pick
    # it among the reused positions and leave all layers equal to stock's.
    stock_model, processor = deep
    text_model = backend().text_model(stock_model)
    ids = processor.tokenizer("Walk along the corridor to the second door and stop there.", return_tensors="pt")
    ids = ids["input_ids"]
    length = ids.shape[1]
    positions = torch.arange(length)[None].expand(3, -1)
    with torch.no_grad():
        embeds = text_model.embed_tokens(ids)
        output = text_model(inputs_embeds=embeds, position_ids=positions[:, None], use_cache=True)
        stock = backend().cache_kv(backend().output_cache(output))
        buffers = [(keys.clone(), values.clone()) for keys, values in stock]
        for keys, values in buffers[1:]:
            keys[:, :, 7] += 3.0
            values[:, :, 7] -= 3.0
        recompute, approximate = torch.arange(0, 3), torch.arange(3, length)
        decoder = Decoder(text_model, functools.partial(backend().rotary, stock_model))
        blend = blend_first_layer(decoder, embeds, positions, recompute, approximate, buffers)
        selected = most_deviating(approximate, blend.deviation, 1 / approximate.numel())
        blend_rest(decoder, blend, recompute, selected, buffers)
    assert selected.tolist() == [7]
    for (keys, values), (stock_keys, stock_values) in zip(buffers, stock, strict=True):
        torch.testing.assert_close(keys, stock_keys, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(values, stock_values, atol=1e-5, rtol=1e-4)
