"""A draft verified by Transformers' own assisted decoding.

Stock ``generate`` verifies candidate tokens in one forward pass when it decodes in its assisted
mode (``prompt_lookup_num_tokens``): it keeps the candidates up to the first one its own greedy
choice disagrees with, and that choice as the next token; its logits processors, streamer,
scores and cache cropping are stock code. :func:`drafting` puts an :class:`AnswerDrafts`
(the session's earlier answers, :mod:`freqcache_hf.drafting`) where that mode asks the model for
its candidate generator, for one call, and takes it away in ``finally``.

A draft stops before any token after which a stopping criterion (EOS, the length, the call's
own) would fire: that token, when the model chooses it, comes as the pass's own next token, so
the decode stops exactly where undrafted decoding does, on either Transformers line.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import torch
from transformers import StoppingCriteriaList
from transformers.generation.candidate_generator import CandidateGenerator

from freqcache_hf.drafting import DraftCounts

Propose = Callable[[tuple[int, ...]], tuple[int, ...]]  # the answer so far -> draft tokens


class AnswerDrafts(CandidateGenerator):
    """Candidates for assisted decoding from ``propose`` (the answer generated so far, after
    ``prompt_length`` prompt tokens, to draft tokens), cut before the first that stops; each
    pass counted in ``counts``. After a draft rejected at its first token, none more."""

    requires_model_outputs = False

    def __init__(
        self, propose: Propose, prompt_length: int, stopping: StoppingCriteriaList, longest: int, counts: DraftCounts
    ) -> None:
        self.propose = propose
        self.prompt_length = prompt_length
        self.stopping = stopping
        self.longest = longest
        self.counts = counts
        self.last_drafted = 0  # tokens in the draft the last pass verified
        self.gave_up = False  # a draft was rejected at its first token: the rest decodes undrafted

    @property
    def num_drafting_tokens(self) -> int:
        return self.longest

    def get_candidates(self, input_ids: torch.LongTensor, **kwargs: Any) -> tuple[torch.LongTensor, None]:
        tokens: tuple[int, ...] = ()
        if not self.gave_up:
            generated = tuple(input_ids[0, self.prompt_length :].tolist())
            tokens = self.before_stop(input_ids, self.propose(generated)[: self.longest])
        self.counts.passes += 1
        self.counts.drafted += len(tokens)
        self.last_drafted = len(tokens)
        if not tokens:
            return input_ids, None
        draft = torch.tensor([tokens], dtype=input_ids.dtype, device=input_ids.device)
        return torch.cat([input_ids, draft], dim=1), None

    def update_candidate_strategy(self, input_ids: torch.LongTensor, scores: torch.Tensor, num_matches: int) -> None:
        self.counts.accepted += int(num_matches)
        # A draft the model rejects from its first token on: the answer has left every earlier
        # one, and a verify pass costs more than a plain one where compute grows with its tokens.
        self.gave_up = self.gave_up or (self.last_drafted > 0 and int(num_matches) == 0)

    def before_stop(self, input_ids: torch.LongTensor, tokens: tuple[int, ...]) -> tuple[int, ...]:
        """``tokens`` up to, not including, the first after which a stopping criterion fires."""
        for n in range(len(tokens)):
            candidate = torch.cat([input_ids, input_ids.new_tensor([tokens[: n + 1]])], dim=1)
            if bool(torch.as_tensor(self.stopping(candidate, None)).any()):
                return tokens[:n]
        return tokens


@contextlib.contextmanager
def drafting(
    model: Any, propose: Propose, longest: int, kwargs: dict[str, Any]
) -> Iterator[tuple[dict[str, Any], DraftCounts]]:
    """For the enclosed ``generate`` call: its keyword arguments (``kwargs`` in assisted mode)
    and the counts its drafting will add up; meanwhile the model's candidate generator drafts
    with ``propose``, and the model's own lookup shows through again in ``finally``."""
    counts = DraftCounts()

    def candidate_generator(**arguments: Any) -> AnswerDrafts:
        stopping = model._get_stopping_criteria(
            generation_config=arguments["generation_config"],
            stopping_criteria=StoppingCriteriaList(kwargs.get("stopping_criteria") or []),
            tokenizer=kwargs.get("tokenizer"),
        )
        return AnswerDrafts(propose, arguments["input_ids"].shape[1], stopping, longest, counts)

    model._get_candidate_generator = candidate_generator
    try:
        yield {**kwargs, "prompt_lookup_num_tokens": longest}, counts
    finally:
        vars(model).pop("_get_candidate_generator", None)
