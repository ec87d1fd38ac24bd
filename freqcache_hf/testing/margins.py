"""A logits processor that fixes the answer's logit margin, so tests of the margin check do not
depend on what random weights happen to score."""

from __future__ import annotations

import torch


class SetTheMargin:
    """Leave every token but the top one at least ``margin`` below it, the runner-up exactly
    ``margin`` below (0: a tie), so the margin check reads ``margin``. With ``at_length``, only
    at the decoding step whose ``input_ids`` have that length (one answer token); else at every
    step."""

    def __init__(self, margin: float, at_length: int | None = None) -> None:
        self.margin = margin
        self.at_length = at_length

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        if self.at_length is not None and input_ids.shape[1] != self.at_length:
            return scores
        top = torch.topk(scores, 2, dim=-1)
        scores = torch.minimum(scores, top.values[:, :1] - self.margin)
        scores[0, top.indices[0, 0]] = top.values[0, 0]
        scores[0, top.indices[0, 1]] = top.values[0, 0] - self.margin
        return scores
