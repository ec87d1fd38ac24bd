"""``model.freqcache`` for a model loaded with ``cache_strategy="none"`` (or ``None``): the model
stays stock, and every call a navigation loop makes on FreqCache's controller still works, so an
A/B loop of stock against FreqCache runs the same code on both arms. Settings are checked as
FreqCache's controller checks them (a bad one fails on both arms) and change nothing here."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.models.settings import CacheSettings
from freqcache_hf.names import NO_STRATEGY


class StockController(CacheSettings):
    """Sessions and records of a stock model: nothing is kept, nothing is recorded.

    Attributes:
        strategy_name: ``"none"``; strategy: None.
        sessions: always empty (a stock model keeps no history).
        last_step, last_frame, last_plan: always None (FreqCache planned nothing).
        latent_start_ids: always empty (no cached latent pass).
    """

    strategy_name = NO_STRATEGY
    strategy = None
    last_step = None
    last_frame = None
    last_plan = None

    def __init__(self, model: Any) -> None:
        from freqcache_hf.kv.config import CacheConfig  # the model is loaded: torch is in already

        self.model = model
        self.config = CacheConfig()
        self.sessions: dict[str, Any] = {}
        self.latent_start_ids: list[int] = []

    @contextlib.contextmanager
    def session(self, name: str) -> Iterator[None]:
        """A no-op: a stock model keeps no history."""
        yield None

    def reset(self, name: str | None = None) -> None:
        """A no-op: a stock model keeps no history."""

    @contextlib.contextmanager
    def counting_flops(self) -> Iterator[None]:
        """A no-op: a stock model writes no step records to count into."""
        yield None

    def configure(self, **settings: Any) -> Any:
        """The KV engine's settings checked as FreqCache's controller checks them; a strategy's
        settings (``alpha_max``, ``threshold``, ...) checked by name, since there is no strategy
        to check their values against: both then change nothing here."""
        from freqcache_hf.kv.config import split_settings
        from freqcache_hf.selection import STRATEGIES, strategy_setting_names

        strategy_part, cache = split_settings(settings)
        known = {name for strategy in STRATEGIES for name in strategy_setting_names(strategy)}
        unknown = [name for name in strategy_part if name not in known]
        if unknown:
            raise FreqCacheError(f"unknown setting {unknown[0]!r}: no cache strategy reads it")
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
