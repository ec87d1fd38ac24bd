"""System 2's checkpoints: the library's ``policy`` architecture with a tokenizer that also learnt
the task's words (each goal name's words and ``none`` as whole tokens; the cells are digits)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from freqcache_hf.checkpoints import save_checkpoint, save_tiny_model
from freqcache_nav.sighting import NONE_WORD
from freqcache_nav.task import COLOURS, KINDS

ARCHITECTURE = "policy"  # freqcache_hf.checkpoints.SIZES


def navigation_corpus() -> list[str]:
    """The task's goal names and System 2's answers, for the tokenizer to learn."""
    names = [f"go to the {colour} {kind}" for colour in COLOURS for kind in KINDS]
    return names * 20 + [NONE_WORD] * 50  # the answer alone, as after "assistant\n"


def save_untrained_policy(path: str | Path, seed: int = 0) -> Path:
    """A random-weight policy checkpoint (training's starting point, and the tests' policy)."""
    return save_tiny_model(path, size=ARCHITECTURE, seed=seed, extra_corpus=navigation_corpus())


def save_policy_checkpoint(model: Any, path: str | Path) -> Path:
    """A trained policy's weights as a checkpoint folder, with the same tokenizer."""
    return save_checkpoint(model, path, ARCHITECTURE, navigation_corpus())
