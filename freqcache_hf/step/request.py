"""The request: a ``generate`` call's prompt, taken out of its keyword arguments, and the checks
that refuse in one line what the reusing ``generate`` cannot do, before anything runs."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import torch

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.selection.checks import CheckSettings


@dataclass(frozen=True)
class Request:
    """The prompt part of a ``generate`` call, taken out of its keyword arguments and checked."""

    input_ids: torch.Tensor
    pixel_values: torch.Tensor | None
    image_grid_thw: torch.Tensor | None
    attention_mask: torch.Tensor | None
    mm_token_type_ids: torch.Tensor | None

    @classmethod
    def pop_from(cls, inputs: torch.Tensor | None, kwargs: dict[str, Any], image_token_id: int) -> Request:
        """The prompt's tensors taken out of ``kwargs`` (what stays is for ``generate``), checked."""
        for name in ("past_key_values", "cache"):  # InternNav passes past_key_values=None
            if kwargs.get(name) is None:
                kwargs.pop(name, None)
        for unsupported in ("inputs_embeds", "pixel_values_videos", "cache", "past_key_values"):
            if kwargs.get(unsupported) is not None:
                raise FreqCacheError(f"FreqCache does not support passing {unsupported} to generate")
        request = cls(
            input_ids=kwargs.pop("input_ids", inputs),
            pixel_values=kwargs.pop("pixel_values", None),
            image_grid_thw=kwargs.pop("image_grid_thw", None),
            attention_mask=kwargs.pop("attention_mask", None),
            mm_token_type_ids=kwargs.pop("mm_token_type_ids", None),
        )
        request.check(image_token_id)
        return request

    def check(self, image_token_id: int) -> None:
        if self.input_ids is None:
            raise FreqCacheError("FreqCache needs input_ids")
        if self.input_ids.shape[0] != 1:
            raise FreqCacheError(f"FreqCache supports batch size 1 per generate call, got {self.input_ids.shape[0]}")
        if self.attention_mask is not None and not bool(self.attention_mask.all()):
            raise FreqCacheError("FreqCache does not support padded prompts (attention_mask with zeros)")
        if self.pixel_values is not None and self.image_grid_thw is None:
            raise FreqCacheError("pixel_values were given without image_grid_thw")
        if self.pixel_values is not None and int(self.input_ids[0, -1]) == image_token_id:
            raise FreqCacheError("the prompt must end with text (use add_generation_prompt=True)")

    def model_inputs(self) -> dict[str, Any]:
        """The prompt part, for the stock ``generate``, without the ones not given."""
        inputs = {
            "input_ids": self.input_ids, "attention_mask": self.attention_mask, "pixel_values": self.pixel_values,
            "image_grid_thw": self.image_grid_thw, "mm_token_type_ids": self.mm_token_type_ids,
        }  # fmt: skip
        return {name: value for name, value in inputs.items() if value is not None}


SUPPORTED_MODES = ("greedy_search", "sample")  # GenerationMode values: one sequence on one cache


def check_generation(model: Any, config: Any, kwargs: dict[str, Any], prompt_length: int) -> None:
    """Refuse, in one line, what the reusing ``generate`` cannot do: decoding modes that expand
    or fork the cache (beam search, several sequences, assisted, contrastive or DoLa decoding), a
    cache implementation of Transformers' own, and answers longer than the model's positions.
    ``config``: the call's effective settings (:func:`generation_settings`)."""
    stock = "load the model with cache_strategy='none' or call model.freqcache.stock_generate(...)"
    if kwargs.get("assistant_model") is not None or getattr(config, "prompt_lookup_num_tokens", None):
        raise FreqCacheError(f"FreqCache does not support assisted decoding; {stock}")
    mode = getattr(config.get_generation_mode(), "value", None)
    if mode not in SUPPORTED_MODES:
        raise FreqCacheError(
            f"FreqCache supports greedy and sampled decoding, not {mode} (num_beams={config.num_beams}); {stock}"
        )
    if (config.num_return_sequences or 1) > 1:
        raise FreqCacheError(
            f"FreqCache returns one sequence per call, not num_return_sequences={config.num_return_sequences}; {stock}"
        )
    if getattr(config, "cache_implementation", None) is not None:
        raise FreqCacheError(
            f"FreqCache brings its own cache; cache_implementation={config.cache_implementation!r} was given"
        )
    positions = model.config.get_text_config().max_position_embeddings
    if config.max_new_tokens is not None:
        new_tokens = config.max_new_tokens
    else:  # a total length (Transformers' max_length), or neither given
        new_tokens = max(0, (config.max_length or prompt_length) - prompt_length)
    if prompt_length + new_tokens > positions:
        raise FreqCacheError(
            f"a {prompt_length}-token prompt and {new_tokens} new tokens pass the model's {positions} positions "
            "(max_position_embeddings)"
        )


def generation_settings(model: Any, kwargs: dict[str, Any]) -> Any:
    """The call's effective ``GenerationConfig``, as the stock method makes it: ``generation_config``
    (or the model's) updated by the keyword arguments. A shallow copy (``update`` rebinds
    attributes, it changes none in place): a deep one cost 0.35 ms a call, twice a step."""
    config = copy.copy(kwargs.get("generation_config") or model.generation_config)
    config.update(**{name: value for name, value in kwargs.items() if hasattr(config, name)})
    return config


def why_undrafted(config: Any) -> str | None:
    """Why a call with effective settings ``config`` (:func:`generation_settings`) decodes
    without drafts, or None where it may draft: a draft is verified by greedy agreement, and
    Transformers' assisted mode returns per-pass hidden states and attentions, not stock's
    per-token ones."""
    for name in ("do_sample", "output_hidden_states", "output_attentions"):
        if getattr(config, name, False):
            return f"{name}=True"
    return None


def check_streamer(kwargs: dict[str, Any], checks: CheckSettings | None) -> None:
    """Refuse a streamer where the margin check may decode a step twice (``now``): the streamer
    would print the reused step's answer and then full compute's."""
    if kwargs.get("streamer") is None or checks is None or checks.min_answer_margin is None:
        return
    if checks.margin_action == "now":
        raise FreqCacheError(
            "the margin check (margin_action 'now') may decode a step twice, so a streamer would print two "
            "answers; set margin_action='next' or min_answer_margin=None to stream"
        )
