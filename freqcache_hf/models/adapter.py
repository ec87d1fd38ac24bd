"""One Qwen2.5-VL model as the step's stages see it, looked up once per controller.

The stages of a step (:mod:`freqcache_hf.step`) import no Transformers: whatever they need of the
model — its embeddings and decoder layers, its M-RoPE, its vision tower, its own ``get_rope_index``
and ``generate``, the cache it decodes from — comes through a :class:`ModelAdapter`, built by the
controller when it is attached, over the installed line's back-end.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from transformers import Qwen2_5_VLForConditionalGeneration

from freqcache_hf.drafting import DraftCounts, Drafts
from freqcache_hf.kv import engine
from freqcache_hf.kv.layout import PromptLayout, find_images
from freqcache_hf.kv.lru import Lru
from freqcache_hf.models.backends import backend
from freqcache_hf.models.drafting import drafting
from freqcache_hf.pixels import frames_from_pixel_values

KEPT_LAYOUTS = 32  # InternNav's prompt draws one of 7 phrases before the current view: 7 layouts a frame count


def layout_key(request: Any) -> tuple:
    """What a prompt's M-RoPE positions depend on: its token ids, image grids and whether a
    mask and token types were given (a mask is all ones: padded prompts are refused)."""
    types = request.mm_token_type_ids
    return (
        request.input_ids.cpu().numpy().tobytes(), tuple(request.image_grid_thw.flatten().tolist()),
        request.attention_mask is None, None if types is None else types.cpu().numpy().tobytes(),
    )  # fmt: skip


@dataclass(frozen=True)
class ModelAdapter:
    """The model's parts the stages use.

    Attributes:
        model: the Qwen2.5-VL model (a subclass too).
        text_model: its language model (embeddings, decoder layers, final norm, rotary embedding).
        decoder: the language model with its M-RoPE, as the KV engine runs positions through it.
        stock_generate: the model class's own ``generate``, bound to the model.
        normalisation: the image processor's (mean, std), to undo into frames.
        positions: the M-RoPE positions of the latest prompt layouts (:meth:`rope_index`).
    """

    model: Qwen2_5_VLForConditionalGeneration
    text_model: torch.nn.Module
    decoder: engine.Decoder
    stock_generate: Callable[..., Any]
    normalisation: tuple[tuple[float, ...], tuple[float, ...]]
    positions: Lru[tuple[torch.Tensor, torch.Tensor]] = field(default_factory=lambda: Lru(KEPT_LAYOUTS))

    @classmethod
    def of(
        cls, model: Qwen2_5_VLForConditionalGeneration, normalisation: tuple[tuple[float, ...], tuple[float, ...]]
    ) -> ModelAdapter:
        text_model = backend().text_model(model)
        decoder = engine.Decoder(text_model, functools.partial(backend().rotary, model))
        return cls(model, text_model, decoder, type(model).generate.__get__(model), normalisation)

    @property
    def image_token_id(self) -> int:
        return self.model.config.image_token_id

    @property
    def markers(self) -> set[int]:
        """The vision start and end token ids."""
        config = self.model.config
        return {config.vision_start_token_id, config.vision_end_token_id}

    @property
    def merge_size(self) -> int:
        return self.model.config.vision_config.spatial_merge_size

    def layout(self, request: Any, keys: list[tuple]) -> tuple[PromptLayout, torch.Tensor]:
        """A request's token ids, M-RoPE positions (the model's own ``get_rope_index``) and image
        spans (``keys``: each image's identity), and the rope deltas the stock decode needs.
        A ValueError where the image tokens do not fit the grids."""
        positions, rope_deltas = self.rope_index(request)
        merge = self.merge_size
        grids = [(h // merge, w // merge) for _, h, w in request.image_grid_thw.tolist()]
        ids = request.input_ids[0]
        images = find_images(ids, self.image_token_id, grids, keys)
        return PromptLayout(ids, positions[:, 0], images), rope_deltas

    def rope_index(self, request: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """The model's ``get_rope_index`` of a request: M-RoPE positions ``(3, 1, L)`` and rope
        deltas. They depend on the token ids and grids alone, and a robot's prompts repeat a few
        layouts (the same text around the same number of frames), so the last few are kept."""
        key = layout_key(request)
        found = self.positions.get(key)
        if found is None:
            found = backend().rope_index(
                self.model, request.input_ids, request.image_grid_thw, request.attention_mask,
                request.mm_token_type_ids,
            )  # fmt: skip
            self.positions.put(key, found)
        return found

    def frame(self, pixels: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        """An image as the model saw it, ``(3, H, W)`` in [0, 1] (what the strategy analyses)."""
        mean, std = self.normalisation
        return frames_from_pixel_values(pixels, grid[None], self.model.config.vision_config, mean, std)[0]

    def image_features(self, pixels: torch.Tensor, grids: torch.Tensor) -> list[torch.Tensor]:
        """The vision tower's merged features, one ``(tokens, hidden)`` tensor per image."""
        return backend().image_features(self.model, pixels, grids)

    def empty_buffers(self, length: int, like: torch.Tensor) -> engine.KV:
        return engine.empty_buffers(self.text_model, length, like)

    def generate_from(
        self, buffers: engine.KV, rope_deltas: torch.Tensor, input_ids: torch.Tensor, kwargs: dict,
        drafts: Drafts | None = None,
    ) -> tuple[Any, Any, DraftCounts | None]:  # fmt: skip
        """The stock ``generate`` of ``input_ids`` from a cache holding ``buffers`` (every prompt
        position but the last): it computes the last prompt token and decodes as usual, or, with
        ``drafts``, verifies their drafts in Transformers' assisted mode (:mod:`.drafting`).
        Returns the output, the cache it filled and the drafting's counts (None: undrafted)."""
        cache = backend().make_cache(self.model, buffers)
        backend().set_rope_deltas(self.model, rope_deltas)
        stock = {
            "input_ids": input_ids,
            "attention_mask": torch.ones_like(input_ids),
            **backend().generate_kwargs(cache),
        }
        if drafts is None:
            return self.stock_generate(**stock, **kwargs), cache, None
        drafted = drafting(self.model, drafts.propose, drafts.longest, kwargs)
        with drafted as (drafted_kwargs, counts), backend().assisted_from_cache(self.model):
            output = self.stock_generate(**stock, **drafted_kwargs)
        return output, cache, counts

    @staticmethod
    def with_processor(kwargs: dict[str, Any], processor: Any) -> dict[str, Any]:
        """``generate``'s keyword arguments with ``processor`` after the call's own logits
        processors (a copy of their list)."""
        from transformers import LogitsProcessorList

        return {**kwargs, "logits_processor": LogitsProcessorList([*(kwargs.get("logits_processor") or []), processor])}

    def cache_kv(self, cache: Any) -> engine.KV:
        """Per layer, the keys and values a stock cache holds."""
        return backend().cache_kv(cache)
