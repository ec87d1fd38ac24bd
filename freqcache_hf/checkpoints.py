"""Write small, random-weight Qwen2.5-VL checkpoints that load offline with the stock Transformers classes.

The folder is laid out as the real ``Qwen/Qwen2.5-VL-*-Instruct`` checkpoints are: a flat ``config.json``
(text settings at the top level), ``generation_config.json``, ``model.safetensors`` (``model.*``,
``visual.*``, ``lm_head``), ``tokenizer.json`` + ``tokenizer_config.json``, ``preprocessor_config.json`` and
the chat template (``chat_template.json``, and ``chat_template.jinja`` as Transformers 5 writes it). Every
JSON file is written here, not by the installed Transformers, so a checkpoint written under 4.51 loads
under 5.27 and the other way round, through exactly the ``from_pretrained`` paths a real model takes.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import transformers
from tokenizers import AddedToken, Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
from transformers import GenerationConfig, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

from freqcache_hf.names import QWEN_PIXELS
from freqcache_hf.pixels import CLIP_MEAN, CLIP_STD
from freqcache_hf.random_weights import RANDOM_WEIGHTS_KEY, random_weight_settings

__all__ = [
    "QWEN25VL_CHAT_TEMPLATE",
    "SIZES",
    "SPECIAL_TOKENS",
    "random_weight_settings",
    "save_checkpoint",
    "save_tiny_model",
]

# Qwen2.5-VL's special tokens, in the order (and hence relative id order) of the real tokenizer (151643...).
SPECIAL_TOKENS: tuple[str, ...] = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
)

# The processor chat template shipped with Qwen/Qwen2.5-VL-*-Instruct (chat_template.json), verbatim.
QWEN25VL_CHAT_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}"
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}<|im_start|>system\n"
    "You are a helpful assistant.<|im_end|>\n{% endif %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n"
    "{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}"
    "{% if add_vision_id %}Picture {{ image_count.value }}: {% endif %}"
    "<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}"
    "{% set video_count.value = video_count.value + 1 %}"
    "{% if add_vision_id %}Video {{ video_count.value }}: {% endif %}"
    "<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n"
    "{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)

_BPE_VOCAB_SIZE = 1000
# Qwen2.5-VL's own ids: its special tokens from 151643 on (SPECIAL_TOKENS's order), its embedding's rows.
QWEN_FIRST_SPECIAL_ID = 151643
QWEN_VOCAB_SIZE = 151936
# Qwen2's pre-tokenisation pattern (as in its tokenizer.json).
PRETOKENIZE_REGEX = (
    r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+"
)

# A small navigation-instruction corpus so the BPE learns word-level merges for the text the tests use.
_SENTENCES: tuple[str, ...] = (
    "Walk to the door.",
    "Walk forward to the door and stop.",
    "Turn left at the hallway and walk past the kitchen.",
    "Turn right at the end of the corridor, then go straight.",
    "Go up the stairs and wait at the top.",
    "Go down the stairs and turn left into the living room.",
    "Exit the bedroom, walk along the hallway and stop near the bathroom.",
    "Move forward 25 centimeters. Turn left 15 degrees. Turn right 30 degrees.",
    "Walk through the doorway on your right and stop by the window.",
    "Leave the room, go straight down the hall and enter the second door on the left.",
    "You are a navigation agent. Your task is to follow the instruction.",
    "You are a helpful assistant.",
    "What is the next action? Answer with one of: ↑ ← → ↓ STOP.",
    "↑ ↑ ← ↑ → ↑ ↓ STOP",
    "Picture 1: Video 1: the current observation and the history of frames.",
    "0 1 2 3 4 5 6 7 8 9 10 12 15 20 25 30 45 50 60 75 90 100",
    "Walk out of the bathroom and take a left. Walk down the hallway until you get to the dining table.",
    "Exit the kitchen and walk into the living room. Pass the couch and wait by the big windows.",
    "Climb the steps, make a sharp right and walk between the two pillars towards the painting.",
    "Go through the double doors, keep walking straight across the lobby and stop beside the reception desk.",
    "Leave the laundry room, veer slightly left, and walk along the rug until you face the fireplace.",
    "Proceed downstairs, circle around the kitchen island and halt just before the sliding glass door.",
    "Take two steps backward, rotate to face the hallway and follow it to the very end.",
    "Cross the patio, head inside, and pause at the bottom of the spiral staircase near the bicycle.",
)


def _split(words: str) -> list[str]:
    """Comma-separated word lists keep the corpus compact (and free of one-item-per-line formatting)."""
    return words.split(",")


# _corpus() sweeps combinations of these.
_VERBS = _split(
    "Walk to,Go to,Head towards,Move past,Stop at,Wait near,Turn around at,Find,Approach,Continue past,Go around,"
    "Exit through,Enter"
)
_MODIFIERS = _split(
    ",white,black,red,blue,green,brown,grey,yellow,wooden,glass,metal,small,large,open,closed,round,tall,nearest,"
    "second,third,first,last,old,modern"
)
_PLACES = _split(
    "door,kitchen,bedroom,bathroom,hallway,corridor,staircase,stairs,sofa,couch,table,desk,chair,window,bookshelf,"
    "refrigerator,fridge,cabinet,entrance,plant,television,fireplace,counter,sink,mirror,lamp,painting,picture,carpet,"
    "rug,closet,balcony,garage,laundry room,dining room,living room,office,elevator,printer,whiteboard,microwave,oven,"
    "shower,toilet,wardrobe,armchair,piano,bed,pillow,curtain,shelf,column,pillar,railing,archway,doorway,corner,wall,"
    "floor,ceiling,vase,clock,computer,monitor,keyboard,bin,trash can,towel,bathtub,stove,dishwasher,washer"
)
_ENDINGS = _split(
    "and stop.,then turn left.,then turn right.,and wait there.,on your left.,on your right.,in front of you.,"
    "behind the wall.,next to the glass door.,at the far end of the room.,and go straight ahead.,"
    "then move forward slowly.,until you reach the end.,beside the window."
)


def _corpus() -> list[str]:
    """Deterministic training text: fixed sentences plus a sweep over verb/modifier/place/ending combinations."""
    lines = list(_SENTENCES) * 4
    for i, place in enumerate(_PLACES):
        for j, verb in enumerate(_VERBS):
            modifier = _MODIFIERS[(i * 7 + j) % len(_MODIFIERS)]
            obj = f"the {modifier} {place}" if modifier else f"the {place}"
            lines.append(f"{verb} {obj} {_ENDINGS[(i + j) % len(_ENDINGS)]}")
    return lines


_VISION_COMMON: dict[str, Any] = {
    "hidden_act": "silu",
    "in_channels": 3,
    "patch_size": 14,
    "spatial_merge_size": 2,
    "temporal_patch_size": 2,
    "tokens_per_second": 2,
    "window_size": 112,
}

# Text hidden size is mirrored into vision_config.out_hidden_size by _flat_config.
SIZES: dict[str, dict[str, dict[str, Any]]] = {
    # Fast enough for unit tests on a 2-core CPU.
    "tiny": {
        "text": {
            "hidden_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "intermediate_size": 128,
            "max_position_embeddings": 4096,
            "rope_theta": 10000.0,
            "rope_scaling": {"type": "mrope", "mrope_section": [2, 3, 3]},
        },
        "vision": {
            "depth": 2,
            "hidden_size": 32,
            "num_heads": 2,
            "intermediate_size": 64,
            "fullatt_block_indexes": [1],
        },
    },
    # Benchmark scale: the language model dominates a decode step, as in the 3B/7B checkpoints.
    "mini": {
        "text": {
            "hidden_size": 512,
            "num_hidden_layers": 12,
            "num_attention_heads": 8,
            "num_key_value_heads": 2,
            "intermediate_size": 1536,
            "max_position_embeddings": 32768,
            "rope_theta": 1000000.0,
            "rope_scaling": {"type": "mrope", "mrope_section": [8, 12, 12]},
        },
        "vision": {
            "depth": 4,
            "hidden_size": 128,
            "num_heads": 4,
            "intermediate_size": 256,
            "fullatt_block_indexes": [1, 3],
        },
    },
    # The navigation harness's policy (freqcache_nav/data/policy, about 4.5 M parameters, 18 MB in float32).
    # M-RoPE gives the image's width axis the lowest frequencies; at theta 10,000 and 64-dim heads
    # a 6-token-wide frame spans under 0.02 rad there, too little to tell left from right when
    # learning from scratch, so this size rotates faster (theta 20: up to 0.15 rad per token).
    "policy": {
        "text": {
            "hidden_size": 256,
            "num_hidden_layers": 4,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "intermediate_size": 768,
            "max_position_embeddings": 4096,
            "rope_theta": 20.0,
            "rope_scaling": {"type": "mrope", "mrope_section": [8, 12, 12]},
        },
        "vision": {
            "depth": 2,
            "hidden_size": 128,
            "num_heads": 4,
            "intermediate_size": 256,
            "fullatt_block_indexes": [1],
        },
    },
}

# 56*56 .. 28*28*1280 are the Qwen2-VL defaults; 392x392 and 448x448 are multiples of 28 inside that range,
# so smart_resize leaves them untouched (392x392 -> 28x28 patches -> 196 merged tokens).
_MIN_PIXELS, _MAX_PIXELS = QWEN_PIXELS


def _build_tokenizer(extra_corpus: Sequence[str] = (), qwen_ids: bool = False) -> Tokenizer:
    """Train a ~1000-token byte-level BPE with Qwen2's normaliser, pre-tokeniser and decoder, and add
    Qwen2.5-VL's special tokens right after its vocabulary, in Qwen's order (``<|endoftext|>`` first),
    or, with ``qwen_ids``, at Qwen's own ids (151643 on: code that hard-codes them, as InternNav's
    ``IMAGE_TOKEN_INDEX = 151655`` does, runs on it). ``extra_corpus``: more training text (a
    task's own words, learnt as whole tokens)."""
    raw = Tokenizer(models.BPE())
    raw.normalizer = normalizers.NFC()
    raw.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(PRETOKENIZE_REGEX), behavior="isolated", invert=False),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    raw.decoder = decoders.ByteLevel()
    # The full 256-byte alphabet guarantees any text (arrows, accents) encodes without an unknown token.
    trainer = trainers.BpeTrainer(
        vocab_size=_BPE_VOCAB_SIZE,
        min_frequency=1,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    corpus = _corpus() + list(extra_corpus)
    raw.train_from_iterator(corpus, trainer=trainer)
    if qwen_ids:
        raw = _padded_to(raw, QWEN_FIRST_SPECIAL_ID)
    raw.add_special_tokens([AddedToken(token, special=True, normalized=False) for token in SPECIAL_TOKENS])
    return raw


def _padded_to(tokenizer: Tokenizer, size: int) -> Tokenizer:
    """``tokenizer`` with unused entries filling its vocabulary up to ``size`` ids, so that the
    tokens added next get ids from ``size`` on. No merge leads to a filler, so no text encodes to one."""
    spec = json.loads(tokenizer.to_str())
    vocab = spec["model"]["vocab"]
    vocab.update({f"<|unused_{index}|>": index for index in range(len(vocab), size)})
    return Tokenizer.from_str(json.dumps(spec))


def _tokenizer_config() -> dict[str, Any]:
    """``tokenizer_config.json`` as the Qwen2.5-VL checkpoints ship it (both lines read it)."""
    return {
        "tokenizer_class": "Qwen2Tokenizer",
        "processor_class": "Qwen2_5_VLProcessor",
        "bos_token": None,
        "eos_token": "<|im_end|>",
        "pad_token": "<|endoftext|>",
        "unk_token": None,
        "additional_special_tokens": list(SPECIAL_TOKENS[1:]),
        "add_prefix_space": False,
        "errors": "replace",
        "model_max_length": 32768,
        "split_special_tokens": False,
        "clean_up_tokenization_spaces": False,
        "chat_template": QWEN25VL_CHAT_TEMPLATE,
    }


def _preprocessor_config() -> dict[str, Any]:
    """``preprocessor_config.json`` as the Qwen2.5-VL checkpoints ship it."""
    return {
        "image_processor_type": "Qwen2VLImageProcessor",
        "processor_class": "Qwen2_5_VLProcessor",
        "min_pixels": _MIN_PIXELS,
        "max_pixels": _MAX_PIXELS,
        "patch_size": 14,
        "temporal_patch_size": 2,
        "merge_size": 2,
        "image_mean": list(CLIP_MEAN),
        "image_std": list(CLIP_STD),
        "do_convert_rgb": True,
        "do_normalize": True,
        "do_rescale": True,
        "do_resize": True,
        "rescale_factor": 1 / 255,
        "resample": 3,
    }


def _flat_config(size: str, ids: dict[str, int], vocab_size: int | None = None) -> dict[str, Any]:
    """``config.json`` of the given size in the checkpoints' flat form (text settings at the top level,
    ``vision_config`` nested): Transformers 4.51 reads only that form, 5.27 reads it too. The
    vocabulary: ``vocab_size`` rows, or as many as the tokenizer's ids need."""
    spec = SIZES[size]
    text = spec["text"]
    vision = {**_VISION_COMMON, **spec["vision"], "out_hidden_size": text["hidden_size"], "initializer_range": 0.02}
    return {
        "architectures": ["Qwen2_5_VLForConditionalGeneration"],
        "model_type": "qwen2_5_vl",
        **text,
        "vocab_size": vocab_size or max(ids.values()) + 1,
        "hidden_act": "silu",
        "rms_norm_eps": 1e-6,
        "initializer_range": 0.02,
        "use_sliding_window": False,
        "max_window_layers": text["num_hidden_layers"],
        "attention_dropout": 0.0,
        "tie_word_embeddings": False,
        "bos_token_id": ids["<|endoftext|>"],
        "eos_token_id": ids["<|im_end|>"],
        "pad_token_id": ids["<|endoftext|>"],
        "image_token_id": ids["<|image_pad|>"],
        "video_token_id": ids["<|video_pad|>"],
        "vision_start_token_id": ids["<|vision_start|>"],
        "vision_end_token_id": ids["<|vision_end|>"],
        "torch_dtype": "float32",
        "dtype": "float32",
        "transformers_version": transformers.__version__,
        "vision_config": vision,
    }


def _write_json(path: Path, values: dict[str, Any]) -> None:
    path.write_text(json.dumps(values, indent=2, ensure_ascii=False) + "\n")


def save_tiny_model(
    path: str | Path, size: str = "tiny", seed: int = 0, extra_corpus: Sequence[str] = (), *, qwen_ids: bool = False
) -> Path:
    """Write a complete offline Qwen2.5-VL checkpoint folder with random weights.

    Args:
        path: Folder to write (created if missing). Existing files of the same names are overwritten.
        size: ``"tiny"`` (unit tests, seconds on a CPU), ``"mini"`` (benchmarks, ~12-layer language model)
            or ``"policy"`` (the navigation harness's policy architecture; ``freqcache_nav.checkpoint`` adds its words).
        seed: Seeds the weight initialisation; the same seed gives the same weights under one
            Transformers line (their initialisation code differs between lines).
        extra_corpus: more text for the tokenizer to learn (the navigation harness gives its
            goal names and answer words: ``freqcache_nav.checkpoint``).
        qwen_ids: the special tokens at Qwen2.5-VL's own ids (``<|image_pad|>`` 151655, ...) and
            its 151,936-row vocabulary, for code that hard-codes them (InternNav's); the
            embedding and the language-model head are then most of the weights (tiny: 78 MB).

    Returns:
        The folder as a :class:`Path`, loadable with ``Qwen2_5_VLForConditionalGeneration.from_pretrained``,
        ``AutoModelForImageTextToText.from_pretrained`` and ``AutoProcessor.from_pretrained``, under
        Transformers 4.51 and 5.27 alike. Its ``config.json`` says the weights are random
        (:data:`~freqcache_hf.random_weights.RANDOM_WEIGHTS_KEY`).

    Raises:
        ValueError: If ``size`` is not one of :data:`SIZES`.
    """
    if size not in SIZES:
        raise ValueError(f"Unknown tiny model size {size!r}; expected one of {sorted(SIZES)}.")
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)

    tokenizer = _build_tokenizer(extra_corpus, qwen_ids)
    ids = {token: tokenizer.token_to_id(token) for token in SPECIAL_TOKENS}
    config = Qwen2_5_VLConfig.from_dict(_flat_config(size, ids, QWEN_VOCAB_SIZE if qwen_ids else None))
    # fork_rng: seed the init without clobbering the caller's global RNG state.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Qwen2_5_VLForConditionalGeneration(config).to(torch.float32).eval()
    return save_checkpoint(model, out, size, extra_corpus, random_weights=True, qwen_ids=qwen_ids)


