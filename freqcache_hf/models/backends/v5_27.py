"""Transformers 5.27: ``model.model`` holds ``visual`` and ``language_model``; ``get_rope_index``
takes ``mm_token_type_ids``; the rotary embedding applies the M-RoPE sections itself; caches are
``DynamicCache(ddp_cache_data=...)`` with ``.layers`` and go to ``generate`` as ``cache``."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch
from transformers import DynamicCache

from freqcache_hf.models.backends.base import KV, Backend

# The names every published Qwen2.5-VL checkpoint has (``model.layers``, ``visual``) mapped to this
# line's modules, as Transformers maps them for its own class.
LEGACY_LAYOUT = {r"^model\.(?!language_model\.|visual\.)": "model.language_model.", r"^visual\.": "model.visual."}


class Transformers527(Backend):
    line = "5.27"
    dtype_keyword = "dtype"

    def text_model(self, model: torch.nn.Module) -> torch.nn.Module:
        return model.model.language_model

    def vision_tower(self, model: torch.nn.Module) -> torch.nn.Module:
        return model.model.visual

    def load_keywords(self, cls: type) -> dict[str, Any]:
        # Transformers 5 converts those names only for classes of its own: a subclass defined
        # elsewhere (InternVLA-N1's, a user's fine-tune) would load its language model as missing,
        # randomly initialised weights.
        return {"key_mapping": LEGACY_LAYOUT} if cls.is_custom_code() else {}

    def image_features(
        self, model: torch.nn.Module, pixel_values: torch.Tensor, grid_thw: torch.Tensor
    ) -> list[torch.Tensor]:
        return list(model.model.get_image_features(pixel_values, grid_thw).pooler_output)

    def rope_index(
        self,
        model: torch.nn.Module,
        input_ids: torch.Tensor,
        image_grid_thw: torch.Tensor,
        attention_mask: torch.Tensor | None,
        mm_token_type_ids: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if mm_token_type_ids is None:
            mm_token_type_ids = (input_ids == model.config.image_token_id).to(torch.int32)
        return model.model.get_rope_index(
            input_ids, mm_token_type_ids, image_grid_thw=image_grid_thw, attention_mask=attention_mask
        )

    def set_rope_deltas(self, model: torch.nn.Module, rope_deltas: torch.Tensor) -> None:
        model.model.rope_deltas = rope_deltas

    def rotary(
        self, model: torch.nn.Module, like: torch.Tensor, positions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.text_model(model).rotary_emb(like, positions.view(3, 1, -1))

    def make_cache(self, model: torch.nn.Module, kv: KV) -> Any:
        return DynamicCache(ddp_cache_data=kv, config=model.config)

    def cache_kv(self, cache: Any) -> KV:
        return [(layer.keys, layer.values) for layer in cache.layers]

    def generate_kwargs(self, cache: Any) -> dict[str, Any]:
        return {"cache": cache}

    @contextlib.contextmanager
    def assisted_from_cache(self, model: torch.nn.Module) -> Iterator[None]:
        # This line's assisted decoding feeds its first pass the whole prompt (only the plain
        # decode's prefill slices off what the cache holds): the instance's input preparation
        # slices the first pass as the later ones, for the enclosed call, and goes in ``finally``.
        stock = type(model).prepare_inputs_for_generation

        def prepare(input_ids: torch.Tensor, next_sequence_length: int | None = None, **kwargs: Any) -> Any:
            cache = kwargs.get("cache")
            if next_sequence_length is None and cache is not None and cache.get_seq_length() > 0:
                next_sequence_length = input_ids.shape[1] - cache.get_seq_length()
            return stock(model, input_ids, next_sequence_length=next_sequence_length, **kwargs)

        model.prepare_inputs_for_generation = prepare
        try:
            yield
        finally:
            vars(model).pop("prepare_inputs_for_generation", None)

    def output_cache(self, output: Any) -> Any:
        return output.cache
