"""freqcache-hf: training-free FreqCache token reuse for Qwen2.5-VL navigation models.

Importing the package installs ``from_pretrained(..., cache_strategy="freqcache")`` on
Transformers models (see :func:`enable`). The import itself is light: torch and Transformers are
imported when first needed (the patch goes in as Transformers' model code loads), so the
command line answers at once where it needs no model.
"""

from __future__ import annotations

from typing import Any

from freqcache_hf.errors import FreqCacheError, FreqCacheWarning
from freqcache_hf.models.patch import disable, enable, enable_on_import

__version__ = "0.1.0"

enable_on_import()

__all__ = [
    "FreqCacheError",
    "FreqCacheWarning",
    "FrequencyConfig",
    "Settings",
    "__version__",
    "attached",
    "disable",
    "enable",
    "make_controller",
    "register_strategy",
    "strategy_names",
]


def __getattr__(name: str) -> Any:
    """The names that need torch, imported on first use."""
    if name == "FrequencyConfig":
        from freqcache_hf.frequency import FrequencyConfig

        return FrequencyConfig
    if name == "Settings":
        from freqcache_hf.config import Settings

        return Settings
    if name in ("attached", "make_controller"):
        from freqcache_hf.models import qwen2_5_vl

        return getattr(qwen2_5_vl, name)
    if name in ("register_strategy", "strategy_names"):
        from freqcache_hf import selection

        return getattr(selection, name)
    raise AttributeError(f"module 'freqcache_hf' has no attribute {name!r}")
