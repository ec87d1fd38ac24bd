"""freqcache-hf: training-free FreqCache token reuse for Qwen2.5-VL navigation models.

Importing the package installs ``from_pretrained(..., cache_strategy="freqcache")`` on
Transformers models (see :func:`enable`).
"""

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.frequency import FrequencyConfig
from freqcache_hf.models.patch import disable, enable
from freqcache_hf.selection import register_strategy, strategy_names

__version__ = "0.1.0"

enable()

__all__ = [
    "FreqCacheError",
    "FrequencyConfig",
    "__version__",
    "disable",
    "enable",
    "register_strategy",
    "strategy_names",
]
