"""Strategies by name. ``none`` is not a strategy: it leaves the model stock."""

from __future__ import annotations

from freqcache_hf.frequency import FrequencyConfig
from freqcache_hf.selection.ablations import FreqCacheFixedBudget, FreqCacheNoEdge, FreqCacheNoMigration
from freqcache_hf.selection.base import ReuseStrategy
from freqcache_hf.selection.baselines import NaiveFreqStrategy, VisualStrategy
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
    """Every valid ``cache_strategy`` value, ``none`` first, then in registration order."""
    return [NO_STRATEGY, *STRATEGIES]


def make_strategy(name: str, config: FrequencyConfig | dict | None = None) -> ReuseStrategy:
    """Build a registered strategy. ``config``: for the FreqCache family a ``FrequencyConfig`` or
    a dict of its fields; for other strategies a dict of constructor arguments."""
    if name not in STRATEGIES:
        raise ValueError(f"unknown cache_strategy {name!r}; valid: {', '.join(strategy_names())}")
    cls = STRATEGIES[name]
    if issubclass(cls, FreqCacheStrategy):
        return cls(config)
    if isinstance(config, FrequencyConfig):
        raise ValueError(f"strategy {name!r} takes a dict of its own settings, not a FrequencyConfig")
    try:
        return cls(**(config or {}))
    except TypeError as error:
        raise ValueError(f"bad settings for strategy {name!r}: {error}") from error


for _strategy in (
    FreqCacheStrategy,
    FreqCachePaperStrategy,
    FreqCacheNoMigration,
    FreqCacheNoEdge,
    FreqCacheFixedBudget,
    NaiveFreqStrategy,
    VisualStrategy,
):
    register_strategy(_strategy)
