"""Invariants of the KV reuse engine against stock Transformers (fp32, tiny random model)."""

from __future__ import annotations

import functools
import gc
import warnings

import pytest
import torch
from transformers import Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401  (installs cache_strategy)
from freqcache_hf.checkpoints import random_weight_settings
from freqcache_hf.kv import rotate
from freqcache_hf.models.backends import backend
from freqcache_hf.testing import stock_kv

INSTRUCTION = "Walk down the corridor and stop at the second door."
NOTHING_REUSED = {"alpha_min": 0.0, "alpha_max": 0.0}
EVERYTHING_REUSED = {"alpha_min": 1.0, "alpha_max": 1.0, "edge_lambda": 1e9}
GEN = {"max_new_tokens": 4, "do_sample": False, "output_logits": True, "return_dict_in_generate": True}


def prompt(processor, image, instruction=INSTRUCTION):
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": instruction}]}]
    text = processor.apply_chat_template(messages, add_generation_prompt=True)
    return processor(text=[text], images=[image], return_tensors="pt")


def load(tiny_model_dir, config=None, strategy="freqcache"):
    return Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir, cache_strategy=strategy, freqcache_config=random_weight_settings(strategy, config)
    ).eval()


def max_logit_difference(a, b) -> float:
    return max((x - y).abs().max().item() for x, y in zip(a.logits, b.logits, strict=True))


def test_nothing_reused_equals_stock_over_an_episode(frames, processor, stock_model, tiny_model_dir):
    model = load(tiny_model_dir, NOTHING_REUSED)
    for step, index in enumerate(range(0, 24, 3)):
        inputs = prompt(processor, frames.image(index))
        expected = stock_model.generate(**inputs, **GEN)
        got = model.generate(**inputs, **GEN)
        assert torch.equal(got.sequences, expected.sequences)
        assert max_logit_difference(got, expected) < 1e-5
        record = model.freqcache.last_step
        assert record.step == step and record.n_reused == 0 and record.n_tokens == 196
        assert record.full_recompute == ("first step" if step == 0 else None)


def test_same_prompt_again_is_reused_exactly_and_equals_stock(frames, processor, stock_model, tiny_model_dir):
    model = load(tiny_model_dir, EVERYTHING_REUSED)
    inputs = prompt(processor, frames.image(30))
    expected = stock_model.generate(**inputs, **GEN)
    for step in range(3):
        got = model.generate(**inputs, **GEN)
        record = model.freqcache.last_step
        assert torch.equal(got.sequences, expected.sequences)
        assert max_logit_difference(got, expected) < 1e-5
        if step:
            # The same tokens and the same picture: every prefill position is the cached one.
            assert record.n_reused == record.n_tokens == 196
            assert record.n_prefix_reused == record.n_prompt - 1 and record.n_recomputed == 0
            assert record.images[0].source == "exact"


def conjunction_prompt(processor, image, words):
    """The image after a phrase that changes between steps, as InternNav's prompt has it."""
    content = [{"type": "text", "text": f"{INSTRUCTION} {words}"}, {"type": "image"}, {"type": "text", "text": "."}]
    text = processor.apply_chat_template([{"role": "user", "content": content}], add_generation_prompt=True)
    return processor(text=[text], images=[image], return_tensors="pt")


def test_strategy_reuse_after_changed_text_matches_recomputation_at_layer_0(
    frames, processor, stock_model, tiny_model_dir
):
    # The same frame after a longer phrase: every token is reused through the strategy and moved
    # by the phrase's length. Layer 0 depends on nothing but the token and its position, so its
    # moved K/V must equal what the stock model computes there.
    model = load(tiny_model_dir, EVERYTHING_REUSED)
    model.generate(**conjunction_prompt(processor, frames.image(30), "you can see"), **GEN)
    inputs = conjunction_prompt(processor, frames.image(30), "in front of you is")
    model.generate(**inputs, **GEN)
    record = model.freqcache.last_step
    assert record.full_recompute is None and record.images[0].source == "strategy"
    assert record.n_reused == 196 and record.shift == (0, 0)
    session = model.freqcache.sessions["default"]
    span = session.cached.images[0]
    assert span.start > session.cached.truncate(record.n_prefix_reused).length  # it really moved
    reference_keys, reference_values = stock_kv(stock_model, inputs)
    keys, values = session.kv[0]
    positions = slice(span.start, span.end)
    assert torch.allclose(keys[:, :, positions], reference_keys[:, :, positions], atol=1e-5)
    assert torch.allclose(values[:, :, positions], reference_values[:, :, positions], atol=1e-6)


