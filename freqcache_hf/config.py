"""One settings value: everything that decides reuse, parsed and checked once, where it is given.

``from_pretrained(..., freqcache_config=...)``, ``model.freqcache.configure(...)`` and the command
line's ``--set`` each turn one mapping into a frozen :class:`Settings`; the controller and the
stages of a step read that value and never split or check a mapping again. A mapping's names
fall into three parts:

- the strategy's own: a :class:`~freqcache_hf.frequency.FrequencyConfig` field for the FreqCache
  family, ``threshold`` and ``top_k`` for the baselines (the strategy is built from them once);
- the model-aware checks' (:class:`CheckSettings`; the FreqCache family reads them): the
  embedding check, the first-layer deviation check and the margin check, which read the model's
  own evidence, not the pixels;
- the KV engine's (:class:`~freqcache_hf.kv.config.CacheConfig`).

Importing this module costs no torch: the strategy registry loads when a value is parsed.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.kv.config import CacheConfig
from freqcache_hf.kv.config import setting_names as cache_setting_names
from freqcache_hf.validate import check_type

if TYPE_CHECKING:
    from freqcache_hf.frequency import FrequencyConfig
    from freqcache_hf.selection import ReuseStrategy

MarginAction = Literal["now", "next"]
MARGIN_SETTINGS = ("min_answer_margin", "margin_action", "margin_tokens")


@dataclass(frozen=True)
class CheckSettings:
    """The model-aware checks (:mod:`freqcache_hf.selection.checks`); each can only take reuses away.

    Attributes:
        min_feature_cosine: the embedding check (not in the paper; ``None``: off): a planned
            reuse of the current view is kept only where the token's vision-encoder output (the
            language model's input) has at least this cosine similarity, in [-1, 1], with the
            input its cached K/V were computed from. The vision tower then runs on the current
            view every step.
        kv_recompute_share: the first-layer deviation check (CacheBlend's selection; 0: off): of
            the planned reuses, this share with the largest first-layer K/V deviation (new K/V
            against the cached ones' inputs through layer 0's projections) is recomputed.
        min_answer_margin: the margin check (Gated VLA-Cache; ``None``: off): a step whose
            prompt holds visual K/V that are not stock's own and whose answer margin (the
            smallest logit margin, top 1 less top 2 after the call's own logits processors and
            before sampling's temperature or top-k/top-p, of its first ``margin_tokens`` tokens)
            is below this is computed again from stock's own K/V. A margin is a log-probability
            ratio, so 0.1 means the two likeliest tokens lie within 10 % of each other.
        margin_tokens: how many of the answer's first tokens the margin check reads (2, the
            default: a navigation answer's row and column, a near tie in either).
        margin_action: ``now`` (the step again, only its exact prefix's depth-0 K/V reused, which
            are stock's own: its answer is full compute's) or ``next`` (the answer stands, the
            next step runs in full).

    The default values are the measured default preset's (docs/default-preset.md: the embedding
    check at 0.99, sections 8; the margin check at 0.15 over two tokens, section 12); the paper
    preset has neither (:meth:`off`).
    """

    min_feature_cosine: float | None = 0.99
    kv_recompute_share: float = 0.0
    min_answer_margin: float | None = 0.15
    margin_action: MarginAction = "now"
    margin_tokens: int = 2

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for field in dataclasses.fields(self):
            value = check_type(f"check setting {field.name}", getattr(self, field.name), hints[field.name])
            object.__setattr__(self, field.name, value)
        cosine, share, margin = self.min_feature_cosine, self.kv_recompute_share, self.min_answer_margin
        if cosine is not None and not -1.0 <= cosine <= 1.0:
            raise ValueError(f"min_feature_cosine is a cosine, in [-1, 1] (or None: off), got {cosine}")
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"kv_recompute_share is a share of the planned reuses, in [0, 1], got {share}")
        if margin is not None and margin < 0:
            raise ValueError(f"min_answer_margin is a logit margin, 0 or more (or None: off), got {margin}")
        if self.margin_tokens < 1:
            raise ValueError(f"margin_tokens is a count of answer tokens, at least 1, got {self.margin_tokens}")

    @classmethod
    def preset(cls, name: str) -> CheckSettings:
        """``default`` (the measured default's checks) or ``off`` (the paper's: none)."""
        return cls() if name == "default" else cls(min_feature_cosine=None, min_answer_margin=None)

    @property
    def needs_features(self) -> bool:
        """Whether a check reads the current view's features (the vision tower then runs every step)."""
        return self.min_feature_cosine is not None or self.kv_recompute_share > 0

    def unread(self) -> dict[str, str]:
        """The settings the others leave unused, each with the reason (a value given for one is refused)."""
        if self.min_answer_margin is None:
            reason = "min_answer_margin is not set (the margin check is off)"
            return {"margin_action": reason, "margin_tokens": reason}
        return {}


def check_setting_names() -> list[str]:
    """Every field of :class:`CheckSettings`."""
    return [field.name for field in dataclasses.fields(CheckSettings)]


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
        from freqcache_hf.frequency import FrequencyConfig
        from freqcache_hf.selection.registry import make_strategy, strategy_class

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
    from freqcache_hf.selection.registry import strategy_setting_names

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
    from freqcache_hf.frequency import FrequencyConfig

    if not isinstance(settings, FrequencyConfig):
        return dict(settings or {})
    preset = FrequencyConfig.preset(settings.preset_name)
    names = [f.name for f in dataclasses.fields(settings) if f.name != "preset_name"]
    return {name: getattr(settings, name) for name in names if getattr(settings, name) != getattr(preset, name)}
