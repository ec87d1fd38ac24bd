"""What decides a training run (``TrainSettings``, saved beside the policy as ``training.json``)."""

from __future__ import annotations

from dataclasses import dataclass

from freqcache_nav.errors import NavError
from freqcache_nav.policy import MAX_HISTORY, PROMPTS

# What a look-alike may share with the named object, as indices into (colour, kind).
LOOKALIKES = {"colour": (0,), "kind": (1,), "either": (0, 1)}


@dataclass(frozen=True)
class TrainSettings:
    """Everything that decides the shipped policy (saved beside it as ``training.json``)."""

    episodes: int = 600
    noise: float = 0.2
    level: int = 2
    max_steps: int = 120
    seed: int = 0
    batches: int = 3000  # the whole run, in batches (the schedule's length)
    batch_size: int = 32
    lr: float = 1e-3
    warmup: int = 200  # batches of linear warm-up before the cosine decay
    weight_decay: float = 0.01
    map_weight: float = 3.0
    none_weight: float = 0.3  # weight of the answer's loss where the goal is not in view (two thirds of the samples)
    mirror: float = 0.5  # share of samples shown left-right mirrored
    lookalike_repeat: int = 1  # times per epoch a sample is seen whose view shows a look-alike of the named object
    lookalike: str = "colour"  # what a look-alike shares with it: its colour, its kind or either
    kind_weight: float = 0.0  # weight of the per-token kind loss on the vision tokens (0: no kind head)
    save_every: int = 250  # batches between resumable states
    prompt: str = "goal"  # System 2's prompt (policy.PROMPTS): the goal and the view, or InternNav's
    max_history: int = 0  # history frames per sample drawn from 0 .. this (internnav only)
    goal_weight: float = 0.0  # weight of the goal head's loss after the instruction (0: no goal head)
    freeze_vision: bool = False  # train the language model (and heads) only, the vision tower as given

    def __post_init__(self) -> None:
        for name in ("noise", "mirror"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise NavError(f"{name} is a share of steps or samples, 0 to 1, not {getattr(self, name)}")
        for name in ("episodes", "batches", "batch_size", "save_every", "lookalike_repeat"):
            if getattr(self, name) < 1:
                raise NavError(f"{name} must be at least 1, not {getattr(self, name)}")
        for name in ("map_weight", "none_weight", "kind_weight", "goal_weight"):
            if getattr(self, name) < 0:
                raise NavError(f"{name} must be 0 or more, not {getattr(self, name)}")
        if self.lookalike not in LOOKALIKES:
            raise NavError(f"lookalike must be one of {', '.join(LOOKALIKES)}, not {self.lookalike!r}")
        if self.prompt not in PROMPTS:
            raise NavError(f"prompt must be one of {', '.join(PROMPTS)}, not {self.prompt!r}")
        if not 0 <= self.max_history <= (MAX_HISTORY if self.prompt == "internnav" else 0):
            most = f"0 to {MAX_HISTORY}" if self.prompt == "internnav" else "0 with the goal prompt"
            raise NavError(f"max_history must be {most}, not {self.max_history}")
