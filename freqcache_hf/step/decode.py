"""The decode stage: the stock ``generate`` from the prefilled cache.

It computes the last prompt token (whose logits are the first answer token's) and decodes as
usual, with the call's own settings and logits processors; with ``drafts`` (the session's
earlier answers, :mod:`freqcache_hf.drafting`) it verifies a draft of several tokens per
forward pass, and keeps exactly the tokens undrafted decoding chooses. With the margin check on,
a logits processor that changes nothing keeps the first answer tokens' scores, after the call's
own processors, for the verifier (:mod:`freqcache_hf.step.verify`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from freqcache_hf.drafting import DraftCounts, Drafts
from freqcache_hf.selection.checks import CheckSettings, answer_margin
from freqcache_hf.step.plan import ReusePlan
from freqcache_hf.step.prefill import Prefilled


@dataclass(frozen=True)
class Decoded:
    """``generate``'s output, the cache it filled (the prompt's K/V and the answer's), the
    answer's margin (the smallest of its first ``margin_tokens`` tokens'; None: not read) and
    the decode's forward passes and drafts."""

    output: Any
    cache: Any
    margin: float | None
    counts: DraftCounts

    @property
    def sequences(self) -> torch.Tensor:
        """The output ids ``(1, L + answer)``, whatever ``generate`` was asked to return."""
        return output_ids(self.output)


def output_ids(output: Any) -> torch.Tensor:
    """``generate``'s output ids, from a tensor or a ``return_dict_in_generate`` output."""
    return output if isinstance(output, torch.Tensor) else output.sequences


class FirstScores:
    """A logits processor that keeps the scores it is given (after the processors before it)
    for the first ``n`` answer tokens, by the answer before them, and changes nothing. A drafted
    decode scores draft tokens it then rejects too; :meth:`along` reads the answer's own."""

    def __init__(self, n: int, prompt_length: int) -> None:
        self.n = n
        self.prompt_length = prompt_length
        self.seen: dict[tuple[int, ...], torch.Tensor] = {}

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        if input_ids.shape[1] - self.prompt_length < self.n:
            self.seen[tuple(input_ids[0, self.prompt_length :].tolist())] = scores.detach().clone()
        return scores

    def along(self, sequence: torch.Tensor) -> list[torch.Tensor]:
        """The scores of the first ``n`` tokens of the answer in ``sequence`` ``(L + answer,)``."""
        answer = tuple(sequence[self.prompt_length : self.prompt_length + self.n].tolist())
        before = [answer[:i] for i in range(len(answer))]
        return [self.seen[prefix] for prefix in before if prefix in self.seen]


def decode(
    adapter: Any, plan: ReusePlan, prefilled: Prefilled, kwargs: dict[str, Any], checks: CheckSettings | None,
    drafts: Drafts | None,
) -> Decoded:  # fmt: skip
    """The answer to ``plan``'s prompt from ``prefilled``'s K/V, with ``generate``'s ``kwargs``
    (and drafted from ``drafts``, when given)."""
    input_ids = plan.prompt.request.input_ids
    first = None
    if checks is not None and checks.min_answer_margin is not None:  # the margin check reads the first scores
        first = FirstScores(checks.margin_tokens, input_ids.shape[1])
        kwargs = adapter.with_processor(kwargs, first)
    output, cache, counts = adapter.generate_from(prefilled.kv, plan.prompt.rope_deltas, input_ids, kwargs, drafts)
    sequences = output_ids(output)
    n_answer = sequences.shape[1] - input_ids.shape[1]
    scores = first.along(sequences[0]) if first else []
    margin = min(answer_margin(s) for s in scores) if scores else None
    counts = dataclasses.replace(counts, tokens=n_answer) if counts else DraftCounts(passes=n_answer, tokens=n_answer)
    return Decoded(output, cache, margin, counts)
