"""``model.freqcache`` for a model loaded with ``cache_strategy="none"`` (or ``None``): the model
stays stock, and the calls a navigation loop makes on FreqCache's controller still work, so an
A/B loop of stock against FreqCache runs the same code on both arms."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from freqcache_hf.names import NO_STRATEGY


class StockController:
    """Sessions and records of a stock model: nothing is kept, nothing is recorded.

    Attributes:
        strategy_name: ``"none"``.
        last_step, last_frame, last_plan: always None (FreqCache planned nothing).
    """

    strategy_name = NO_STRATEGY
    last_step = None
    last_frame = None
    last_plan = None

    def __init__(self, model: Any) -> None:
        self.model = model

    @contextlib.contextmanager
    def session(self, name: str) -> Iterator[None]:
        """A no-op: a stock model keeps no history."""
        yield None

    def reset(self, name: str | None = None) -> None:
        """A no-op: a stock model keeps no history."""

    def stock_generate(self, *args: Any, **kwargs: Any) -> Any:
        """The model's own ``generate`` (which ``model.generate`` is too)."""
        return self.model.generate(*args, **kwargs)
