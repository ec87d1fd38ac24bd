"""The KV reuse engine: gather reused K/V from the last step, prefill only the rest.

Its names load on first use (``freqcache_hf.kv.config``, the engine's settings, needs no torch).
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "attend": "engine", "causal_mask": "engine", "empty_buffers": "engine", "gather_history": "engine",
    "partial_prefill": "engine", "ImageSpan": "layout", "PromptLayout": "layout", "find_images": "layout",
    "Match": "matching", "build_sources": "matching", "check_sources": "matching", "match_prompt": "matching",
    "check_rotary_is_a_rotation": "rope", "rotate": "rope", "rotate_half": "rope",
}  # fmt: skip

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'freqcache_hf.kv' has no attribute {name!r}")
    return getattr(importlib.import_module(f"freqcache_hf.kv.{_WHERE[name]}"), name)
