"""What System 2 answers: where the named goal is in the current view, as a cell of the token grid.

The current view is a grid of merged Qwen2.5-VL tokens (6 x 6 for the task's 168 px views). The
goal map says which tokens show the named goal; its *sighting* is the cell of the goal's lowest
token row, the most central column of that row (ties: the left one), or None when no token shows
it. The lowest row tells how close the goal stands (the camera looks down), the column which way
it lies. As text the answer is ``"<row><col>"`` (two digit tokens, ``"52"``: bottom row, third
column) or ``"none"``. With it comes how sure System 2 is (``Answer.log_odds``), which System 1's
scan compares across headings.

Pure numpy; the tokens of these words are checked against a tokenizer in ``policy.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from freqcache_nav.errors import NavError

Sighting = tuple[int, int] | None  # (row, column) on the token grid, or not in view
NONE_WORD = "none"


def answer_words(grid: tuple[int, int]) -> list[str]:
    """Every word of an answer on ``grid``: ``none`` and the digits of its rows and columns; a
    policy's tokenizer holds each as one token."""
    return [NONE_WORD, *(str(k) for k in range(max(grid)))]


@dataclass(frozen=True)
class Answer:
    """System 2's reading of one view: the sighting, and its log-odds of "a cell" against
    ``none`` (above 0 where it leans to a cell; the scale is the reader's own)."""

    sighting: Sighting
    log_odds: float

    @classmethod
    def certain(cls, sighting: Sighting) -> Answer:
        """A reader that knows: log-odds +1 for a sighting, -1 for none (true maps, tests)."""
        return cls(sighting, 1.0 if sighting is not None else -1.0)


def sighting_from_map(goal_map: np.ndarray) -> Sighting:
    """The sighting of a ``(rows, cols)`` bool goal map (see the module docstring)."""
    rows = np.flatnonzero(goal_map.any(axis=1))
    if rows.size == 0:
        return None
    row = int(rows[-1])
    columns = np.flatnonzero(goal_map[row])
    centre = (goal_map.shape[1] - 1) / 2
    col = int(columns[np.argmin(np.abs(columns - centre))])  # argmin takes the first (left) of a tie
    return row, col


def answer_text(sighting: Sighting) -> str:
    """The answer System 2 is trained to give for ``sighting``."""
    return NONE_WORD if sighting is None else f"{sighting[0]}{sighting[1]}"


def parse_answer(text: str, grid: tuple[int, int]) -> Sighting:
    """The sighting an answer names on a ``grid`` of (rows, cols); anything else is an error."""
    text = text.strip()
    if text == NONE_WORD:
        return None
    if len(text) == 2 and text.isdigit() and int(text[0]) < grid[0] and int(text[1]) < grid[1]:
        return int(text[0]), int(text[1])
    raise NavError(f"the policy answered {text!r}, which names no cell of a {grid[0]}x{grid[1]} grid")