def test_migrated_tokens_take_their_source(frames, processor, tiny_model_dir):
    # A crop moving right by one token: reused tokens come from the column to their left.
    big = frames.image(30, size=(672, 588))
    model = load(tiny_model_dir, EVERYTHING_REUSED)
    for dx in (0, 28):
        model.generate(**prompt(processor, big.crop((140 - dx, 98, 532 - dx, 490))), **GEN)
    record = model.freqcache.last_step
    assert record.shift == (0, 1)
    assert record.n_reused == 14 * 13  # the entering column has no source


def test_rerotated_key_equals_key_computed_at_the_new_position(stock_model):
    text_model = backend().text_model(stock_model)
    attn = text_model.layers[0].self_attn
    generator = torch.Generator().manual_seed(0)
    n = 50
    hidden = torch.randn(1, n, text_model.config.hidden_size, generator=generator)
    keys = attn.k_proj(text_model.layers[0].input_layernorm(hidden)).view(1, n, -1, attn.head_dim).transpose(1, 2)
    position = torch.randint(0, 500, (3, n), generator=generator)
    delta = torch.randint(-40, 40, (3, n), generator=generator)

    def rope(at):
        return rotate(keys, *backend().rotary(stock_model, keys, at))

    assert torch.allclose(rotate(rope(position), *backend().rotary(stock_model, keys, delta)), rope(position + delta),
                          atol=1e-5)  # fmt: skip


def test_prefill_flops_fall_in_proportion_to_recomputed_tokens(frames, processor, tiny_model_dir):
    model = load(tiny_model_dir, EVERYTHING_REUSED)
    inputs = prompt(processor, frames.image(30))
    with model.freqcache.counting_flops():
        model.generate(**inputs, **GEN)
        full = model.freqcache.last_step
        model.generate(**inputs, **GEN)
        partial = model.freqcache.last_step
    assert partial.n_recomputed < full.n_recomputed / 5
    assert partial.prefill_flops / full.prefill_flops == pytest.approx(
        partial.n_recomputed / full.n_recomputed, rel=0.05
    )
    model.generate(**inputs, **GEN)
    assert model.freqcache.last_step.prefill_flops is None  # counted inside the block only


def test_interleaved_sessions_equal_each_alone(frames, processor, tiny_model_dir):
    config = {"alpha_max": 0.9}
    episodes = {"a": [prompt(processor, frames.image(i)) for i in (0, 3, 6, 9)],
                "b": [prompt(processor, frames.image(i)) for i in (24, 27, 30, 33)]}  # fmt: skip
    shared = load(tiny_model_dir, config)
    interleaved = {"a": [], "b": []}
    for step in range(4):
        for name in ("a", "b"):
            with shared.freqcache.session(name):
                interleaved[name].append(shared.generate(**episodes[name][step], **GEN))
    for name in ("a", "b"):
        alone = load(tiny_model_dir, config)
        for step in range(4):
            result = alone.generate(**episodes[name][step], **GEN)
            assert torch.equal(result.sequences, interleaved[name][step].sequences)
            assert max_logit_difference(result, interleaved[name][step]) == 0.0
    assert shared.freqcache.sessions["a"].steps == 4


def live_tensor_bytes() -> tuple[int, int]:
    gc.collect()
    with warnings.catch_warnings():  # isinstance on every object trips torch's deprecated-alias warnings
        warnings.simplefilter("ignore")
        tensors = [obj for obj in gc.get_objects() if isinstance(obj, torch.Tensor)]
    return len(tensors), sum(t.untyped_storage().nbytes() for t in tensors)


@pytest.mark.slow
def test_a_long_episode_does_not_grow_memory(frames, processor, tiny_model_dir):
    model = load(tiny_model_dir, {"alpha_max": 0.9})
    frames = [prompt(processor, frames.image(i)) for i in range(0, 30, 3)]
    gen = {"max_new_tokens": 1, "do_sample": False}
    counts = {}
    for step in range(300):
        model.generate(**frames[step % len(frames)], **gen)
        if step in (19, 299):
            counts[step] = live_tensor_bytes()
    assert counts[299][0] <= counts[19][0]
    assert counts[299][1] <= counts[19][1] * 1.01


def test_another_instruction_after_the_image_keeps_the_image(frames, processor, tiny_model_dir, stock_model):
    # Causal attention: the image's K/V do not depend on the instruction after it.
    model = load(tiny_model_dir, EVERYTHING_REUSED)
    model.generate(**prompt(processor, frames.image(30)), **GEN)
    inputs = prompt(processor, frames.image(30), "Turn left and go to the kitchen.")
    got = model.generate(**inputs, **GEN)
    record = model.freqcache.last_step
    assert record.full_recompute is None and record.images[0].source == "exact" and record.n_reused == 196
    assert record.n_recomputed == record.n_prompt - 1 - record.n_prefix_reused
    expected = stock_model.generate(**inputs, **GEN)
    assert torch.equal(got.sequences, expected.sequences)
    assert max_logit_difference(got, expected) < 1e-5


