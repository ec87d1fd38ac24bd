"""The tiny Qwen2.5-VL checkpoint loads with the stock Transformers classes and runs end to end, offline,
under either supported Transformers line, and a checkpoint written under one line loads under the other."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file
from transformers import (
    AutoModelForImageTextToText,
    AutoProcessor,
    AutoTokenizer,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2_5_VLProcessor,
)

import freqcache_hf  # noqa: F401  (installs cache_strategy)
from freqcache_hf.checkpoints import SIZES, SPECIAL_TOKENS, _build_tokenizer, _flat_config
from freqcache_hf.models.backends import backend
from freqcache_hf.testing import save_tiny_model

MESSAGES = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "Walk to the door."}]}]
CROSS_CHECKPOINT = os.environ.get("FREQCACHE_CROSS_CHECKPOINT")


def text_config(config):
    """The text settings: ``config.text_config`` in Transformers 5, the config itself in 4.51."""
    return getattr(config, "text_config", config)


@pytest.fixture(scope="module")
def tiny_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_model(tmp_path_factory.mktemp("tiny") / "qwen25vl", size="tiny", seed=0)


@pytest.fixture(scope="module")
def model(tiny_path: Path) -> Qwen2_5_VLForConditionalGeneration:
    return Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_path).eval()


@pytest.fixture(scope="module")
def processor(tiny_path: Path) -> Qwen2_5_VLProcessor:
    return AutoProcessor.from_pretrained(tiny_path)


def _image(side: int) -> Image.Image:
    pixels = np.random.default_rng(0).integers(0, 256, size=(side, side, 3), dtype=np.uint8)
    return Image.fromarray(pixels)


def _inputs(processor: Qwen2_5_VLProcessor, side: int = 392) -> dict[str, torch.Tensor]:
    text = processor.apply_chat_template(MESSAGES, add_generation_prompt=True)
    return processor(text=[text], images=[_image(side)], return_tensors="pt")


def test_folder_layout(tiny_path: Path) -> None:
    names = {p.name for p in tiny_path.iterdir()}
    assert names == {
        "config.json",
        "generation_config.json",
        "model.safetensors",
        "tokenizer.json",
        "tokenizer_config.json",
        "preprocessor_config.json",
        "chat_template.json",
        "chat_template.jinja",
    }
    config = json.loads((tiny_path / "config.json").read_text())
    assert "text_config" not in config and config["hidden_size"] == 64  # flat: both lines read it


def test_loads_with_stock_classes(tiny_path: Path, model: Qwen2_5_VLForConditionalGeneration) -> None:
    auto = AutoModelForImageTextToText.from_pretrained(tiny_path)
    assert isinstance(auto, Qwen2_5_VLForConditionalGeneration)
    assert model.dtype == torch.float32
    assert text_config(model.config).hidden_size == 64
    assert text_config(model.config).num_key_value_heads == 2
    assert model.config.vision_config.out_hidden_size == 64
    assert model.config.vision_config.fullatt_block_indexes == [1]


def test_processor_and_token_ids_agree(
    processor: Qwen2_5_VLProcessor, model: Qwen2_5_VLForConditionalGeneration
) -> None:
    assert isinstance(processor, Qwen2_5_VLProcessor)
    assert type(processor.image_processor).__name__.startswith("Qwen2VLImageProcessor")
    if backend().line != "4.51":  # 4.51 processes videos with the image processor
        assert type(processor.video_processor).__name__ == "Qwen2VLVideoProcessor"
    tok = processor.tokenizer
    ids = [tok.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS]
    # Contiguous and in Qwen's order, right after the BPE vocab, like 151643..151656 in the real tokenizer.
    assert ids == list(range(ids[0], ids[0] + len(SPECIAL_TOKENS)))
    assert ids[-1] == len(tok) - 1 == text_config(model.config).vocab_size - 1
    cfg = model.config
    assert (
        cfg.image_token_id
        == tok.convert_tokens_to_ids(processor.image_token)
        == tok.convert_tokens_to_ids("<|image_pad|>")
    )
    assert (
        cfg.video_token_id
        == tok.convert_tokens_to_ids(processor.video_token)
        == tok.convert_tokens_to_ids("<|video_pad|>")
    )
    assert cfg.vision_start_token_id == tok.convert_tokens_to_ids("<|vision_start|>")
    assert cfg.vision_end_token_id == tok.convert_tokens_to_ids("<|vision_end|>")
    assert tok.eos_token == "<|im_end|>" and text_config(cfg).eos_token_id == tok.eos_token_id
    assert tok.pad_token == "<|endoftext|>" and text_config(cfg).pad_token_id == tok.pad_token_id


def test_tokenizer_round_trips_actions_and_specials(tiny_path: Path) -> None:
    tok = AutoTokenizer.from_pretrained(tiny_path)
    for text in ["↑ ← → ↓ STOP", "Walk to the door.", "Turn left 15 degrees, then ↑."]:
        assert tok.decode(tok(text)["input_ids"]) == text
    # Specials are single tokens, never split into bytes.
    for special in SPECIAL_TOKENS:
        assert tok(special)["input_ids"] == [tok.convert_tokens_to_ids(special)]
    assert 800 <= len(tok) <= 1100


def test_chat_template_is_qwen25vl(processor: Qwen2_5_VLProcessor) -> None:
    text = processor.apply_chat_template(MESSAGES, add_generation_prompt=True)
    assert text == (
        "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n"
        "<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>Walk to the door.<|im_end|>\n"
        "<|im_start|>assistant\n"
    )


@pytest.mark.parametrize(("side", "grid"), [(392, 28), (448, 32)])
def test_image_keeps_its_size(processor: Qwen2_5_VLProcessor, side: int, grid: int) -> None:
    inputs = _inputs(processor, side)
    assert inputs["image_grid_thw"].tolist() == [[1, grid, grid]]
    n_pad = int((inputs["input_ids"] == processor.tokenizer.convert_tokens_to_ids(processor.image_token)).sum())
    assert n_pad == grid * grid // 4  # 2x2 spatial merge: 392 -> 196 visual tokens
    assert inputs["pixel_values"].shape[0] == grid * grid


def test_generate_end_to_end(processor: Qwen2_5_VLProcessor, model: Qwen2_5_VLForConditionalGeneration) -> None:
    inputs = _inputs(processor)
    prompt_len = inputs["input_ids"].shape[1]
    with torch.no_grad():
        out1 = model.generate(**inputs, max_new_tokens=5, do_sample=False)
        out2 = model.generate(**inputs, max_new_tokens=5, do_sample=False)
    assert out1.shape[0] == 1 and prompt_len < out1.shape[1] <= prompt_len + 5
    assert torch.equal(out1[:, :prompt_len], inputs["input_ids"])
    assert torch.equal(out1, out2)
    decoded = processor.batch_decode(out1)
    assert isinstance(decoded[0], str) and decoded[0].startswith("<|im_start|>system")


def test_weights_deterministic_per_seed(tmp_path: Path, tiny_path: Path) -> None:
    same = load_file(save_tiny_model(tmp_path / "same", seed=0) / "model.safetensors")
    other = load_file(save_tiny_model(tmp_path / "other", seed=1) / "model.safetensors")
    ref = load_file(tiny_path / "model.safetensors")
    assert same.keys() == ref.keys() == other.keys()
    assert all(torch.equal(same[k], ref[k]) for k in ref)
    assert any(not torch.equal(other[k], ref[k]) for k in ref)
    assert all(t.dtype == torch.float32 for t in ref.values())
    # Saved under the hub checkpoints' legacy names (model.embed_tokens, visual.*), as real Qwen2.5-VL files are.
    assert "model.embed_tokens.weight" in ref and "visual.patch_embed.proj.weight" in ref
    # The model's own init: N(0, initializer_range=0.02) for linear/embedding weights.
    assert abs(float(ref["model.embed_tokens.weight"].std()) - 0.02) < 0.002


def test_seed_does_not_disturb_global_rng(tmp_path: Path) -> None:
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    save_tiny_model(tmp_path / "rng", seed=7)
    assert torch.equal(torch.rand(3), expected)


def test_mini_config_proportions() -> None:
    tokenizer = _build_tokenizer()
    config = _flat_config("mini", {token: tokenizer.token_to_id(token) for token in SPECIAL_TOKENS})
    assert config["num_hidden_layers"] >= 12 and config["hidden_size"] >= 512
    assert config["num_key_value_heads"] < config["num_attention_heads"]
    head_dim = config["hidden_size"] // config["num_attention_heads"]
    assert sum(config["rope_scaling"]["mrope_section"]) == head_dim // 2
    assert config["vision_config"]["out_hidden_size"] == config["hidden_size"]
    assert set(SIZES) == {"tiny", "mini", "policy"}


def test_the_policy_architecture_fits_its_budget() -> None:
    from freqcache_nav.bundled import DEFAULT_POLICY
    from freqcache_nav.checkpoint import navigation_corpus

    tokenizer = _build_tokenizer(navigation_corpus())
    shipped = json.loads((DEFAULT_POLICY / "tokenizer.json").read_text())
    assert json.loads(tokenizer.to_str()) == shipped  # the harness's corpus builds the shipped tokenizer
    config = _flat_config("policy", {token: tokenizer.token_to_id(token) for token in SPECIAL_TOKENS})
    head_dim = config["hidden_size"] // config["num_attention_heads"]
    assert sum(config["rope_scaling"]["mrope_section"]) == head_dim // 2
    for word in ("none", "0", "5"):  # each word of System 2's answer is one token
        assert len(tokenizer.encode(word).ids) == 1


@pytest.mark.skipif(not CROSS_CHECKPOINT, reason="FREQCACHE_CROSS_CHECKPOINT: a checkpoint written under the other "
                    "Transformers line (.ci/run writes one)")  # fmt: skip
def test_a_checkpoint_from_the_other_line_loads_and_runs(processor) -> None:
    import transformers

    path = Path(CROSS_CHECKPOINT)
    written_under = json.loads((path / "config.json").read_text())["transformers_version"]
    assert written_under.split(".")[:2] != transformers.__version__.split(".")[:2]  # really the other line
    other = AutoProcessor.from_pretrained(path)
    text = other.apply_chat_template(MESSAGES, add_generation_prompt=True)
    assert text == processor.apply_chat_template(MESSAGES, add_generation_prompt=True)
    inputs = other(text=[text], images=[_image(392)], return_tensors="pt")
    assert int((inputs["input_ids"] == other.tokenizer.convert_tokens_to_ids(other.image_token)).sum()) == 196
    stock = Qwen2_5_VLForConditionalGeneration.from_pretrained(path).eval()
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(path, cache_strategy="freqcache").eval()
    gen = {"max_new_tokens": 4, "do_sample": False, "output_logits": True, "return_dict_in_generate": True}
    expected = stock.generate(**inputs, **gen)
    for _ in range(2):  # the second time, the whole prompt is reused exactly
        got = model.generate(**inputs, **gen)
        assert torch.equal(got.sequences, expected.sequences)
        assert max((a - b).abs().max().item() for a, b in zip(got.logits, expected.logits, strict=True)) < 1e-5


def test_unknown_size_raises(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"Unknown tiny model size 'huge'.*'mini'.*'tiny'"):
        save_tiny_model(tmp_path / "bad", size="huge")
    assert not (tmp_path / "bad").exists()
