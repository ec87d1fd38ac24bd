"""``model.freqcache`` for a model loaded with ``cache_strategy="none"`` (or ``None``): the model
stays stock, and every call a navigation loop makes on FreqCache's controller still works, so an
A/B loop of stock against FreqCache runs the same code on both arms. Settings are checked as
FreqCache's controller checks them (a bad one fails on both arms) and change nothing here, and
``reset`` refuses a session name that never ran, as FreqCache's controller does."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from freqcache_hf.errors import FreqCacheError, check_session_known
from freqcache_hf.models.settings import CacheSettings
from freqcache_hf.names import NO_STRATEGY


class StockController(CacheSettings):
    """Sessions and records of a stock model: nothing is kept, nothing is recorded.

    Attributes:
        strategy_name: ``"none"``; strategy, checks: None.
        sessions: always empty (a stock model keeps no history).
        last_step, last_frame, last_plan: always None (FreqCache planned nothing).
        latent_start_ids: always empty (no cached latent pass).
    """

    strategy_name = NO_STRATEGY
    strategy = None
    checks = None
    last_step = None
    last_frame = None
    last_plan = None

    def __init__(self, model: Any) -> None:
        from freqcache_hf.kv.config import CacheConfig  # the model is loaded: torch is in already

        self.model = model
        self.config = CacheConfig()
        self.sessions: dict[str, Any] = {}
        self.latent_start_ids: list[int] = []
        self._names: set[str] = set()  # every session block entered, for reset

    @contextlib.contextmanager
    def session(self, name: str) -> Iterator[None]:
        """Nothing is kept (a stock model has no history); the name is remembered for ``reset``."""
        self._names.add(name)
        yield None

    def reset(self, name: str | None = None) -> None:
        """Nothing to forget; a name no ``session`` block has used is refused, as on FreqCache's arm."""
        check_session_known(name, self._names)

    def close(self, name: str) -> None:
        """Forget the name (a stock model keeps no history), as FreqCache's controller does."""
        self._names.discard(name)

    @contextlib.contextmanager
    def counting_flops(self) -> Iterator[None]:
        """A no-op: a stock model writes no step records to count into."""
        yield None

    def configure(self, **settings: Any) -> Any:
        """Settings checked as FreqCache's controller checks them, then unused: the KV engine's
        by :class:`~freqcache_hf.kv.config.CacheConfig`, each of a strategy's (``alpha_max``,
        ``threshold``, ...) against the strategies that read it, one of which must take its value.
        A bad name or value raises FreqCacheError on both arms of an A/B loop."""
        from freqcache_hf.kv.config import split_settings

        strategy_part, cache = split_settings(settings)
        for name, value in strategy_part.items():
            _check_strategy_setting(name, value)
        return super().configure(**cache)

    def settings(self) -> dict[str, Any]:
        """As FreqCache's controller reports them: no strategy, the (unused) cache config."""
        import dataclasses

        return {"cache_strategy": self.strategy_name, "strategy": {}, "cache": dataclasses.asdict(self.config)}

    def detach(self) -> None:
        """Drop ``model.freqcache``: nothing else was replaced."""
        if getattr(self.model, "freqcache", None) is self:
            del self.model.freqcache

    def generate(self, *args: Any, **kwargs: Any) -> Any:
        """The model's own ``generate`` (which ``model.generate`` is too)."""
        return self.model.generate(*args, **kwargs)

    def stock_generate(self, *args: Any, **kwargs: Any) -> Any:
        """The model's own ``generate`` (which ``model.generate`` is too)."""
        return self.model.generate(*args, **kwargs)

    def generate_latents(self, *args: Any, **kwargs: Any) -> Any:
        """The model's own latent pass (InternVLA-N1's ``generate_latents``), if it has one."""
        method = getattr(self.model, "generate_latents", None)
        if method is None:
            raise FreqCacheError(
                f"{type(self.model).__name__} has no latent pass (InternVLA-N1's generate_latents): nothing to run"
            )
        return method(*args, **kwargs)


def _check_strategy_setting(name: str, value: Any) -> None:
    """``name=value`` taken by at least one strategy that reads ``name`` (else the first one's error)."""
    from freqcache_hf.config import Settings
    from freqcache_hf.selection import STRATEGIES, strategy_setting_names

    readers = [strategy for strategy in STRATEGIES if name in strategy_setting_names(strategy)]
    if not readers:
        raise FreqCacheError(f"unknown setting {name!r}: no cache strategy reads it")
    errors = []
    for strategy in readers:
        try:
            Settings.parse(strategy, {name: value})
            return
        except FreqCacheError as error:
            errors.append(error)
    raise errors[0]
