"""The decode stage: the stock ``generate`` from the prefilled cache.

It computes the last prompt token (whose logits are the first answer token's) and decodes as
usual, with the call's own settings and logits processors. With the margin check on, a logits
processor that changes nothing keeps the first answer tokens' scores, after the call's own
processors, for the verifier (:mod:`freqcache_hf.step.verify`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from freqcache_hf.selection.checks import CheckSettings, answer_margin
from freqcache_hf.step.plan import ReusePlan
from freqcache_hf.step.prefill import Prefilled


@dataclass(frozen=True)
class Decoded:
    """``generate``'s output, the cache it filled (the prompt's K/V and the answer's) and the
    answer's margin: the smallest of its first ``margin_tokens`` tokens' (None: not read)."""

    output: Any
    cache: Any
    margin: float | None

    @property
    def sequences(self) -> torch.Tensor:
        """The output ids ``(1, L + answer)``, whatever ``generate`` was asked to return."""
        return self.output if isinstance(self.output, torch.Tensor) else self.output.sequences


class FirstScores:
    """A logits processor that keeps the first ``n`` scores it is given (the first answer
    tokens', after the processors before it) and changes nothing."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.scores: list[torch.Tensor] = []

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        if len(self.scores) < self.n:
            self.scores.append(scores.detach().clone())
        return scores


def decode(
    adapter: object, plan: ReusePlan, prefilled: Prefilled, kwargs: dict[str, Any], checks: CheckSettings | None
) -> Decoded:
    """The answer to ``plan``'s prompt from ``prefilled``'s K/V, with ``generate``'s ``kwargs``."""
    first = None
    if checks is not None and checks.min_answer_margin is not None:  # the margin check reads the first scores
        first = FirstScores(checks.margin_tokens)
        kwargs = adapter.with_processor(kwargs, first)
    output, cache = adapter.generate_from(prefilled.kv, plan.prompt.rope_deltas, plan.prompt.request.input_ids, kwargs)
    margin = min(answer_margin(scores) for scores in first.scores) if first and first.scores else None
    return Decoded(output, cache, margin)
