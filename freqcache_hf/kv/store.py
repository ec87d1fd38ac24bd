"""The episode's frame store: the K/V of every image a session computed, kept by picture.

InternNav re-samples its history frames every step (``np.linspace`` over the steps so far), so
about a third of a prompt's history frames were not in the last prompt, although each went
through the model as the current frame of its own step. The store keeps each image's K/V (all
layers) with the M-RoPE positions its keys were rotated for and the depth of each token (see
:mod:`freqcache_hf.kv.depth`), so that any later prompt of the session can take them wherever
the image sits, moved by re-rotation. It is bounded by bytes, least recently used out first.

With ``location="host"`` the entries live in host memory (pinned when CUDA is there) and are
copied to the model's device with ``non_blocking`` when used; ``"device"`` keeps them beside the
model. Nothing here imports Transformers.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import torch

from freqcache_hf.kv.config import CacheConfig
from freqcache_hf.kv.engine import KV
from freqcache_hf.kv.lru import Lru


@dataclass
class StoredImage:
    """One image's K/V as some step computed them.

    Attributes:
        kv: per layer, keys and values ``(1, kv_heads, n, head_dim)``; keys rotated for
            ``positions``.
        positions: ``(3, n)`` M-RoPE positions the keys were computed at.
        origin_depth: ``(n,)`` each token's origin depth (:mod:`freqcache_hf.kv.depth`).
        grid: the image's token grid ``(h, w)``.
    """

    kv: KV
    positions: torch.Tensor
    origin_depth: torch.Tensor
    grid: tuple[int, int]

    @property
    def nbytes(self) -> int:
        tensors = [t for pair in self.kv for t in pair]
        return sum(t.numel() * t.element_size() for t in tensors)

    def kv_on(self, device: torch.device) -> KV:
        """The K/V on ``device`` (a non-blocking copy from pinned host memory)."""
        return [(k.to(device, non_blocking=True), v.to(device, non_blocking=True)) for k, v in self.kv]


class FrameStore:
    """Images' K/V by picture key, least recently used first, within ``config.max_bytes`` (an
    :class:`~freqcache_hf.kv.lru.Lru` by bytes)."""

    def __init__(self, config: CacheConfig) -> None:
        self._lru: Lru[StoredImage] = Lru(config.max_bytes, size=lambda entry: entry.nbytes)
        self._config = config

    @property
    def config(self) -> CacheConfig:
        return self._config

    @config.setter
    def config(self, config: CacheConfig) -> None:
        """A new config takes effect at the next ``put`` or ``shrink``."""
        self._config, self._lru.budget = config, config.max_bytes

    @property
    def entries(self) -> OrderedDict[tuple, StoredImage]:
        return self._lru.entries  # type: ignore[return-value]

    @property
    def nbytes(self) -> int:
        return self._lru.total

    def __len__(self) -> int:
        return len(self._lru)

    def __contains__(self, key: tuple) -> bool:
        return key in self._lru

    def get(self, key: tuple) -> StoredImage | None:
        """The entry of ``key`` (now the most recently used), or None."""
        return self._lru.get(key)

    def put(
        self,
        key: tuple,
        kv: KV,
        span: slice,
        positions: torch.Tensor,
        origin_depth: torch.Tensor,
        grid: tuple[int, int],
    ) -> None:
        """Keep a copy of positions ``span`` of ``kv`` as the image ``key`` (replacing an older
        entry), then evict the least recently used entries beyond the budget."""
        if self.config.max_bytes == 0:
            return
        self._lru.put(key, StoredImage(
            kv=self._copy_span(kv, span),
            positions=positions[:, span].clone(),
            origin_depth=origin_depth[span].clone(),
            grid=grid,
        ))  # fmt: skip

    def shrink(self) -> None:
        """Evict least recently used entries until the store fits its budget."""
        self._lru.shrink()

    def _copy_span(self, kv: KV, span: slice) -> KV:
        """Every layer's K/V at ``span``, copied where the store keeps them: in one operation
        when all have one device, dtype and shape (one buffer, each tensor a view of it; one
        copy per tensor was most of a step's commit), else tensor by tensor."""
        parts = [t[:, :, span] for pair in kv for t in pair]
        if len({(t.device, t.dtype, t.shape) for t in parts}) == 1:
            stacked = torch.stack(parts)  # a copy already
            parts = list((stacked if self._kept_where_computed(stacked) else self._to_host(stacked)).unbind(0))
        else:
            parts = [t.clone() if self._kept_where_computed(t) else self._to_host(t) for t in parts]
        return list(zip(parts[0::2], parts[1::2], strict=True))

    def _kept_where_computed(self, tensor: torch.Tensor) -> bool:
        return self.config.location == "device" or tensor.device.type == "cpu"

    @staticmethod
    def _to_host(tensor: torch.Tensor) -> torch.Tensor:
        host = torch.empty(tensor.shape, dtype=tensor.dtype, pin_memory=torch.cuda.is_available())
        return host.copy_(tensor, non_blocking=True)
