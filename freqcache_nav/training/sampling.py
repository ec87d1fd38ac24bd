"""Which samples each batch holds, mirrored or not and with how many history views: each batch a
function of ``(seed, batch index)`` alone, drawn from random streams of its own (named below), so a
resumed run sees the batches an unbroken one would and one draw never moves another's numbers."""

from __future__ import annotations

import math
import random

import numpy as np

from freqcache_nav.training.demonstrations import Demonstrations, lookalikes
from freqcache_nav.training.settings import TrainSettings

# Each stream's generator is seeded ``seed * RUN + STRIDE[name] * k`` (k: the epoch for the order, the
# batch index + 1 for the others): the seeds that made the shipped policy.
RUN = 1_000_003
STRIDE = {"epoch order": 1, "mirroring": 7_919, "history": 104_729}


def stream(settings: TrainSettings, name: str, k: int) -> random.Random:
    """The random stream ``name`` (``STRIDE``'s) at epoch or batch ``k``."""
    return random.Random(settings.seed * RUN + STRIDE[name] * k)


def epoch_samples(demos: Demonstrations, settings: TrainSettings) -> list[int]:
    """The samples of one epoch, before its shuffle: each once, a look-alike one ``lookalike_repeat`` times."""
    repeats = np.where(lookalikes(demos, settings.lookalike), settings.lookalike_repeat, 1)
    return np.repeat(np.arange(len(demos.samples)), repeats).tolist()


def batch_plan(settings: TrainSettings, samples: list[int], index: int) -> tuple[list[int], list[bool]]:
    """The samples and mirror flags of batch ``index``, drawn from an epoch of ``samples``
    (``epoch_samples``): a function of ``(seed, index)`` alone, so a resumed run sees the batches
    an unbroken one would."""
    per_epoch = math.ceil(len(samples) / settings.batch_size)
    epoch, offset = divmod(index, per_epoch)
    order = list(samples)
    stream(settings, "epoch order", epoch).shuffle(order)
    chosen = order[offset * settings.batch_size : (offset + 1) * settings.batch_size]
    flips = stream(settings, "mirroring", index + 1)
    return chosen, [flips.random() < settings.mirror for _ in chosen]


def batch_histories(settings: TrainSettings, index: int, size: int) -> list[tuple[int, int]]:
    """Per sample of batch ``index``: the history views it is shown (one count for the batch,
    drawn from 0 .. ``max_history``: see the module docstring) and the seed of the phrase before
    its view; a function of ``(seed, index)`` alone, drawn apart from the batch's samples and
    flips (a run without history sees the batches it saw before)."""
    if settings.prompt == "goal":
        return [(0, 0)] * size
    draws = stream(settings, "history", index + 1)
    count = draws.randint(0, settings.max_history)
    return [(count, draws.randrange(2**31)) for _ in range(size)]
