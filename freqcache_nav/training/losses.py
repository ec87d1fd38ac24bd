"""The loss and its terms (``TERMS``): the answer's cross-entropy and the heads' (:mod:`.heads`)."""

from __future__ import annotations

from typing import Any

import torch

from freqcache_nav.task import COLOURS
from freqcache_nav.training.batches import Batches
from freqcache_nav.training.heads import Heads

GOAL_LAYER = 2  # the goal head reads the hidden state after this many decoder layers

TERMS = ("answer", "map", "kind", "goal")  # the loss's terms; each but the answer has a ``*_weight`` setting


def losses(model: Any, heads: Heads, batches: Batches, batch: dict, none_weight: float = 1.0) -> dict[str, Any]:
    """``TERMS``: the answer's cross-entropy (the tokens of a ``none`` answer weighted
    ``none_weight``), the map head's BCE, the kind head's BCE on the vision tokens as the language
    model receives them, the goal head's cross-entropy of the goal's colour and kind after the
    instruction (each 0 without its head); and ``exact``, the share of answers exactly right
    under teacher forcing."""
    outputs = model(**batches.model_inputs(batch), output_hidden_states=True)
    targets = batch["targets"]
    per_token = torch.nn.functional.cross_entropy(
        outputs.logits.flatten(0, 1), targets.flatten(), ignore_index=-100, reduction="none"
    ).view_as(targets)
    unseen = ~batch["goal_maps"].bool().any(-1)
    weights = (targets != -100) * torch.where(unseen, none_weight, 1.0)[:, None]
    answer = (per_token * weights).sum() / weights.sum().clamp_min(1e-9)
    rows = torch.arange(targets.shape[0], device=targets.device)[:, None]
    states = outputs.hidden_states[-1][rows, batch["cell_positions"]]
    scores = heads.map(states).squeeze(-1)
    goal_map = torch.nn.functional.binary_cross_entropy_with_logits(scores, batch["goal_maps"].to(scores.dtype))
    kind = torch.zeros((), device=scores.device)
    if heads.kind is not None:
        vision = outputs.hidden_states[0][rows, batch["cell_positions"]]
        kind_targets = batch["kind_maps"].to(scores.dtype)
        kind = torch.nn.functional.binary_cross_entropy_with_logits(heads.kind(vision), kind_targets)
    goal = torch.zeros((), device=scores.device)
    if heads.goal is not None:
        goal = goal_loss(heads.goal, outputs.hidden_states[GOAL_LAYER], batch["goals"], batch["attention_mask"])
    predicted = outputs.logits.argmax(-1)
    wrong = ((predicted != targets) & (targets != -100)).any(-1)
    exact = float((~wrong).float().mean())
    return {"answer": answer, "map": goal_map, "kind": kind, "goal": goal, "exact": exact}


def goal_loss(
    goal_head: torch.nn.Module, states: torch.Tensor, goals: torch.Tensor, attention: torch.Tensor
) -> torch.Tensor:
    """The mean cross-entropy of the goal's colour and kind, from ``goal_head`` on ``states`` at
    every attended position from the instruction's end (``goals[:, 0]``) on."""
    positions = torch.arange(states.shape[1], device=states.device)
    after = (positions[None] >= goals[:, :1]) & attention.bool()
    logits = goal_head(states[after])
    rows = goals[:, None].expand(-1, states.shape[1], -1)[after]
    colour = torch.nn.functional.cross_entropy(logits[:, : len(COLOURS)], rows[:, 1])
    return colour + torch.nn.functional.cross_entropy(logits[:, len(COLOURS) :], rows[:, 2])
