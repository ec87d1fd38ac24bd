"""Token-selection strategies: which visual tokens of the current frame reuse cached K/V."""

from freqcache_hf.selection.base import ReuseStrategy, TokenPlan
from freqcache_hf.selection.freqcache import FreqCachePaperStrategy, FreqCacheStrategy
from freqcache_hf.selection.registry import (
    NO_STRATEGY,
    STRATEGIES,
    make_strategy,
    register_strategy,
    strategy_names,
    strategy_setting_names,
)

__all__ = [
    "NO_STRATEGY",
    "STRATEGIES",
    "FreqCachePaperStrategy",
    "FreqCacheStrategy",
    "ReuseStrategy",
    "TokenPlan",
    "make_strategy",
    "register_strategy",
    "strategy_names",
    "strategy_setting_names",
]
