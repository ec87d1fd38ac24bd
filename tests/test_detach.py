"""A patch that comes off: detach() restores the stock generate, attached() holds it for a block."""

from __future__ import annotations

import pytest
import torch
from transformers import Qwen2_5_VLForConditionalGeneration

import freqcache_hf
from freqcache_hf import FreqCacheError
from freqcache_hf.testing.internvla import InternVLAN1Shaped, save_tiny_internvla


def inputs_of(processor, frame):
    messages = [{"role": "user", "content": [{"type": "text", "text": "Walk to the door."}, {"type": "image"}]}]
    prompt = processor.apply_chat_template(messages, add_generation_prompt=True)
    return processor(text=[prompt], images=[frame], return_tensors="pt")


def test_detach_gives_the_model_its_own_generate_back(tiny_model_dir, processor, frames, stock_model):
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="freqcache").eval()
    assert "generate" in vars(model)
    model.freqcache.detach()
    assert "generate" not in vars(model) and not hasattr(model, "freqcache")
    assert model.generate.__func__ is type(model).generate
    inputs = inputs_of(processor, frames.image(0))
    expected = stock_model.generate(**inputs, max_new_tokens=3, do_sample=False)
    assert torch.equal(model.generate(**inputs, max_new_tokens=3, do_sample=False), expected)


def test_attached_holds_for_the_block_only_even_when_it_raises(stock_model, processor, frames):
    inputs = inputs_of(processor, frames.image(0))
    with freqcache_hf.attached(stock_model, "freqcache") as controller:
        stock_model.generate(**inputs, max_new_tokens=2)
        assert stock_model.freqcache is controller and controller.last_step is not None
    assert not hasattr(stock_model, "freqcache") and "generate" not in vars(stock_model)
    with pytest.raises(RuntimeError, match="inside"), freqcache_hf.attached(stock_model):
        raise RuntimeError("inside")
    assert not hasattr(stock_model, "freqcache") and "generate" not in vars(stock_model)


def test_attaching_twice_is_refused(tiny_model_dir):
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="freqcache")
    with pytest.raises(FreqCacheError, match="already has a FreqCache controller"), freqcache_hf.attached(model):
        pass
    model.freqcache.detach()
    with freqcache_hf.attached(model, "visual") as controller:
        assert controller.strategy_name == "visual"


def test_detach_restores_the_latent_pass(tmp_path):
    path = save_tiny_internvla(tmp_path / "internvla", n_query=2)
    model = InternVLAN1Shaped.from_pretrained(path, cache_strategy="freqcache")
    assert "generate_latents" in vars(model)
    model.freqcache.detach()
    assert "generate_latents" not in vars(model)
    assert model.generate_latents.__func__ is InternVLAN1Shaped.generate_latents


def test_the_stock_arm_detaches_too(tiny_model_dir):
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="none")
    model.freqcache.detach()
    assert not hasattr(model, "freqcache")
