"""Transformers 4.51 (InternNav's pin): the outer model holds ``visual`` and ``model`` (the text
decoder), ``get_rope_index`` and ``rope_deltas``; the rotary embedding returns one cos/sin per
M-RoPE axis, ``(3, B, N, D)``, combined by section afterwards; caches keep ``key_cache`` /
``value_cache`` lists and go to ``generate`` as ``past_key_values``."""

from __future__ import annotations

from typing import Any

import torch
from transformers import DynamicCache

from freqcache_hf.models.backends.base import KV, Backend


class Transformers451(Backend):
    line = "4.51"
    dtype_keyword = "torch_dtype"

    def text_model(self, model: torch.nn.Module) -> torch.nn.Module:
        return model.model

    def vision_tower(self, model: torch.nn.Module) -> torch.nn.Module:
        return model.visual

    def image_features(
        self, model: torch.nn.Module, pixel_values: torch.Tensor, grid_thw: torch.Tensor
    ) -> list[torch.Tensor]:
        features = model.visual(pixel_values.type(model.visual.dtype), grid_thw=grid_thw)
        merge = model.config.vision_config.spatial_merge_size
        return list(torch.split(features, (grid_thw.prod(-1) // merge**2).tolist()))

    def rope_index(
        self,
        model: torch.nn.Module,
        input_ids: torch.Tensor,
        image_grid_thw: torch.Tensor,
        attention_mask: torch.Tensor | None,
        mm_token_type_ids: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return model.get_rope_index(input_ids, image_grid_thw, None, None, attention_mask)

    def set_rope_deltas(self, model: torch.nn.Module, rope_deltas: torch.Tensor) -> None:
        model.rope_deltas = rope_deltas

    def rotary(
        self, model: torch.nn.Module, like: torch.Tensor, positions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        text_model = self.text_model(model)
        cos, sin = text_model.rotary_emb(like, positions.view(3, 1, -1))  # (3, 1, N, D): one per axis
        sections = list(text_model.config.rope_scaling["mrope_section"]) * 2
        # As apply_multimodal_rotary_pos_emb does: section k of the head dimension from axis k % 3.
        cos = torch.cat([part[k % 3] for k, part in enumerate(cos.split(sections, dim=-1))], dim=-1)
        sin = torch.cat([part[k % 3] for k, part in enumerate(sin.split(sections, dim=-1))], dim=-1)
        return cos, sin

    def make_cache(self, model: torch.nn.Module, kv: KV) -> Any:
        cache = DynamicCache()
        for index, (keys, values) in enumerate(kv):
            cache.update(keys, values, index)
        return cache

    def cache_kv(self, cache: Any) -> KV:
        return list(zip(cache.key_cache, cache.value_cache, strict=True))

    def generate_kwargs(self, cache: Any) -> dict[str, Any]:
        return {"past_key_values": cache}

    def output_cache(self, output: Any) -> Any:
        return output.past_key_values
