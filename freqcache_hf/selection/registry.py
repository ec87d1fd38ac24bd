"""Strategies by name. ``none`` is not a strategy: it leaves the model stock."""

from __future__ import annotations

from freqcache_hf.frequency import FrequencyConfig
from freqcache_hf.selection.base import ReuseStrategy
from freqcache_hf.selection.freqcache import FreqCachePaperStrategy, FreqCacheStrategy

NO_STRATEGY = "none"

STRATEGIES: dict[str, type[ReuseStrategy]] = {}


def register_strategy(cls: type[ReuseStrategy]) -> type[ReuseStrategy]:
    """Register a strategy class under its ``name`` (usable as a class decorator)."""
    if not getattr(cls, "name", None) or cls.name == NO_STRATEGY:
        raise ValueError(f"a strategy needs a name other than {NO_STRATEGY!r}")
    STRATEGIES[cls.name] = cls
    return cls


def strategy_names() -> list[str]:
    """Every valid ``cache_strategy`` value, ``none`` first."""
    return [NO_STRATEGY, *sorted(STRATEGIES)]


def make_strategy(name: str, config: FrequencyConfig | dict | None = None) -> ReuseStrategy:
    """Build a registered strategy; ``config`` (a FrequencyConfig or a dict of overrides) goes to
    strategies that take one."""
    if name not in STRATEGIES:
        raise ValueError(f"unknown cache_strategy {name!r}; valid: {', '.join(strategy_names())}")
    cls = STRATEGIES[name]
    if issubclass(cls, FreqCacheStrategy):
        if isinstance(config, dict):
            config = FrequencyConfig.preset(cls.preset, **config)
        return cls(config)
    if config is not None:
        raise ValueError(f"strategy {name!r} takes no freqcache_config")
    return cls()


register_strategy(FreqCacheStrategy)
register_strategy(FreqCachePaperStrategy)
