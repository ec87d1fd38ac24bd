"""The heads trained beside the model: the map head, saved with the policy (``--system2 map`` reads
it), and two for training only, the kind head and the goal head (see :mod:`freqcache_nav.training`)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import torch

from freqcache_nav.task import COLOURS, KINDS
from freqcache_nav.training.settings import TrainSettings


@dataclass(frozen=True)
class Heads:
    """The map head, and the kind and goal heads where their loss weighs (else None)."""

    map: torch.nn.Module
    kind: torch.nn.Module | None = None
    goal: torch.nn.Module | None = None

    @classmethod
    def for_run(cls, settings: TrainSettings, hidden: int, map_head: torch.nn.Module | None = None) -> Heads:
        """Fresh heads for a run over ``hidden``-wide states (made in this order, from torch's
        generator: the map head unless one is given, then the kind head, then the goal head)."""
        map_head = torch.nn.Linear(hidden, 1) if map_head is None else map_head
        kind = torch.nn.Linear(hidden, len(KINDS)) if settings.kind_weight > 0 else None
        goal = torch.nn.Linear(hidden, len(COLOURS) + len(KINDS)) if settings.goal_weight > 0 else None
        return cls(map_head, kind, goal)

    def modules(self) -> list[torch.nn.Module]:
        """The heads there are, in order."""
        return [head for head in (self.map, self.kind, self.goal) if head is not None]

    def parameters(self) -> list[torch.nn.Parameter]:
        return [parameter for head in self.modules() for parameter in head.parameters()]

    def replaced(self, modules: Iterable[torch.nn.Module]) -> Heads:
        """These heads with ``modules`` in their places (as ``modules()`` lists them): the same heads
        once a wrapper (accelerate's ``prepare``) gave them back."""
        given = iter(modules)
        return Heads(*(None if head is None else next(given) for head in (self.map, self.kind, self.goal)))
