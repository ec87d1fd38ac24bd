"""``GET /metrics``: Prometheus's text format, written by hand (counters, gauges, one latency
histogram); read on the event loop, updated there as each step's response is made."""

from __future__ import annotations

from collections import Counter
from typing import Any

BUCKETS_S = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class Metrics:
    """The counters behind ``/metrics``."""

    def __init__(self) -> None:
        self.requests: Counter[tuple[str, int]] = Counter()  # (route, status)
        self.steps: Counter[str] = Counter()  # by route
        self.visual_tokens = self.reused_tokens = 0
        self.recomputed: Counter[str] = Counter()  # visual tokens, by reason
        self.buckets = [0] * len(BUCKETS_S)
        self.latency_sum_s, self.latency_count = 0.0, 0

    def request(self, route: str, status: int) -> None:
        """One request answered with ``status``."""
        self.requests[(route, status)] += 1

    def step(self, route: str, record: dict | None, seconds: float) -> None:
        """One step: its record's visual tokens (None on the stock arm) and its seconds."""
        self.steps[route] += 1
        if record is not None:
            self.visual_tokens += record["n_tokens"]
            self.reused_tokens += record["n_reused"]
            self.recomputed.update(record["recomputed"])
        for index, bound in enumerate(BUCKETS_S):
            self.buckets[index] += seconds <= bound
        self.latency_sum_s += seconds
        self.latency_count += 1

    def render(self, gauges: dict[str, Any], counters: dict[str, Any]) -> str:
        """The text page; ``gauges`` and ``counters``: name to value (sessions, bytes held, ...)."""
        lines = ["# TYPE freqcache_requests_total counter"]
        lines += [
            f'freqcache_requests_total{{route="{r}",status="{s}"}} {n}' for (r, s), n in sorted(self.requests.items())
        ]
        lines.append("# TYPE freqcache_steps_total counter")
        lines += [f'freqcache_steps_total{{route="{r}"}} {n}' for r, n in sorted(self.steps.items())]
        lines += [
            "# TYPE freqcache_visual_tokens_total counter",
            f"freqcache_visual_tokens_total {self.visual_tokens}",
            "# TYPE freqcache_reused_tokens_total counter",
            f"freqcache_reused_tokens_total {self.reused_tokens}",
            "# TYPE freqcache_recomputed_tokens_total counter",
        ]
        lines += [f'freqcache_recomputed_tokens_total{{reason="{r}"}} {n}' for r, n in sorted(self.recomputed.items())]
        lines.append("# TYPE freqcache_step_seconds histogram")
        lines += [
            f'freqcache_step_seconds_bucket{{le="{b:g}"}} {n}' for b, n in zip(BUCKETS_S, self.buckets, strict=True)
        ]
        lines += [
            f'freqcache_step_seconds_bucket{{le="+Inf"}} {self.latency_count}',
            f"freqcache_step_seconds_sum {self.latency_sum_s:.6f}",
            f"freqcache_step_seconds_count {self.latency_count}",
        ]
        for kind, values in (("gauge", gauges), ("counter", counters)):
            for name, value in values.items():
                lines += [f"# TYPE freqcache_{name} {kind}", f"freqcache_{name} {value}"]
        return "\n".join(lines) + "\n"
