"""Reference values from the stock model, for tests that compare FreqCache against it."""

from __future__ import annotations

from typing import Any

import torch

from freqcache_hf.models.backends import backend


def stock_kv(model: torch.nn.Module, inputs: Any, layer: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Keys and values of ``layer`` from a stock forward over ``inputs`` (processor outputs)."""
    output = model(**inputs, use_cache=True)
    return backend().cache_kv(backend().output_cache(output))[layer]
