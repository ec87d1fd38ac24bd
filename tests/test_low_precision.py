"""The engine in bf16 and fp16 (InternNav loads every model in bf16): stock equality with nothing
reused, moved keys within the dtype's rounding, and no drift over a hundred moves."""

from __future__ import annotations

import pytest
import torch
from prompt_helpers import inputs_for
from transformers import Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401
from freqcache_hf.checkpoints import random_weight_settings
from freqcache_hf.models.backends import backend
from freqcache_hf.prompts import InternNavPrompts
from freqcache_hf.testing import stock_kv

INSTRUCTION = "Walk along the corridor and stop at the second door on the left."
GEN = {"max_new_tokens": 3, "do_sample": False, "return_dict_in_generate": True, "output_logits": True}
DTYPES = [torch.bfloat16, torch.float16]
LAST_MOVE = 98  # 98 % 5 == 3: see messages_with_a_moving_image
# The largest relative error of a key after one rotation in the dtype (measured: bf16 0.6-1.3 %,
# fp16 0.1-0.2 %); moved step by step from the last prompt, 98 moves reach 20 % and 2.4 %.
ONE_ROTATION = {torch.bfloat16: 0.02, torch.float16: 0.005}


RANDOM_WEIGHTS = random_weight_settings("freqcache", None)


def load(tiny_model_dir, dtype, **kwargs):
    return Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir, **{backend().dtype_keyword: dtype}, **kwargs
    ).eval()


def relative_error(got: torch.Tensor, expected: torch.Tensor) -> float:
    return float((got.detach().float() - expected.detach().float()).abs().max() / expected.detach().float().abs().max())


@pytest.mark.parametrize("dtype", DTYPES)
def test_with_nothing_approximated_the_tokens_are_stocks(tiny_model_dir, processor, frames, dtype):
    stock = load(tiny_model_dir, dtype)
    model = load(tiny_model_dir, dtype, cache_strategy="freqcache", freqcache_config=RANDOM_WEIGHTS)
    model.freqcache.configure(max_depth=0)  # the exact prefix only
    prompts = InternNavPrompts(INSTRUCTION, num_history=3, seed=0)
    for t in range(5):
        inputs = inputs_for(processor, *prompts.step(frames.image(3 * t)))
        got, expected = model.generate(**inputs, **GEN), stock.generate(**inputs, **GEN)
        assert torch.equal(got.sequences, expected.sequences)
        # Same math, other kernels (the engine's SDPA over an explicit mask): the dtype's rounding apart.
        assert max(relative_error(a, b) for a, b in zip(got.logits, expected.logits, strict=True)) < 0.05


def messages_with_a_moving_image(step: int) -> list[dict]:
    """A fixed image behind text whose length changes every step, then the current frame: the fixed
    image moves at every step while its pixels stay the same."""
    words = "go on " * (1 + step % 5)
    content = [{"type": "text", "text": f"{INSTRUCTION} {words}"}, {"type": "image"},
               {"type": "text", "text": "Now you see"}, {"type": "image"}]  # fmt: skip
    return [{"role": "user", "content": content}]


@pytest.mark.parametrize("dtype", DTYPES)
def test_a_moved_image_keeps_its_keys_through_a_hundred_moves(tiny_model_dir, processor, frames, dtype):
    # Layer 0's keys depend on nothing but the token and its position, so the moved image's keys
    # can be compared with the stock model's at its new position, after one move and after 98
    # (where the image sits 2 words' tokens further than where its K/V were computed, not 1 as
    # after the first move: another rotation, not a repeat of a position seen before).
    stock = load(tiny_model_dir, dtype)
    model = load(tiny_model_dir, dtype, cache_strategy="freqcache", freqcache_config=RANDOM_WEIGHTS)
    fixed = frames.image(33)
    errors = []
    for step in range(LAST_MOVE + 1):
        inputs = inputs_for(processor, messages_with_a_moving_image(step), [fixed, frames.image(3 * (step % 11))])
        model.generate(**inputs, max_new_tokens=1)
        session = model.freqcache.sessions["default"]
        if step in (1, LAST_MOVE):
            assert session.last_step.images[0].source == "last prompt"
            span = session.cached.images[0]
            where = slice(span.start, span.end)
            reference, _ = stock_kv(stock, inputs)
            errors.append(relative_error(session.kv[0][0][:, :, where], reference[:, :, where]))
    one_move, many_moves = errors
    assert 0 < one_move < ONE_ROTATION[dtype]  # within the dtype's rounding of a rotation
    assert 0 < many_moves < ONE_ROTATION[dtype]  # rotated once from where it was computed: no drift
