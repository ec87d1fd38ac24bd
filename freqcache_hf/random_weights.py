"""Checkpoints with random weights: how one says it is one, and the settings it runs with.

Every checkpoint this package writes with random weights (``freqcache tiny-model``, the embedded
default of the command line, an untrained policy) says so in its ``config.json``
(``freqcache_random_weights: true``; Transformers keeps the key on ``model.config``, and a
trained checkpoint written by ``save_checkpoint`` leaves it out). Random weights put a near tie
on nearly every answer token, so the margin check, on in the default preset, would compute
almost every reusing step twice and reuse nothing in the end: on such a checkpoint FreqCache
switches it off, unless a margin setting was given, and says so once (a
:class:`~freqcache_hf.errors.FreqCacheWarning`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from freqcache_hf.names import NO_STRATEGY

RANDOM_WEIGHTS_KEY = "freqcache_random_weights"  # in config.json: the weights were never trained
RANDOM_WEIGHTS_NOTE = (
    "the margin check is off: this checkpoint has random weights (freqcache_random_weights in its config.json), "
    "which tie on nearly every token, so the check would compute most steps twice; the setting "
    "min_answer_margin=0.15 turns it on"
)


def has_random_weights(config: Any) -> bool:
    """Whether a model config (or a ``config.json`` mapping) says its weights are random."""
    if isinstance(config, Mapping):
        return config.get(RANDOM_WEIGHTS_KEY) is True
    return getattr(config, RANDOM_WEIGHTS_KEY, False) is True


def random_weight_settings(strategy: str, settings: Any) -> Any:
    """A strategy's settings mapping (or None) for a random-weight checkpoint: the margin check
    off where it is on and no margin setting was given (``Settings.for_random_weights``);
    ``settings`` itself where nothing changes (a ``FrequencyConfig`` too)."""
    from freqcache_hf.config import Settings

    if strategy == NO_STRATEGY or (settings is not None and not isinstance(settings, Mapping)):
        return settings
    parsed = Settings.parse(strategy, settings)
    changed = parsed.for_random_weights()
    return settings if changed is parsed else dict(changed.given)
