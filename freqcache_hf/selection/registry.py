"""Strategies by name. ``none`` is not a strategy: it leaves the model stock."""

from __future__ import annotations

import inspect
import typing
from collections.abc import Mapping

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.frequency import FrequencyConfig
from freqcache_hf.frequency.config import setting_names as frequency_setting_names
from freqcache_hf.names import NO_STRATEGY
from freqcache_hf.selection.ablations import FreqCacheFixedBudget, FreqCacheNoEdge, FreqCacheNoMigration
from freqcache_hf.selection.base import ReuseStrategy
from freqcache_hf.selection.baselines import NaiveFreqStrategy, VisualStrategy
from freqcache_hf.selection.checks import check_setting_names
from freqcache_hf.selection.freqcache import FreqCachePaperStrategy, FreqCacheStrategy
from freqcache_hf.validate import check_type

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


def strategy_class(name: object) -> type[ReuseStrategy]:
    """The registered strategy class of ``name``; an unknown name is a FreqCacheError listing the valid ones."""
    if not isinstance(name, str) or name not in STRATEGIES:
        raise FreqCacheError(f"unknown cache_strategy {name!r}; valid: {', '.join(strategy_names())}")
    return STRATEGIES[name]


def strategy_setting_names(name: str) -> list[str]:
    """The settings strategy ``name`` reads: its own (for the FreqCache family every
    ``FrequencyConfig`` field but those the strategy fixes, an ablation's switched-off module;
    for the others their constructor's arguments), then the model-aware checks' where it has
    them (:class:`~freqcache_hf.selection.checks.CheckSettings`)."""
    cls = STRATEGIES[name]
    if issubclass(cls, FreqCacheStrategy):
        own = [field for field in frequency_setting_names() if field not in cls.overrides]
    else:
        own = [arg for arg in inspect.signature(cls.__init__).parameters if arg != "self"]
    return own + (check_setting_names() if cls.checks_preset is not None else [])


def make_strategy(name: str, settings: FrequencyConfig | Mapping[str, object] | None = None) -> ReuseStrategy:
    """Build a registered strategy from its own settings (``freqcache_hf.config.Settings.parse``
    gives it its part of a mapping): for the FreqCache family, ``FrequencyConfig`` fields applied
    to the strategy's own preset (or a ``FrequencyConfig`` of that preset); for other strategies,
    their constructor arguments. Raises FreqCacheError (one line) for an unknown strategy or
    setting and for a value of the wrong type."""
    cls = strategy_class(name)
    try:
        if issubclass(cls, FreqCacheStrategy):
            return cls(settings)
        if isinstance(settings, FrequencyConfig):
            raise ValueError(f"strategy {name!r} takes a dict of its own settings, not a FrequencyConfig")
        return cls(**_checked_arguments(cls, dict(settings or {})))
    except ValueError as error:
        raise FreqCacheError(str(error)) from error


def _checked_arguments(cls: type[ReuseStrategy], settings: dict[str, object]) -> dict[str, object]:
    """A strategy's constructor arguments, checked against its signature and annotations."""
    hints = typing.get_type_hints(cls.__init__)
    known = strategy_setting_names(cls.name)
    for key, value in settings.items():
        if key not in known:
            raise ValueError(f"unknown setting {key!r} for strategy {cls.name!r}; known: {', '.join(known) or 'none'}")
        if key in hints:
            settings[key] = check_type(f"setting {key} of strategy {cls.name!r}", value, hints[key])
    return settings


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
