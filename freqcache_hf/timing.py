"""Wall-clock timing that waits for CUDA, so GPU work is counted where it is launched: one clock
for the controller's per-step sections and for the CLI's timed calls."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from typing import TypeVar

import torch

T = TypeVar("T")
SECTIONS = ("analysis", "vision", "checks", "prefill", "decode")  # a FreqCache step's latency split


class Clock:
    """Milliseconds since it was made, and per named section, synchronising CUDA at every
    reading when ``device`` is a CUDA device."""

    def __init__(self, device: torch.device, sections: tuple[str, ...] = SECTIONS) -> None:
        self.device = device
        self.ms: dict[str, float] = dict.fromkeys(sections, 0.0)
        self.start = self.now()

    def now(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    @contextlib.contextmanager
    def section(self, name: str) -> Iterator[None]:
        begin = self.now()
        try:
            yield
        finally:
            self.ms[name] += (self.now() - begin) * 1e3

    def elapsed_ms(self) -> float:
        return (self.now() - self.start) * 1e3

    def total(self) -> dict[str, float]:
        """Each section's milliseconds and ``total``, the time since the clock was made."""
        return {**self.ms, "total": self.elapsed_ms()}


def timed_call(fn: Callable[[], T], device: torch.device) -> tuple[T, float]:
    """Run ``fn`` and return its result and the elapsed milliseconds (a ``Clock`` around it)."""
    clock = Clock(device, sections=())
    result = fn()
    return result, clock.elapsed_ms()
