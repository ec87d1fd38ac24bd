"""InternNav's own loop: text that changes between steps, follow-up turns, FlashAttention-style
models and InternNav's generate arguments (tiny random model, fp32)."""

from __future__ import annotations

import random
import warnings

import pytest
import torch
from prompt_helpers import inputs_for
from transformers import Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401
from freqcache_hf.checkpoints import random_weight_settings
from freqcache_hf.models.backends import backend
from freqcache_hf.prompts import InternNavPrompts, internnav_messages
from freqcache_hf.testing import SetTheMargin

INSTRUCTION = "Walk along the corridor and stop at the second door on the left."
GEN = {"max_new_tokens": 3, "do_sample": False, "output_logits": True, "return_dict_in_generate": True}
# What InternNav's evaluator passes to every System-2 call.
INTERNNAV_GEN = {
    "max_new_tokens": 128, "do_sample": False, "use_cache": True, "past_key_values": None,
    "return_dict_in_generate": True,
}  # fmt: skip


def load(tiny_model_dir, config=None, **kwargs):
    return Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir,
        cache_strategy="freqcache",
        freqcache_config=random_weight_settings("freqcache", config),
        **kwargs,
    ).eval()


def internnav_episode(processor, frames, steps: int, max_history: int = 3, seed: int = 0):
    """Per step: (prompt builder, images, processor inputs) as InternNav's System 2 builds them."""
    prompts = InternNavPrompts(INSTRUCTION, num_history=max_history, seed=seed)
    episode = []
    for t in range(steps):
        messages, images = prompts.step(frames.image(3 * t))
        episode.append((prompts, images, inputs_for(processor, messages, images)))
    return episode


def max_logit_difference(a, b) -> float:
    return max((x - y).abs().max().item() for x, y in zip(a.logits, b.logits, strict=True))


def test_changing_words_before_the_frame_keep_the_history(frames, processor, tiny_model_dir):
    model = load(tiny_model_dir)
    for step, (_, images, inputs) in enumerate(internnav_episode(processor, frames, 6, max_history=8)):
        model.generate(**inputs, **GEN)
        record = model.freqcache.last_step
        assert record.full_recompute == ("first step" if step == 0 else None)
        if step:
            # Every history frame was in the last prompt: none is recomputed.
            assert all(image.source in ("exact", "last prompt") for image in record.images[:-1])
            assert record.images[-1].source == "strategy"
            assert record.n_reused >= 196 * (len(images) - 1)


def test_with_nothing_approximated_the_loop_equals_stock(frames, processor, stock_model, tiny_model_dir):
    model = load(tiny_model_dir, {"alpha_min": 0.0, "alpha_max": 0.0})
    model.freqcache.reuse_history = False
    for _, _, inputs in internnav_episode(processor, frames, 5):
        expected = stock_model.generate(**inputs, **GEN)
        got = model.generate(**inputs, **GEN)
        assert torch.equal(got.sequences, expected.sequences)
        assert max_logit_difference(got, expected) < 1e-5


def test_another_instruction_restarts(frames, processor, tiny_model_dir, stock_model):
    model = load(tiny_model_dir)
    for _, _, inputs in internnav_episode(processor, frames, 3):
        model.generate(**inputs, **GEN)
    messages = internnav_messages("Turn around and go back to the kitchen.", 0, random.Random(1))
    inputs = inputs_for(processor, messages, [frames.image(9)])
    got = model.generate(**inputs, **GEN)
    record = model.freqcache.last_step
    assert record.full_recompute == "text changed" and record.n_reused == 0
    assert max_logit_difference(got, stock_model.generate(**inputs, **GEN)) < 1e-5


