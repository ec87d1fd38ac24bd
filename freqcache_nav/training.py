"""Training System 2 from random weights: the data, the batches and the loop that made the shipped policy.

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

from __future__ import annotations

import json
import math
import random
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.prompts import sample_history
from freqcache_nav.expert import Expert
from freqcache_nav.policy import MAP_HEAD_FILE, MAX_HISTORY, PROMPTS, goal_instruction, system2_messages
from freqcache_nav.rollout import goal_fields, run_episode
from freqcache_nav.sighting import answer_text, sighting_from_map
from freqcache_nav.task import COLOURS, FORWARD, KINDS, LEFT, RIGHT, STOP, colour_and_kind, make_episode

# What a look-alike may share with the named object, as indices into (colour, kind).
LOOKALIKES = {"colour": (0,), "kind": (1,), "either": (0, 1)}
GOAL_LAYER = 2  # the goal head reads the hidden state after this many decoder layers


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
                raise FreqCacheError(f"{name} is a share of steps or samples, 0 to 1, not {getattr(self, name)}")
        for name in ("episodes", "batches", "batch_size", "save_every", "lookalike_repeat"):
            if getattr(self, name) < 1:
                raise FreqCacheError(f"{name} must be at least 1, not {getattr(self, name)}")
        for name in ("map_weight", "none_weight", "kind_weight", "goal_weight"):
            if getattr(self, name) < 0:
                raise FreqCacheError(f"{name} must be 0 or more, not {getattr(self, name)}")
        if self.lookalike not in LOOKALIKES:
            raise FreqCacheError(f"lookalike must be one of {', '.join(LOOKALIKES)}, not {self.lookalike!r}")
        if self.prompt not in PROMPTS:
            raise FreqCacheError(f"prompt must be one of {', '.join(PROMPTS)}, not {self.prompt!r}")
        if not 0 <= self.max_history <= (MAX_HISTORY if self.prompt == "internnav" else 0):
            most = f"0 to {MAX_HISTORY}" if self.prompt == "internnav" else "0 with the goal prompt"
            raise FreqCacheError(f"max_history must be {most}, not {self.max_history}")


COLLECTION = ("episodes", "noise", "level", "max_steps", "seed")  # what collect reads


@dataclass
class Demonstrations:
    """Every visited view of every collected episode, and one sample per (view, object named)."""

    frames: list[np.ndarray]  # per episode, (V, H, W, 3) uint8: the visited views
    samples: list[tuple[int, int, str]]  # (episode, view, the named object's name)
    goal_maps: np.ndarray  # (samples, rows, cols) bool: the view's tokens showing the named object
    collected: dict[str, Any] = field(default_factory=dict)  # ``collection_settings`` of the run


def collection_settings(settings: TrainSettings, split: str = "train") -> dict[str, Any]:
    """The settings (and the split) that decide what ``collect`` gathers."""
    return {"split": split} | {name: getattr(settings, name) for name in COLLECTION}


def check_collected(demos: Demonstrations, settings: TrainSettings) -> None:
    """Refuse demonstrations collected with other settings than ``settings``: training would
    record settings its data was not made with."""
    wanted = collection_settings(settings)
    differ = [name for name in wanted if demos.collected.get(name) != wanted[name]]
    if differ:
        theirs = ", ".join(f"{name}={demos.collected.get(name)}" for name in differ)
        ours = ", ".join(f"{name}={wanted[name]}" for name in differ)
        raise FreqCacheError(f"they were collected with {theirs}, not {ours}")


GROUNDING_PIXELS = 16  # pixels of the object that make a token's 28 x 28 cell one showing it


def goal_cells(view: np.ndarray, without: np.ndarray, cell: int = 28) -> np.ndarray:
    """(rows, cols) bool: the merged tokens of ``view`` that show the object ``without`` lacks
    (at least ``GROUNDING_PIXELS`` of the token's pixels differ)."""
    shown = (view != without).any(-1)
    height, width = shown.shape
    counts = shown.reshape(height // cell, cell, width // cell, cell).sum((1, 3))
    return counts >= GROUNDING_PIXELS


def collect(settings: TrainSettings, log: Callable[[str], None] = print, split: str = "train") -> Demonstrations:
    """Roll the noisy expert out on the first ``settings.episodes`` episodes of ``split`` and
    label every visited view under every object's name (see the module docstring)."""
    from freqcache_nav.world import world

    rng = random.Random(settings.seed)
    env = world()
    frames, samples, maps = [], [], []
    for index in range(settings.episodes):
        episode = make_episode(split, index, settings.level)
        fields = goal_fields(episode)
        expert = Expert(episode, fields)
        labelled: list[tuple[int, str, np.ndarray]] = []

        def drive(state: Any, expert: Expert = expert, episode: Any = episode, labelled: list = labelled) -> int:
            for k, obj in enumerate(episode.objects):
                cells = goal_cells(state.frames[-1], env.view_without(k, state.pose[2]))
                labelled.append((state.step, obj.name, cells))
            action = expert.act(*state.pose, state.progress)
            if action != STOP and rng.random() < settings.noise:
                return rng.choice((FORWARD, LEFT, RIGHT))
            return action

        trajectory = run_episode(env, episode, drive, settings.max_steps, fields)
        frames.append(np.stack(trajectory.frames))
        samples += [(index, step, name) for step, name, _ in labelled]
        maps += [cells for *_, cells in labelled]
        if index % 25 == 0:
            log(f"collected {index + 1}/{settings.episodes} episodes, {len(samples)} samples")
    return Demonstrations(frames, samples, np.stack(maps), collection_settings(settings, split))


def save_demonstrations(demos: Demonstrations, path: Path) -> None:
    """Keep collected demonstrations (a retrained policy then skips the collection)."""
    arrays = {f"frames_{i}": frames for i, frames in enumerate(demos.frames)}
    episodes, views, names = zip(*demos.samples, strict=True)
    np.savez(path, episodes=np.array(episodes), views=np.array(views), names=np.array(names),
             goal_maps=demos.goal_maps, collected=json.dumps(demos.collected), **arrays)  # fmt: skip


def load_demonstrations(path: Path) -> Demonstrations:
    data = np.load(path)
    if not {"episodes", "views", "names", "goal_maps", "collected"} <= set(data.files):
        raise FreqCacheError(f"{path} holds demonstrations of an older layout; collect them again")
    count = sum(name.startswith("frames_") for name in data.files)
    samples = [(int(e), int(v), str(n)) for e, v, n in zip(data["episodes"], data["views"], data["names"], strict=True)]
    frames = [data[f"frames_{i}"] for i in range(count)]
    return Demonstrations(frames, samples, data["goal_maps"], json.loads(str(data["collected"])))


def patchify(frames: torch.Tensor, mean: tuple[float, ...], std: tuple[float, ...], patch: int = 14,
             merge: int = 2, temporal: int = 2) -> torch.Tensor:  # fmt: skip
    """The Qwen2-VL image processor's ``pixel_values`` for ``(N, H, W, 3)`` uint8 frames whose
    sides are multiples of ``patch * merge`` (no resize): rescale, normalise, repeat in time and
    cut into (t, h/m, w/m, m, m) ordered patches of (channel, temporal, p, p)."""
    n, height, width, _ = frames.shape
    x = frames.permute(0, 3, 1, 2).float() / 255.0
    x = (x - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1)
    x = x[:, None].expand(n, temporal, 3, height, width)
    gh, gw = height // patch, width // patch
    x = x.reshape(n, temporal, 3, gh // merge, merge, patch, gw // merge, merge, patch)
    x = x.permute(0, 3, 6, 4, 7, 2, 1, 5, 8)
    return x.reshape(n * gh * gw, 3 * temporal * patch * patch)


class Batches:
    """Training batches: prompt plus answer ids (right-padded), attention mask, pixel values,
    grids, the answer's targets (``-100`` where no answer token is predicted), the positions of
    each prompt's current-view tokens and their goal map."""

    def __init__(self, demos: Demonstrations, processor: Any, prompt: str = "goal") -> None:
        self.demos, self.processor, self.tokenizer, self.prompt = demos, processor, processor.tokenizer, prompt
        self.mean = tuple(processor.image_processor.image_mean)
        self.std = tuple(processor.image_processor.image_std)
        self.pad = self.tokenizer.pad_token_id
        self.end = self.tokenizer.convert_tokens_to_ids("<|im_end|>")
        height, width = demos.frames[0].shape[1:3]
        image_processor = processor.image_processor
        token = image_processor.patch_size * image_processor.merge_size  # 28 for Qwen2.5-VL
        self.rows, self.cols = height // token, width // token
        self.grid = [1, height // image_processor.patch_size, width // image_processor.patch_size]
        self.image_token_id = self.tokenizer.convert_tokens_to_ids(processor.image_token)  # 4.51's lacks the id
        # Transformers 5 computes M-RoPE's 2-D image positions only when told which tokens are
        # image tokens; without mm_token_type_ids a forward silently falls back to 1-D positions.
        self.token_types = "mm_token_type_ids" in processor.model_input_names
        self._prompts: dict[tuple[str, int, int], tuple[list[int], int]] = {}
        self.kind_maps = kind_maps(demos)

    def prompt_ids(self, name: str, n_history: int = 0, phrase_seed: int = 0) -> list[int]:
        """Token ids of the prompt asking for ``name`` over ``n_history`` history views and the
        current one, the phrase before it drawn from ``phrase_seed`` (cached: they depend on
        nothing else)."""
        return self._prompt(name, n_history, phrase_seed)[0]

    def instruction_end(self, name: str, n_history: int = 0, phrase_seed: int = 0) -> int:
        """Index in ``prompt_ids`` of the first token after the instruction's goal name."""
        return self._prompt(name, n_history, phrase_seed)[1]

    def _prompt(self, name: str, n_history: int, phrase_seed: int) -> tuple[list[int], int]:
        key = (name, n_history, phrase_seed)
        if key not in self._prompts:
            messages = system2_messages(name, self.prompt, n_history, random.Random(phrase_seed))
            text = self.processor.apply_chat_template(messages, add_generation_prompt=True)
            pad = self.processor.image_token * (self.rows * self.cols)
            encoded = self.tokenizer(text.replace(self.processor.image_token, pad), return_offsets_mapping=True)
            # The instruction precedes every image, so its offsets are the same in ``text``.
            instruction = goal_instruction(name)
            name_end = text.index(instruction) + len(instruction)
            end = next(i for i, (start, _) in enumerate(encoded["offset_mapping"]) if start >= name_end)
            self._prompts[key] = (encoded["input_ids"], end)
        return self._prompts[key]

    def answer_ids(self, goal_map: np.ndarray) -> list[int]:
        """The answer's tokens for ``goal_map``, then the end of the turn."""
        return [*self.tokenizer.encode(answer_text(sighting_from_map(goal_map)), add_special_tokens=False), self.end]

    def make(self, chosen: list[int], mirrored: list[bool], histories: list[tuple[int, int]] | None = None) -> dict:
        """A batch of the samples ``demos.samples[i]`` for ``i`` in ``chosen``; a ``mirrored``
        sample's views and goal map are flipped left-right (its answer follows from the map);
        ``histories``: per sample, how many history views it is shown and the seed of the phrase
        before its view (none and 0 when not given)."""
        views, rows, maps, kind_rows, goals = [], [], [], [], []
        for index, flip, (n_history, phrase) in zip(chosen, mirrored, histories or [(0, 0)] * len(chosen), strict=True):
            episode, view_index, name = self.demos.samples[index]
            shown = [*sample_history(view_index, n_history), view_index]
            images, goal_map = self.demos.frames[episode][shown], self.demos.goal_maps[index]
            kinds = self.kind_maps[(episode, view_index)]
            if flip:
                images = np.ascontiguousarray(images[:, :, ::-1])
                goal_map, kinds = (np.ascontiguousarray(a[:, ::-1]) for a in (goal_map, kinds))
            prompt, answer = self.prompt_ids(name, len(shown) - 1, phrase), self.answer_ids(goal_map)
            views.extend(images)
            rows.append((prompt, answer))
            maps.append(goal_map.reshape(-1))
            kind_rows.append(kinds.reshape(-1, len(KINDS)))
            colour, kind = colour_and_kind(name)
            goals.append((self.instruction_end(name, len(shown) - 1, phrase), COLOURS.index(colour), KINDS.index(kind)))
        length = max(len(p) + len(a) for p, a in rows)
        input_ids = torch.full((len(rows), length), self.pad)
        attention = torch.zeros((len(rows), length), dtype=torch.long)
        targets = torch.full((len(rows), length), -100)
        for i, (prompt, answer) in enumerate(rows):
            ids = prompt + answer
            input_ids[i, : len(ids)] = torch.tensor(ids)
            attention[i, : len(ids)] = 1
            targets[i, len(prompt) - 1 : len(ids) - 1] = torch.tensor(answer)  # position t predicts token t + 1
        image = input_ids == self.image_token_id
        n_cells = self.rows * self.cols
        batch = {
            "input_ids": input_ids,
            "attention_mask": attention,
            "pixel_values": patchify(torch.from_numpy(np.stack(views)), self.mean, self.std),
            "image_grid_thw": torch.tensor([self.grid] * len(views)),
            "targets": targets,
            # The current view's tokens: the last image of each prompt.
            "cell_positions": torch.stack([torch.nonzero(row)[-n_cells:, 0] for row in image]),
            "goal_maps": torch.from_numpy(np.stack(maps)).float(),
            "kind_maps": torch.from_numpy(np.stack(kind_rows)).float(),
            # Per prompt: the first position after the instruction, the goal's colour and kind.
            "goals": torch.tensor(goals),
        }
        if self.token_types:
            batch["mm_token_type_ids"] = image.long()
        return batch

    def model_inputs(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """What the model's forward takes, as the processor would have given it."""
        names = ["input_ids", "attention_mask", "pixel_values", "image_grid_thw"]
        return {name: batch[name] for name in names + (["mm_token_type_ids"] if self.token_types else [])}


def view_maps(demos: Demonstrations) -> dict[tuple[int, int], dict[str, np.ndarray]]:
    """Per visited view, every object named over it and its goal map."""
    out: dict[tuple[int, int], dict[str, np.ndarray]] = {}
    for k, (episode, view, name) in enumerate(demos.samples):
        out.setdefault((episode, view), {})[name] = demos.goal_maps[k]
    return out


def kind_maps(demos: Demonstrations) -> dict[tuple[int, int], np.ndarray]:
    """Per visited view, (rows, cols, len(KINDS)) bool: the tokens showing an object of each kind
    (the union of the goal maps of the room's objects of that kind)."""
    out = {}
    for view, maps in view_maps(demos).items():
        kinds = np.zeros((*demos.goal_maps.shape[1:], len(KINDS)), dtype=bool)
        for name, goal_map in maps.items():
            kinds[..., KINDS.index(colour_and_kind(name)[1])] |= goal_map
        out[view] = kinds
    return out


def lookalikes(demos: Demonstrations, shared: str) -> np.ndarray:
    """Per sample: does its view show a look-alike of the named object, another object sharing its
    colour, its kind or either (``shared``)? There that one attribute does not answer, and the
    false sightings sit there."""
    maps = view_maps(demos)
    attributes = LOOKALIKES[shared]

    def alike(name: str, other: str) -> bool:
        mine, theirs = colour_and_kind(name), colour_and_kind(other)
        return any(mine[i] == theirs[i] for i in attributes)

    def shows_lookalike(episode: int, view: int, name: str) -> bool:
        named = maps[(episode, view)].items()
        return any(other != name and alike(name, other) and goal_map.any() for other, goal_map in named)

    return np.array([shows_lookalike(*sample) for sample in demos.samples], dtype=bool)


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
    random.Random(settings.seed * 1_000_003 + epoch).shuffle(order)
    chosen = order[offset * settings.batch_size : (offset + 1) * settings.batch_size]
    flips = random.Random(settings.seed * 1_000_003 + 7_919 * (index + 1))
    return chosen, [flips.random() < settings.mirror for _ in chosen]


def batch_histories(settings: TrainSettings, index: int, size: int) -> list[tuple[int, int]]:
    """Per sample of batch ``index``: the history views it is shown (one count for the batch,
    drawn from 0 .. ``max_history``: see the module docstring) and the seed of the phrase before
    its view; a function of ``(seed, index)`` alone, drawn apart from the batch's samples and
    flips (a run without history sees the batches it saw before)."""
    if settings.prompt == "goal":
        return [(0, 0)] * size
    draws = random.Random(settings.seed * 1_000_003 + 104_729 * (index + 1))
    count = draws.randint(0, settings.max_history)
    return [(count, draws.randrange(2**31)) for _ in range(size)]


class _Progress:
    """The batches done and the history, saved and loaded with accelerate's state; a state saved
    under other settings is refused (the batches and schedule would not be the ones resumed),
    except ``batches``: a run may be resumed with its schedule shortened or lengthened (past the
    batches done), the cosine decay then following the new length; the change is kept in the
    history, so the policy's ``training.json`` says how it was trained."""

    def __init__(self, settings: dict) -> None:
        self.settings, self.done = settings, 0
        self.history: list[dict] = []

    def state_dict(self) -> dict:
        return {"settings": self.settings, "done": self.done, "history": self.history}

    def load_state_dict(self, state: dict) -> None:
        saved = state["settings"]
        differ = [k for k in self.settings if k != "batches" and saved.get(k) != self.settings[k]]
        if differ:
            theirs = ", ".join(f"{k}={saved.get(k)}" for k in differ)
            raise FreqCacheError(f"the training state was saved with {theirs}; resume with the same settings")
        self.done, self.history = int(state["done"]), list(state["history"])
        if saved["batches"] != self.settings["batches"]:
            if self.settings["batches"] <= self.done:
                raise FreqCacheError(f"the training state has {self.done} batches done: batches must be more")
            self.history.append({"batch": self.done, "schedule_from": saved["batches"],
                                 "schedule_to": self.settings["batches"]})  # fmt: skip


def train(
    model: Any,
    processor: Any,
    demos: Demonstrations,
    settings: TrainSettings,
    state_dir: Path | None = None,
    resume: bool = False,
    log: Callable[[str], None] = print,
    until: int | None = None,
    head: torch.nn.Linear | None = None,
) -> tuple[torch.nn.Linear, list[dict]]:
    """Train ``model`` and a map head (see the module docstring); AdamW with linear warm-up
    and cosine decay over ``settings.batches``. With ``state_dir`` the state is kept there every
    ``save_every`` batches; ``resume`` loads it first. ``until`` stops after that many batches
    (of the whole run), as a stopped run would. ``head`` starts the map head from a trained one
    (a further stage from a saved policy, whose weights ``model`` then holds) instead of a fresh
    one. Returns the map head and the logged history (one record per ``save_every`` batches)."""
    from accelerate import Accelerator

    accelerator = Accelerator(cpu=model.device.type == "cpu")
    torch.manual_seed(settings.seed)
    if head is None:
        head = torch.nn.Linear(model.get_output_embeddings().in_features, 1)
    # The kind head reads the vision tokens as the language model receives them; training only.
    kind_head = torch.nn.Linear(head.in_features, len(KINDS)) if settings.kind_weight > 0 else None
    goal_head = torch.nn.Linear(head.in_features, len(COLOURS) + len(KINDS)) if settings.goal_weight > 0 else None
    heads = [head] + [h for h in (kind_head, goal_head) if h is not None]
    for name, parameter in model.named_parameters():
        if settings.freeze_vision and "visual." in name:  # model.visual (4.51) or model.model.visual (5)
            parameter.requires_grad_(False)
    trained = [p for p in model.parameters() if p.requires_grad]
    parameters = trained + [p for h in heads for p in h.parameters()]
    optimiser = torch.optim.AdamW(parameters, lr=settings.lr, weight_decay=settings.weight_decay)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda i: _rate(i, settings))
    model, optimiser, schedule, *heads = accelerator.prepare(model, optimiser, schedule, *heads)
    head, extra = heads[0], iter(heads[1:])
    kind_head = next(extra) if kind_head is not None else None
    goal_head = next(extra) if goal_head is not None else None
    progress = _Progress(asdict(settings))
    accelerator.register_for_checkpointing(progress)
    if resume:
        if state_dir is None or not (state_dir / "optimizer.bin").is_file():
            raise FreqCacheError(f"nothing to resume: {state_dir} holds no training state")
        accelerator.load_state(str(state_dir))
        log(f"resumed at batch {progress.done} from {state_dir}")
    batches, samples = Batches(demos, processor, settings.prompt), epoch_samples(demos, settings)
    model.train()
    sums, begin = dict.fromkeys((*TERMS, "exact", "n"), 0.0), time.time()
    while progress.done < min(settings.batches, until or settings.batches):
        chosen, flips = batch_plan(settings, samples, progress.done)
        histories = batch_histories(settings, progress.done, len(chosen))
        made = batches.make(chosen, flips, histories)
        batch = {name: tensor.to(accelerator.device) for name, tensor in made.items()}
        terms = losses(model, head, batches, batch, settings.none_weight, kind_head, goal_head)
        loss = terms["answer"] + sum(getattr(settings, f"{name}_weight") * terms[name] for name in TERMS[1:])
        optimiser.zero_grad()
        accelerator.backward(loss)
        torch.nn.utils.clip_grad_norm_(parameters, 1.0)
        optimiser.step()
        schedule.step()
        progress.done += 1
        for name in (*TERMS, "exact"):
            sums[name] += torch.as_tensor(terms[name]).item()
        sums["n"] += 1
        if progress.done % settings.save_every == 0 or progress.done == settings.batches:
            n = sums["n"]
            record = {"batch": progress.done, **{f"{name}_loss": sums[name] / n for name in TERMS}}
            progress.history.append(record | {"answer_exact": sums["exact"] / n, "seconds": time.time() - begin})
            log(json.dumps(progress.history[-1]))
            sums, begin = dict.fromkeys((*TERMS, "exact", "n"), 0.0), time.time()
            if state_dir is not None:
                accelerator.save_state(str(state_dir))
    model.eval()
    return accelerator.unwrap_model(head).eval(), progress.history


def _rate(i: int, settings: TrainSettings) -> float:
    """``warmup`` batches of linear warm-up, then cosine decay to 0 at ``settings.batches``."""
    if i < settings.warmup:
        return (i + 1) / settings.warmup
    return 0.5 * (1 + math.cos(math.pi * (i - settings.warmup) / max(1, settings.batches - settings.warmup)))


TERMS = ("answer", "map", "kind", "goal")  # the loss's terms; each but the answer has a ``*_weight`` setting


def losses(
    model: Any,
    head: torch.nn.Module,
    batches: Batches,
    batch: dict,
    none_weight: float = 1.0,
    kind_head: torch.nn.Module | None = None,
    goal_head: torch.nn.Module | None = None,
) -> dict[str, Any]:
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
    scores = head(states).squeeze(-1)
    goal_map = torch.nn.functional.binary_cross_entropy_with_logits(scores, batch["goal_maps"].to(scores.dtype))
    kind = torch.zeros((), device=scores.device)
    if kind_head is not None:
        vision = outputs.hidden_states[0][rows, batch["cell_positions"]]
        kind_targets = batch["kind_maps"].to(scores.dtype)
        kind = torch.nn.functional.binary_cross_entropy_with_logits(kind_head(vision), kind_targets)
    goal = torch.zeros((), device=scores.device)
    if goal_head is not None:
        goal = goal_loss(goal_head, outputs.hidden_states[GOAL_LAYER], batch["goals"], batch["attention_mask"])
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


def save_policy(
    model: Any, head: torch.nn.Linear, out: Path, settings: TrainSettings, history: list[dict], init: dict | None = None
) -> None:
    """The trained policy as an ordinary checkpoint folder, with the map head and
    ``training.json`` beside it; ``init`` (the ``training.json`` record of the policy this run
    started from, if any) is kept in it, so a staged policy records every stage."""
    from safetensors.torch import save_file

    from freqcache_nav.checkpoint import save_policy_checkpoint

    save_policy_checkpoint(model, out)
    save_file({name: tensor.detach().cpu().contiguous() for name, tensor in head.state_dict().items()},
              str(out / MAP_HEAD_FILE))  # fmt: skip
    record = {"settings": asdict(settings), "device": model.device.type, "history": history}
    if init is not None:
        record["init"] = init
    (out / "training.json").write_text(json.dumps(record, indent=2) + "\n")
