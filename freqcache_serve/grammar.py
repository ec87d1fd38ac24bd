"""``guided_choice`` (vLLM's request field): the answer is one of the listed strings, decoded
token by token inside the model's own ``generate`` as a logits processor, so the answer is what
greedy decoding under that constraint gives in-process (the navigation harness's grammar is
such a list: every "row column" pair, and "none").

Each choice is tokenized alone; at every position the allowed tokens are the next tokens of the
choices that begin with what was generated so far, and the tokenizer's end token once a whole
choice was; every other token's score is -inf."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from freqcache_serve.errors import bad_request

MAX_CHOICES, MAX_CHOICE_CHARS = 1024, 256


def read_choices(value: object) -> tuple[str, ...] | None:
    """The request's ``guided_choice`` (None when absent)."""
    if value is None:
        return None
    ok = isinstance(value, list) and 0 < len(value) <= MAX_CHOICES
    if not ok or not all(isinstance(c, str) and 0 < len(c) <= MAX_CHOICE_CHARS for c in value):
        raise bad_request("invalid_value", f"guided_choice must be a list of 1 to {MAX_CHOICES} non-empty strings "
                          f"of at most {MAX_CHOICE_CHARS} characters", "guided_choice")  # fmt: skip
    return tuple(value)


class ChoiceGrammar:
    """A logits processor for ``generate``: only continuations of ``choices`` (see the module)."""

    def __init__(self, tokenizer: Any, choices: Sequence[str], prompt_length: int) -> None:
        self.sequences = {tuple(tokenizer.encode(choice, add_special_tokens=False)) for choice in choices}
        self.end, self.prompt_length = tokenizer.eos_token_id, prompt_length
        if self.end is None:
            raise bad_request("unsupported_value", "guided_choice needs a tokenizer with an end token", "guided_choice")

    def allowed(self, generated: tuple[int, ...]) -> list[int]:
        """The tokens that may follow ``generated`` (the answer so far)."""
        n = len(generated)
        allowed = {seq[n] for seq in self.sequences if len(seq) > n and seq[:n] == generated}
        if generated in self.sequences:
            allowed.add(self.end)
        return sorted(allowed) or [self.end]

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        generated = tuple(int(t) for t in input_ids[0, self.prompt_length :])
        masked = torch.full_like(scores, float("-inf"))
        allowed = torch.tensor(self.allowed(generated), device=scores.device)
        masked[:, allowed] = scores[:, allowed]
        return masked