def test_a_follow_up_turn_reuses_everything_before_it_exactly(frames, processor, stock_model, tiny_model_dir):
    # Nothing approximated at the earlier steps either, so that the follow-up must equal stock.
    model = load(tiny_model_dir, {"alpha_min": 0.0, "alpha_max": 0.0})
    model.freqcache.reuse_history = False
    episode = internnav_episode(processor, frames, 3)
    for _, _, inputs in episode:
        output = model.generate(**inputs, **GEN)
    prompts, images, inputs = episode[-1]
    answer = processor.decode(output.sequences[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True)
    follow_up = inputs_for(processor, *prompts.follow_up(answer, frames.image(33)))
    got = model.generate(**follow_up, **GEN)
    record = model.freqcache.last_step
    assert record.follow_up and record.full_recompute is None
    assert record.n_prefix_reused >= inputs["input_ids"].shape[1]  # the whole last prompt, and more
    assert record.n_recomputed == record.n_prompt - 1 - record.n_prefix_reused
    assert [image.source for image in record.images] == ["exact"] * len(images) + [None]
    expected = stock_model.generate(**follow_up, **GEN)
    assert torch.equal(got.sequences, expected.sequences)
    assert max_logit_difference(got, expected) < 1e-5

    # The next step is planned against the forward frame, not the look-down view.
    model.generate(**inputs_for(processor, *prompts.step(frames.image(9))), **GEN)
    record = model.freqcache.last_step
    assert not record.follow_up and record.full_recompute is None
    assert record.images[-1].source == "strategy" and not record.flushed


def test_a_follow_up_over_approximated_kv_is_checked_and_falls_back_to_stock(frames, processor, stock_model,
                                                                             tiny_model_dir):  # fmt: skip
    """A follow-up reuses the last prompt exactly, but that prompt's moved history frames are
    approximate (depth 1 and more): a near tie there fires the margin check like any reuse, and
    the answer is stock's."""
    from transformers import LogitsProcessorList

    model = load(tiny_model_dir, {"min_answer_margin": 0.5})
    sure = {**GEN, "logits_processor": LogitsProcessorList([SetTheMargin(5.0)])}
    episode = internnav_episode(processor, frames, 3)
    for _, _, inputs in episode:
        output = model.generate(**inputs, **sure)
    assert model.freqcache.last_step.images[0].depth > 0  # moved: not stock's own K/V
    prompts, _, inputs = episode[-1]
    answer = processor.decode(output.sequences[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True)
    follow_up = inputs_for(processor, *prompts.follow_up(answer, frames.image(33)))
    tied = {**GEN, "logits_processor": LogitsProcessorList([SetTheMargin(0.0)])}
    got = model.generate(**follow_up, **tied)
    record = model.freqcache.last_step
    assert record.answer_margin == 0.0 and "low margin" in record.recomputed
    expected = stock_model.generate(**follow_up, **tied)
    assert torch.equal(got.sequences, expected.sequences)
    assert max_logit_difference(got, expected) < 1e-5


def causal_without_a_mask(module, query, key, value, attention_mask, **kwargs):
    """A stand-in for FlashAttention-2's contract: no mask is read; queries are aligned to the end
    of the keys (bottom-right causal), or see everything where ``is_causal=False`` (vision)."""
    from transformers.integrations.sdpa_attention import sdpa_attention_forward

    causal_without_a_mask.calls += 1
    q_len, kv_len = query.shape[2], key.shape[2]
    causal = kwargs.pop("is_causal", None) is not False
    allowed = torch.ones(q_len, kv_len, dtype=torch.bool, device=query.device)
    if causal:
        allowed = torch.arange(kv_len, device=query.device)[None] <= torch.arange(q_len, device=query.device)[
            :, None
        ] + (kv_len - q_len)
    return sdpa_attention_forward(module, query, key, value, allowed[None, None], is_causal=False, **kwargs)


@pytest.fixture
def flash_like_attention():
    from transformers import AttentionInterface

    AttentionInterface.register("maskless_causal", causal_without_a_mask)
    causal_without_a_mask.calls = 0
    yield "maskless_causal"


@pytest.mark.skipif(backend().line == "4.51", reason="Transformers 4.51's Qwen2.5-VL picks attention classes by "
                    "name, so no stand-in can be registered; FlashAttention-2 itself needs a GPU")  # fmt: skip
def test_a_flash_attention_model_works_with_the_cache(frames, processor, tiny_model_dir, flash_like_attention):
    # With nothing approximated: equal to stock. With reuse (recomputed positions scattered among
    # reused ones, which a mask-less causal kernel cannot express): equal to the same strategy on
    # an SDPA model, since the engine's own prefill runs SDPA with its explicit mask.
    stock = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir).eval()
    exact = load(tiny_model_dir, {"alpha_min": 0.0, "alpha_max": 0.0}, attn_implementation=flash_like_attention)
    exact.freqcache.reuse_history = False
    reusing = load(tiny_model_dir, attn_implementation=flash_like_attention)
    reference = load(tiny_model_dir)
    assert reusing.config._attn_implementation == flash_like_attention
    for _, _, inputs in internnav_episode(processor, frames, 4):
        calls = causal_without_a_mask.calls
        got = exact.generate(**inputs, **GEN)
        assert causal_without_a_mask.calls > calls  # the stock decode kept the model's attention
        expected = stock.generate(**inputs, **GEN)
        assert torch.equal(got.sequences, expected.sequences)
        assert max_logit_difference(got, expected) < 1e-5
        assert max_logit_difference(reusing.generate(**inputs, **GEN), reference.generate(**inputs, **GEN)) < 1e-5
    assert reusing.freqcache.last_step.n_reused > 196  # history moved, so recomputation is scattered


@pytest.mark.parametrize("extra", [{}, {"output_scores": True, "output_logits": True}])
def test_internnav_generate_arguments_behave_as_stock(frames, processor, stock_model, tiny_model_dir, extra):
    model = load(tiny_model_dir, {"alpha_min": 0.0, "alpha_max": 0.0})
    model.freqcache.reuse_history = False
    for _, _, inputs in internnav_episode(processor, frames, 2):
        with warnings.catch_warnings(record=True) as stock_warnings:
            warnings.simplefilter("always")
            expected = stock_model.generate(**inputs, **INTERNNAV_GEN, **extra)
        with warnings.catch_warnings(record=True) as ours:
            warnings.simplefilter("always")
            got = model.generate(**inputs, **INTERNNAV_GEN, **extra)
        assert not [str(w.message) for w in ours if str(w.message) not in {str(s.message) for s in stock_warnings}]
        assert type(got) is type(expected)
        assert torch.equal(got.sequences, expected.sequences)
        for name in extra:
            field = name.removeprefix("output_")
            assert len(getattr(got, field)) == len(getattr(expected, field))
            pairs = zip(getattr(got, field), getattr(expected, field), strict=True)
            assert max((a - b).abs().max().item() for a, b in pairs) < 1e-5
