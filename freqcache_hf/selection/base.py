"""The strategy interface: given the previous and the current frame, which tokens to reuse.

A strategy only decides; the KV engine (``freqcache_hf.kv``) consumes the decision. Strategies
are registered by name in :mod:`freqcache_hf.selection.registry`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar

import torch

from freqcache_hf.frequency import FrequencyPlan


@dataclass
class TokenPlan:
    """A strategy's decision for one image against its predecessor.

    Attributes:
        reuse_mask: ``(h, w)`` bool, tokens whose K/V are taken from the previous step.
        source_index: ``(h, w)`` long, flat index of each token's source token in the previous
            image's grid (-1 where it has none); must be >= 0 wherever ``reuse_mask`` is set.
        flushed: the strategy saw a scene cut and reuses nothing.
        details: the frequency analysis behind the decision, when there is one.
    """

    reuse_mask: torch.Tensor
    source_index: torch.Tensor
    flushed: bool
    details: FrequencyPlan | None = None
    stats: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.reuse_mask.shape != self.source_index.shape:
            raise ValueError("reuse_mask and source_index must have the same grid shape")
        if bool((self.reuse_mask & (self.source_index < 0)).any()):
            raise ValueError("a reused token has no source (source_index -1)")

    @property
    def n_reused(self) -> int:
        return int(self.reuse_mask.sum())


class ReuseStrategy(ABC):
    """Decides per image which visual tokens reuse the previous step's K/V."""

    name: ClassVar[str]
    # The model-aware checks' preset (``freqcache_hf.selection.checks.CheckSettings.preset``) this strategy's
    # plans go through, or None: it reads none of their settings.
    checks_preset: ClassVar[str | None] = None

    @property
    def max_reuse_age(self) -> int | None:
        """Consecutive steps a token may be reused before it is recomputed (None: no bound);
        see :func:`freqcache_hf.selection.age.bound_reuse_age`."""
        return None

    def prepare(self, frame: torch.Tensor) -> object:
        """What the strategy makes of one frame by itself, once: :meth:`plan` takes it in the
        frame's place, as the current frame and, at the next step, as the previous one (the
        default: the frame)."""
        return frame

    @abstractmethod
    def plan(self, prev_frame: torch.Tensor, cur_frame: torch.Tensor) -> TokenPlan:
        """Plan ``cur_frame`` against ``prev_frame``, both ``(3, H, W)`` in [0, 1] as the model saw
        them (H, W multiples of 28), or what :meth:`prepare` made of them."""
