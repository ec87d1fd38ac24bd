"""The interface of a Transformers back-end: what FreqCache needs from a Qwen2.5-VL model."""

from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from typing import Any

import torch

from freqcache_hf.kv.engine import KV  # per layer, (keys, values)


class Backend(ABC):
    """One Transformers line's way of reaching into a Qwen2.5-VL model.

    Attributes:
        line: the Transformers line (``"4.51"``, ``"5.27"``).
        dtype_keyword: the ``from_pretrained`` keyword for the weights' dtype.
    """

    line: str
    dtype_keyword: str

    @abstractmethod
    def text_model(self, model: torch.nn.Module) -> torch.nn.Module:
        """The language model: ``embed_tokens``, ``layers`` (``input_layernorm``, ``self_attn``
        with ``q/k/v/o_proj`` and ``head_dim``, ``post_attention_layernorm``, ``mlp``) and
        ``rotary_emb``."""

    @abstractmethod
    def vision_tower(self, model: torch.nn.Module) -> torch.nn.Module:
        """The vision encoder (``visual``: patch embedding, blocks, merger)."""

    def load_keywords(self, cls: type) -> dict[str, Any]:
        """``from_pretrained`` keywords that load a Qwen2.5-VL checkpoint into ``cls`` (a subclass
        too) as into the stock class: none, unless the line needs them."""
        return {}

    @abstractmethod
    def image_features(
        self, model: torch.nn.Module, pixel_values: torch.Tensor, grid_thw: torch.Tensor
    ) -> list[torch.Tensor]:
        """The vision tower's merged features, one ``(tokens, hidden)`` tensor per image."""

    @abstractmethod
    def rope_index(
        self,
        model: torch.nn.Module,
        input_ids: torch.Tensor,
        image_grid_thw: torch.Tensor,
        attention_mask: torch.Tensor | None,
        mm_token_type_ids: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """M-RoPE position ids ``(3, 1, L)`` and rope deltas of a prompt (the model's own code)."""

    @abstractmethod
    def set_rope_deltas(self, model: torch.nn.Module, rope_deltas: torch.Tensor) -> None:
        """Store the rope deltas where the stock decode reads them."""

    @abstractmethod
    def rotary(
        self, model: torch.nn.Module, like: torch.Tensor, positions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """cos, sin ``(1, N, head_dim)`` of M-RoPE at ``positions`` ``(3, N)`` (or of a position
        change: the angles are linear in the position), M-RoPE sections applied, dtype of ``like``."""

    @abstractmethod
    def make_cache(self, model: torch.nn.Module, kv: KV) -> Any:
        """A stock ``DynamicCache`` holding ``kv`` (per layer ``(1, kv_heads, L, head_dim)``)."""

    @abstractmethod
    def cache_kv(self, cache: Any) -> KV:
        """Per layer, the keys and values a ``DynamicCache`` holds."""

    @abstractmethod
    def generate_kwargs(self, cache: Any) -> dict[str, Any]:
        """The keyword arguments that hand ``cache`` to the stock ``generate``."""

    def assisted_from_cache(self, model: torch.nn.Module) -> contextlib.AbstractContextManager[None]:
        """A context in which the stock assisted decoding (a draft verified per pass) starts
        from a cache that already holds the prompt but its last token: nothing to do unless the
        line needs it."""
        return contextlib.nullcontext()

    @abstractmethod
    def output_cache(self, output: Any) -> Any:
        """The cache a stock forward returned (``use_cache=True``)."""