def save_checkpoint(
    model: Qwen2_5_VLForConditionalGeneration,
    path: str | Path,
    size: str,
    extra_corpus: Sequence[str] = (),
    *,
    random_weights: bool = False,
    qwen_ids: bool = False,
) -> Path:
    """Write ``model`` (of architecture ``size``, e.g. after training) as a checkpoint folder with
    this project's own JSON files, so it loads under Transformers 4.51 and 5.27 alike;
    ``extra_corpus`` and ``qwen_ids`` as the model was built with (the tokenizer is rebuilt from
    them); ``random_weights``: the config says the weights were never trained."""
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    tokenizer = _build_tokenizer(extra_corpus, qwen_ids)  # deterministic: the tokenizer the model was built with
    ids = {token: tokenizer.token_to_id(token) for token in SPECIAL_TOKENS}
    flat = _flat_config(size, ids, QWEN_VOCAB_SIZE if qwen_ids else None)
    if random_weights:
        flat[RANDOM_WEIGHTS_KEY] = True
    model.save_pretrained(out)  # the weights; every JSON file is (re)written below
    _write_json(out / "config.json", flat)
    # Greedy by default (real checkpoints ship sampling defaults, which would make tests nondeterministic).
    GenerationConfig(
        bos_token_id=flat["bos_token_id"],
        eos_token_id=[flat["eos_token_id"], flat["pad_token_id"]],
        pad_token_id=flat["pad_token_id"],
        do_sample=False,
    ).save_pretrained(out)
    tokenizer.save(str(out / "tokenizer.json"))
    _write_json(out / "tokenizer_config.json", _tokenizer_config())
    _write_json(out / "preprocessor_config.json", _preprocessor_config())
    _write_json(out / "chat_template.json", {"chat_template": QWEN25VL_CHAT_TEMPLATE})
    (out / "chat_template.jinja").write_text(QWEN25VL_CHAT_TEMPLATE)
    return out
