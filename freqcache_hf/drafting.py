"""Answer drafts: the next tokens of an answer, guessed from the session's earlier answers.

Consecutive answers of one robot are alike (the goal's cell or pixel moves a little between
steps; "none" repeats while it scans), so the earlier answers are a draft that costs nothing. The
decode verifies a draft through the model in one forward pass and keeps its tokens only up to the
first one the model would not have chosen (:mod:`freqcache_hf.step.decode`): a draft changes how
many passes an answer takes, never its tokens. This module only guesses; it imports no torch.

:func:`draft` applies its rules in order and returns the first that proposes a token:

1. ``continues``: the latest earlier answer that begins with the tokens generated so far: its
   next tokens (the whole answer when nothing is generated yet).
2. ``realigned``: the latest earlier answer holding the last ``m`` generated tokens (``m`` from
   3 down to 2), at their latest place in it: the tokens after them (an answer that dropped or
   added a token, e.g. one arrow fewer).
3. ``same place``: the latest earlier answer's tokens from the generated length on (a number
   whose digit just changed, e.g. ``312 145`` before ``315 147``: after ``315``, `` 14``).
4. ``none``: no earlier answer proposes anything.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

CONTINUES = "continues"
REALIGNED = "realigned"
SAME_PLACE = "same place"
NONE = "none"

REALIGN_LENGTHS = (3, 2)  # one token matches by chance too often (a digit, a space) to realign on
RECENT = 4  # earlier answers kept per kind of turn


@dataclass(frozen=True)
class Drafts:
    """What one decode drafts from: the earlier answers, latest first, and the longest draft."""

    answers: tuple[tuple[int, ...], ...]
    longest: int

    def propose(self, generated: tuple[int, ...]) -> tuple[int, ...]:
        """The draft tokens after ``generated`` (the answer so far)."""
        return draft(self.answers, generated, self.longest).tokens


@dataclass
class DraftCounts:
    """One decode's drafting: draft tokens offered, of them accepted, the forward passes (each
    verifies one draft, or none; the first also computes the prompt's last token) and the
    tokens decoded. Undrafted, an answer of ``n`` tokens takes ``n`` passes."""

    drafted: int = 0
    accepted: int = 0
    passes: int = 0
    tokens: int = 0

    def __add__(self, other: DraftCounts) -> DraftCounts:
        return DraftCounts(self.drafted + other.drafted, self.accepted + other.accepted, self.passes + other.passes,
                           self.tokens + other.tokens)  # fmt: skip


@dataclass(frozen=True)
class Draft:
    """The tokens proposed (at most the longest asked for) and the rule that proposed them."""

    tokens: tuple[int, ...]
    rule: str


def draft(answers: Sequence[Sequence[int]], generated: Sequence[int], longest: int) -> Draft:
    """The draft of the next at most ``longest`` tokens after ``generated``, from ``answers``
    (earlier answers, the latest first)."""
    generated = tuple(generated)
    if longest <= 0 or not answers:
        return Draft((), NONE)
    n = len(generated)
    for answer in answers:  # rule 1
        if len(answer) > n and tuple(answer[:n]) == generated:
            return Draft(tuple(answer[n : n + longest]), CONTINUES)
    for m in REALIGN_LENGTHS:  # rule 2
        if n < m:
            continue
        tail = generated[-m:]
        for answer in answers:
            after = _after_latest(tuple(answer), tail)
            if after:
                return Draft(after[:longest], REALIGNED)
    latest = answers[0]  # rule 3
    if len(latest) > n:
        return Draft(tuple(latest[n : n + longest]), SAME_PLACE)
    return Draft((), NONE)


def _after_latest(answer: tuple[int, ...], tail: tuple[int, ...]) -> tuple[int, ...]:
    """The tokens after the latest place ``tail`` occurs in ``answer`` (empty: nowhere, or at its end)."""
    m = len(tail)
    for start in range(len(answer) - m, -1, -1):
        if answer[start : start + m] == tail:
            return answer[start + m :]
    return ()


@dataclass
class RecentAnswers:
    """A session's latest answers (token ids), kept apart by kind of turn: an ordinary step's and
    a follow-up turn's (InternNav's look-down turn answers something else)."""

    kept: int = RECENT
    _by_kind: dict[bool, deque[tuple[int, ...]]] = field(default_factory=dict)

    def add(self, tokens: Sequence[int], follow_up: bool) -> None:
        """One more answer of a turn of this kind (``follow_up``)."""
        if tokens:
            self._by_kind.setdefault(follow_up, deque(maxlen=self.kept)).appendleft(tuple(tokens))

    def for_turn(self, follow_up: bool) -> list[tuple[int, ...]]:
        """The answers a turn of this kind drafts from, latest first: its own kind's, then the others'."""
        own = list(self._by_kind.get(follow_up, ()))
        return own + list(self._by_kind.get(not follow_up, ()))

    def clear(self) -> None:
        self._by_kind.clear()