def test_a_frame_of_another_size_is_recomputed_after_the_exact_prefix(frames, processor, tiny_model_dir, stock_model):
    model = load(tiny_model_dir, EVERYTHING_REUSED)
    model.generate(**prompt(processor, frames.image(30)), **GEN)
    inputs = prompt(processor, frames.image(30, size=(448, 448)))
    got = model.generate(**inputs, **GEN)
    record = model.freqcache.last_step
    assert record.full_recompute is None and record.n_reused == 0 and record.images[0].source is None
    assert record.n_prefix_reused > 0  # the system text before the image
    assert record.n_recomputed == record.n_prompt - 1 - record.n_prefix_reused
    expected = stock_model.generate(**inputs, **GEN)  # nothing approximated: equal to stock
    assert torch.equal(got.sequences, expected.sequences)
    assert max_logit_difference(got, expected) < 1e-5


def test_reset_and_flush_recompute_the_image(office, processor, tiny_model_dir):
    model = load(tiny_model_dir, {"alpha_max": 0.9})
    model.generate(**prompt(processor, office.image(25)), **GEN)
    model.generate(**prompt(processor, office.image(157)), **GEN)  # corridor -> kitchen: a scene cut
    record = model.freqcache.last_step
    assert record.flushed and record.n_reused == 0 and record.n_prefix_reused > 0
    model.freqcache.reset()
    model.generate(**prompt(processor, office.image(157)), **GEN)
    assert model.freqcache.last_step.full_recompute == "first step"


def test_step_record_fields(frames, processor, tiny_model_dir):
    model = load(tiny_model_dir)
    for index in (30, 33):
        model.generate(**prompt(processor, frames.image(index)), **GEN)
    record = model.freqcache.last_step.to_dict()
    for name in ("n_tokens", "n_reused", "n_recomputed", "flushed", "shift", "sim_freq", "entropy", "alpha",
                 "n_candidates", "latency_ms", "reuse_ratio"):  # fmt: skip
        assert name in record
    assert set(record["latency_ms"]) == {"analysis", "vision", "checks", "prefill", "decode", "total"}
    assert record["latency_ms"]["total"] >= record["latency_ms"]["prefill"] > 0


def test_run_layers_is_the_stock_decoder(stock_model, processor):
    """All positions through run_layers over empty buffers give the stock language model's last
    hidden state and its K/V, on either Transformers line (each test run uses its own)."""
    from freqcache_hf.kv.engine import Decoder, empty_buffers, run_layers

    text_model = backend().text_model(stock_model)
    ids = processor.tokenizer("Walk along the corridor to the second door.", return_tensors="pt")["input_ids"]
    embeds = text_model.embed_tokens(ids)
    positions = torch.arange(ids.shape[1])[None].expand(3, -1)  # text: (p, p, p)
    with torch.no_grad():
        stock = text_model(inputs_embeds=embeds, position_ids=positions[:, None], use_cache=True)
        buffers = empty_buffers(text_model, ids.shape[1], embeds)
        decoder = Decoder(text_model, functools.partial(backend().rotary, stock_model))
        ours = run_layers(decoder, embeds, positions, torch.arange(ids.shape[1]), buffers, return_hidden=True)
    torch.testing.assert_close(ours, stock.last_hidden_state, atol=1e-5, rtol=1e-4)
    stock_kv = backend().cache_kv(stock.past_key_values)
    for (keys, values), (stock_keys, stock_values) in zip(buffers, stock_kv, strict=True):
        torch.testing.assert_close(keys, stock_keys, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(values, stock_values, atol=1e-5, rtol=1e-4)


def test_first_layer_kv_is_the_stock_first_layer_before_rope(stock_model, processor):
    """The deviation check's K/V: the stock model's layer-0 values, and its keys at position 0
    (where RoPE rotates nothing)."""
    from freqcache_hf.kv.engine import first_layer_kv

    text_model = backend().text_model(stock_model)
    ids = processor.tokenizer("Walk on.", return_tensors="pt")["input_ids"][:, :1]
    embeds = text_model.embed_tokens(ids)
    with torch.no_grad():
        stock = text_model(inputs_embeds=embeds, position_ids=torch.zeros(3, 1, 1, dtype=torch.long), use_cache=True)
        ours = first_layer_kv(text_model, embeds[0])
    keys, values = backend().cache_kv(stock.past_key_values)[0]
    torch.testing.assert_close(ours, torch.cat([keys[0, :, 0].flatten(), values[0, :, 0].flatten()])[None])
