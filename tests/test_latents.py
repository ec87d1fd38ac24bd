"""InternVLA-N1's latent pass from the session's cache (an InternVLA-N1-shaped class, fp32)."""

from __future__ import annotations

import pytest
import torch
from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401
from freqcache_hf.checkpoints import random_weight_settings
from freqcache_hf.models.backends import backend
from freqcache_hf.models.qwen2_5_vl import has_latent_pass
from freqcache_hf.prompts import InternNavPrompts
from freqcache_hf.testing.internvla import InternVLAN1Shaped, InternVLAN1ShapedStartToken, save_tiny_internvla

INSTRUCTION = "Walk along the corridor and stop at the second door on the left."
GEN = {"max_new_tokens": 3, "do_sample": False, "return_dict_in_generate": True}
N_QUERY = 4


@pytest.fixture(scope="module")
def internvla_dir(tmp_path_factory) -> str:
    return str(save_tiny_internvla(tmp_path_factory.mktemp("internvla") / "model", n_query=N_QUERY))


@pytest.fixture(scope="module")
def stock(internvla_dir):
    return InternVLAN1Shaped.from_pretrained(internvla_dir).eval()


def load(internvla_dir, config=None):
    settings = random_weight_settings("freqcache", config)
    return InternVLAN1Shaped.from_pretrained(
        internvla_dir, cache_strategy="freqcache", freqcache_config=settings
    ).eval()


def steps(internvla_dir, frames, n: int):
    processor = AutoProcessor.from_pretrained(internvla_dir)
    prompts = InternNavPrompts(INSTRUCTION, num_history=3, seed=0)
    for t in range(n):
        messages, images = prompts.step(frames.image(3 * t))
        text = processor.apply_chat_template(messages, add_generation_prompt=True)
        yield processor(text=[text], images=images, return_tensors="pt")


class Counter:
    """Counts vision-tower calls and the rows each decoder pass puts through layer 0's q_proj."""

    def __init__(self, model, monkeypatch) -> None:
        self.vision, self.rows = 0, []
        original = backend().image_features

        def counted(*args, **kwargs):
            self.vision += 1
            return original(*args, **kwargs)

        monkeypatch.setattr(backend(), "image_features", counted)
        q_proj = backend().text_model(model).layers[0].self_attn.q_proj
        q_proj.register_forward_hook(lambda module, inputs, output: self.rows.append(inputs[0].shape[1]))


def hidden_size(model) -> int:
    return backend().text_model(model).config.hidden_size


def latents_of(model, output, inputs):
    return model.generate_latents(output.sequences, inputs["pixel_values"], inputs["image_grid_thw"])


def test_only_latent_pass_models_get_one(tiny_model_dir, internvla_dir):
    plain = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="freqcache")
    assert not has_latent_pass(plain) and not hasattr(plain, "generate_latents")
    model = load(internvla_dir)
    assert has_latent_pass(model) and model.generate_latents == model.freqcache.generate_latents


@pytest.mark.parametrize("cls", [InternVLAN1Shaped, InternVLAN1ShapedStartToken])
def test_the_latent_pass_equals_stock_and_computes_only_the_queries(frames, internvla_dir, monkeypatch, cls):
    # InternNav's current latent pass, and its 2025-08/09 one with a trajectory-start token.
    stock = cls.from_pretrained(internvla_dir).eval()
    model = cls.from_pretrained(internvla_dir, cache_strategy="freqcache").eval()
    model.freqcache.configure(max_depth=0)  # nothing approximated: the cache is what stock computes
    start = [7] if cls is InternVLAN1ShapedStartToken else []
    assert model.freqcache.latent_start_ids == start
    counter = Counter(model, monkeypatch)
    for inputs in steps(internvla_dir, frames, 4):
        output = model.generate(**inputs, **GEN)
        assert torch.equal(output.sequences, stock.generate(**inputs, **GEN).sequences)
        vision, counter.rows = counter.vision, []
        got = latents_of(model, output, inputs)
        assert counter.vision == vision  # the vision encoder did not run again
        # The answer's last token (never fed back by the decode), the start token if any and the
        # latent queries, nothing else.
        assert counter.rows == [1 + len(start) + N_QUERY]
        expected = latents_of(stock, output, inputs)
        assert got.shape == expected.shape == (1, N_QUERY, hidden_size(stock))
        assert (got - expected).abs().max().item() < 1e-5


def test_a_session_goes_on_after_a_latent_pass(frames, internvla_dir, stock):
    model = load(internvla_dir)  # the default strategy: the cache holds reused K/V
    for inputs in steps(internvla_dir, frames, 5):
        output = model.generate(**inputs, **GEN)
        got = latents_of(model, output, inputs)
        assert torch.isfinite(got).all() and got.shape == (1, N_QUERY, hidden_size(stock))
        assert model.freqcache.last_step.full_recompute in (None, "first step")
    assert model.freqcache.last_step.n_reused > 0


@pytest.mark.parametrize("change", ["other ids", "other images", "no step yet"])
def test_anything_else_runs_the_stock_latent_pass(change, frames, internvla_dir, stock, monkeypatch):
    model = load(internvla_dir)
    first, second = list(steps(internvla_dir, frames, 2))
    output = model.generate(**second, **GEN)
    ids, pixels, grid = output.sequences, second["pixel_values"], second["image_grid_thw"]
    if change == "other ids":
        ids = ids[:, :-1]
    elif change == "other images":
        pixels, grid, ids = first["pixel_values"], first["image_grid_thw"], first["input_ids"]
    else:
        model.freqcache.reset()
    counter = Counter(model, monkeypatch)
    got = model.generate_latents(ids, pixels, grid)
    assert counter.vision == 1  # the stock method ran the vision encoder
    assert torch.equal(got, stock.generate_latents(ids, pixels, grid))
