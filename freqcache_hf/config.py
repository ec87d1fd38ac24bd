"""One settings value: everything that decides reuse, parsed and checked once, where it is given.

``from_pretrained(..., freqcache_config=...)``, ``model.freqcache.configure(...)`` and the command
line's ``--set`` each turn one mapping into a frozen :class:`Settings`; the controller and the
stages of a step read that value and never split or check a mapping again. A mapping's names
fall into three parts:

- the strategy's own: a :class:`~freqcache_hf.frequency.FrequencyConfig` field for the FreqCache
  family, ``threshold`` and ``top_k`` for the baselines (the strategy is built from them once);
- the model-aware checks' (:class:`~freqcache_hf.selection.checks.CheckSettings`; the FreqCache family reads them): the
  embedding check, the first-layer deviation check and the margin check, which read the model's
  own evidence, not the pixels;
- the KV engine's (:class:`~freqcache_hf.kv.config.CacheConfig`).

"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.frequency import FrequencyConfig
from freqcache_hf.kv.config import CacheConfig
from freqcache_hf.kv.config import setting_names as cache_setting_names
from freqcache_hf.selection.checks import CheckSettings, check_setting_names
from freqcache_hf.selection.registry import make_strategy, strategy_class, strategy_setting_names

if TYPE_CHECKING:
    from freqcache_hf.selection import ReuseStrategy

__all__ = ["CheckSettings", "Settings"]

MARGIN_SETTINGS = ("min_answer_margin", "margin_action", "margin_tokens")


@dataclass(frozen=True)
class Settings:
    """Every setting that decides reuse for one cache strategy, checked.

    Attributes:
        name: the ``cache_strategy``.
        given: the settings as given (names and values; a ``FrequencyConfig`` given as the
            fields that differ from its preset), what :meth:`replace` adds to and
            :meth:`to_json` reports.
        strategy: the strategy, built from its own part of ``given``.
        checks: the model-aware checks (None for a strategy that reads none: the baselines).
        cache: the KV engine's settings.
    """

    name: str
    given: Mapping[str, object]
    strategy: ReuseStrategy
    checks: CheckSettings | None
    cache: CacheConfig

    @classmethod
    def parse(cls, name: str, settings: Mapping[str, object] | FrequencyConfig | Settings | None = None) -> Settings:
        """Strategy ``name`` with ``settings`` (one mapping, or a ``FrequencyConfig`` of the
        strategy's own preset), every name and value checked: an unknown strategy or name, a wrong
        type, a value that can never act, or a setting the others switch off is one
        :class:`~freqcache_hf.errors.FreqCacheError`. ``Settings`` already parsed for ``name``
        are taken as they are."""
        checks_preset = strategy_class(name).checks_preset
        if isinstance(settings, Settings):
            if settings.name != name:
                raise FreqCacheError(f"these settings are strategy {settings.name!r}'s, not {name!r}'s")
            return settings
        own: Mapping[str, object] | FrequencyConfig = settings if isinstance(settings, FrequencyConfig) else {}
        given = _given(settings)
        _check_names(name, given)
        cache = {k: v for k, v in given.items() if k in cache_setting_names()}
        check_names = check_setting_names() if checks_preset is not None else []
        checks = {k: v for k, v in given.items() if k in check_names}
        if not isinstance(settings, FrequencyConfig):
            own = {k: v for k, v in given.items() if k not in cache and k not in checks}
        strategy = make_strategy(name, own)
        try:
            cache_config = CacheConfig().replace(cache)
            check_settings = None if checks_preset is None else _checks(name, checks_preset, checks)
        except ValueError as error:
            raise FreqCacheError(str(error)) from error
        return cls(name, given, strategy, check_settings, cache_config)

    def replace(self, changes: Mapping[str, object]) -> Settings:
        """These settings with ``changes`` on top, checked as a whole (a refused change leaves
        these as they are: they are frozen)."""
        return Settings.parse(self.name, {**self.given, **changes})

    def for_random_weights(self) -> Settings:
        """The margin check off where it is on and no margin setting was given: random weights
        put a near tie on nearly every answer token (:mod:`freqcache_hf.random_weights`)."""
        if self.checks is None or self.checks.min_answer_margin is None:
            return self
        if any(name in self.given for name in MARGIN_SETTINGS):
            return self
        return self.replace({"min_answer_margin": None})

    def to_json(self) -> dict[str, Any]:
        """``cache_strategy``, the strategy's settings as given (its checks' too) and the KV
        engine's whole config: ``Settings.parse(s["cache_strategy"], {**s["strategy"], **s["cache"]})``
        rebuilds these."""
        strategy = {k: v for k, v in self.given.items() if k not in cache_setting_names()}
        return {"cache_strategy": self.name, "strategy": strategy, "cache": dataclasses.asdict(self.cache)}


def _check_names(name: str, given: Mapping[str, object]) -> None:
    """Every name in ``given`` is one strategy ``name`` reads, or the KV engine's."""
    reads = strategy_setting_names(name)
    for setting in given:
        if setting not in reads and setting not in cache_setting_names():
            raise FreqCacheError(
                f"unknown setting {setting!r} for strategy {name!r}; its own: {', '.join(reads) or 'none'}; the "
                f"cache's: {', '.join(cache_setting_names())}"
            )


def _checks(name: str, preset: str, given: Mapping[str, object]) -> CheckSettings:
    checks = dataclasses.replace(CheckSettings.preset(preset), **given)  # type: ignore[arg-type]
    unread = checks.unread()
    for setting in sorted(set(given) & set(unread)):
        raise ValueError(f"strategy {name!r} does not read {setting}: {unread[setting]}")
    return checks


def _given(settings: Mapping[str, object] | FrequencyConfig | None) -> dict[str, object]:
    """Settings as names and values: a ``FrequencyConfig`` as the fields that differ from its preset."""
    if not isinstance(settings, FrequencyConfig):
        return dict(settings or {})
    preset = FrequencyConfig.preset(settings.preset_name)
    names = [f.name for f in dataclasses.fields(settings) if f.name != "preset_name"]
    return {name: getattr(settings, name) for name in names if getattr(settings, name) != getattr(preset, name)}
