"""One least-recently-used map with a budget, for what a session keeps: the frame store's K/V
(bounded by bytes) and the vision features (bounded by count)."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

V = TypeVar("V")


class Lru(Generic[V]):
    """Values by key, least recently used first; ``total`` (the sum of ``size(value)``) is kept
    within ``budget`` by evicting from the old end after every ``put`` (and on ``shrink``)."""

    def __init__(self, budget: int, size: Callable[[V], int] = lambda _: 1) -> None:
        self.budget, self.size = budget, size
        self.entries: OrderedDict[Hashable, V] = OrderedDict()
        self.total = 0

    def __len__(self) -> int:
        return len(self.entries)

    def __contains__(self, key: Hashable) -> bool:
        return key in self.entries

    def get(self, key: Hashable) -> V | None:
        """The value of ``key`` (now the most recently used), or None."""
        value = self.entries.get(key)
        if value is not None:
            self.entries.move_to_end(key)
        return value

    def put(self, key: Hashable, value: V) -> None:
        """Keep ``value`` as the most recently used (replacing an older one), then shrink."""
        self.drop(key)
        self.entries[key] = value
        self.total += self.size(value)
        self.shrink()

    def drop(self, key: Hashable) -> None:
        value = self.entries.pop(key, None)
        if value is not None:
            self.total -= self.size(value)

    def shrink(self) -> None:
        """Evict least recently used values until ``total`` fits ``budget``."""
        while self.entries and self.total > self.budget:
            _, value = self.entries.popitem(last=False)
            self.total -= self.size(value)
