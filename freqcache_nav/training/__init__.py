"""Training System 2 from random weights: the data, the batches and the loop that made the shipped policy.

The package, in the order a run goes: ``settings`` (``TrainSettings``), ``demonstrations`` (the
expert's episodes and their labels), ``sampling`` (each batch's samples, from named random
streams), ``batches`` (the model's inputs and the labels), ``heads``, ``losses``, ``loop`` (the
optimiser, resumable state, the saved policy).

Data: the expert drives train-split episodes; with probability ``noise`` a step executes a random
motion instead (DART-style, so the views include the off-course ones a scripted System 1 drifts
into). At every visited view *every* object of the room is named in turn, and each (view, name)
is a sample labelled with its goal map: which merged tokens of the view show that object (the
pixels that change when MiniWorld renders the view without it). Naming the distractors over the
same view is what makes the answer depend on the instruction.

Loss: the cross-entropy of the answer's tokens (``sighting.answer_text`` of the map, then the
end of the turn), plus ``map_weight`` times the per-token binary cross-entropy of a linear map
head on the last hidden state of every current-view token. The map gives one label per token,
the answer one per prompt; the head is saved beside the weights (``policy.MAP_HEAD_FILE``) and
read at evaluation beside the answer (``--system2 map``).

Two options aim at the failure of a first run, that it binds the goal's colour and not its kind
(docs/navigation.md); the shipped policy's stages use both. ``kind_weight`` adds a per-token
BCE of which kinds each vision token shows, read from the tokens as the language model receives
them (training only); ``lookalike_repeat`` repeats, in every epoch, the samples whose view shows
a look-alike of the named object: another object of its colour, its kind or either
(``lookalike``).

Reproducible and resumable: the initial weights, the episodes, the noise, the batch order and
the mirroring are seeded, batch ``b`` is a function of ``(seed, b)`` alone, and the model, map
head, optimiser and schedule are kept every ``save_every`` batches with accelerate's
``save_state``; ``train(resume=...)`` loads them (``load_state``) and goes on at the next batch.

History frames (``prompt="internnav"``): each sample is shown, before its view, the history
InternNav would show at that step of its episode (``sample_history`` over the earlier views),
with the count drawn from 0 to ``max_history`` and the phrase before the current view drawn at
random per sample, so that one policy serves every history setting up to ``max_history``. The
count is drawn once per batch: every sample still sees each count equally often, and a batch's
prompts then have one length (drawn per sample, 32 prompts padded to the longest cost 1.6x the
compute). The labels stay the current view's: a history frame never answers for it.

``goal_weight`` aims at the failure of the fine-tunes on InternNav's prompt, a plateau where the
answer ignores the instruction (docs/navigation.md): there the goal's words sit 95-177 positions
before the answer, against 15 on the ``goal`` prompt. It adds the cross-entropy of the named
object's colour and kind, read by a linear head (training only) at every position after the
instruction, from the hidden state after ``GOAL_LAYER`` decoder layers: so the goal is carried
along the sequence, and the current view's tokens and the answer find it close by.

``freeze_vision`` keeps the vision tower and its merger as ``--init`` gave them (a stage that
teaches the language model a new prompt; the tower's backward is skipped).

Inputs are built as ``policy.System2.inputs`` builds them at evaluation; the image patches are cut
here in torch (``patchify``, checked against the processor by the tests) because running
Transformers' image processor on every sample costs more than the model.
"""

from freqcache_nav.training.batches import Batches, patchify
from freqcache_nav.training.demonstrations import (
    COLLECTION,
    GROUNDING_PIXELS,
    Demonstrations,
    check_collected,
    collect,
    collection_settings,
    goal_cells,
    kind_maps,
    load_demonstrations,
    lookalikes,
    save_demonstrations,
    view_maps,
)
from freqcache_nav.training.heads import Heads
from freqcache_nav.training.loop import Progress, TrainOptions, save_policy, train
from freqcache_nav.training.losses import GOAL_LAYER, TERMS, goal_loss, losses
from freqcache_nav.training.sampling import batch_histories, batch_plan, epoch_samples
from freqcache_nav.training.settings import LOOKALIKES, TrainSettings

__all__ = [
    "COLLECTION",
    "GOAL_LAYER",
    "GROUNDING_PIXELS",
    "LOOKALIKES",
    "TERMS",
    "Batches",
    "Demonstrations",
    "Heads",
    "Progress",
    "TrainOptions",
    "TrainSettings",
    "batch_histories",
    "batch_plan",
    "check_collected",
    "collect",
    "collection_settings",
    "epoch_samples",
    "goal_cells",
    "goal_loss",
    "kind_maps",
    "load_demonstrations",
    "lookalikes",
    "losses",
    "patchify",
    "save_demonstrations",
    "save_policy",
    "train",
    "view_maps",
]
