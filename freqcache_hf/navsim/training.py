"""Behaviour cloning of the expert: the data, the batches and the loop that made the shipped policy.

Data: the expert drives train-split episodes; with probability ``noise`` a step executes a random
motion instead of the expert's action (DART-style perturbation, so the data holds the off-course
states a learner drifts into), and every visited state is labelled with the expert's action
there. With ``dagger`` above 0 a policy (the one training goes on from) takes that share of the
steps instead (DAgger): the data then holds the states that policy drives itself into — turning
back and forth between two headings, walking into a wall — with the expert's way out. A STOP of
the policy where the expert would not stop is replaced by the expert's action, so the episode
goes on (one round of it made run 15 worse, docs/default-preset.md section 7).

Where the expert acts on where the goal lies in the view (its ``servo`` and ``final``
rules), the views ``turned_views`` turns either way are rendered too, with the expert's action at
those headings: turns towards a goal in view are a tenth of the visited states, and the skill a
cloned policy learnt last. In single-goal episodes the same visited views are also asked about
``other_goals`` other objects of the room ("go to the red ball" where the goal is the red box),
with the expert's action for that goal: the answer then depends on the instruction, which a
policy cloned from one instruction per room can ignore (it stops at whatever stands close).

Grounding: every sample also records which merged tokens of its current view show the named goal
(the pixels that change when MiniWorld renders the view without it). With ``grounding_weight``
above 0, training adds a linear probe on the language model's image tokens, one layer below the
last, that must tell those tokens from the rest (binary cross-entropy). The answer token alone
gives one label per prompt; the probe gives one per token, on exactly the skill the policies
lacked (which object in view is the one named). The probe is dropped after training: the
checkpoint is the ordinary model.

Inputs are built exactly as ``policy.step_inputs`` builds them at evaluation time; the image
patches are cut here in torch (``patchify``, checked against the processor by the tests) because
running Transformers' image processor on every sample of every epoch costs more than the model.
"""

from __future__ import annotations

import json
import math
import random
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.navsim.expert import REGIMES, Expert
from freqcache_hf.navsim.policy import action_token_ids, step_messages
from freqcache_hf.navsim.rollout import goal_fields, run_episode
from freqcache_hf.navsim.task import FORWARD, LEFT, RIGHT, STOP, TURN_STEP, Episode, make_episode
from freqcache_hf.prompts import sample_history

MIRRORED = {LEFT: RIGHT, RIGHT: LEFT}
SEARCH = REGIMES.index("search")


@dataclass(frozen=True)
class TrainSettings:
    """Everything that decides the shipped policy (saved beside it as ``training.json``)."""

    episodes: int = 400
    noise: float = 0.2
    epochs: int = 2
    batch_size: int = 16
    lr: float = 5e-4
    warmup: int = 150  # batches of linear warm-up before the cosine decay
    weight_decay: float = 0.01
    stop_weight: float = 4.0
    num_history: int = 2
    seed: int = 0
    max_steps: int = 120
    mirror: float = 0.5  # share of samples shown left-right mirrored, their turns swapped
    turned_views: int = 0  # per servo or final state, the views 1..n turns either way (see above)
    other_goals: int = 0  # per state of a single-goal episode, instructions naming n other objects
    grounding_weight: float = 0.0  # weight of the grounding probe's loss (see above); 0: no probe
    dagger: float = 0.0  # share of collection steps driven by the policy training goes on from (see above)

    def __post_init__(self) -> None:
        for name in ("noise", "mirror", "dagger"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise FreqCacheError(f"{name} is a share of steps or samples, 0 to 1, not {getattr(self, name)}")
        if self.grounding_weight < 0:
            raise FreqCacheError(f"grounding_weight must be 0 or more, not {self.grounding_weight}")


@dataclass
class Demonstrations:
    """Every view of every collected episode, and one sample per decision."""

    frames: list[np.ndarray]  # per episode, (V, H, W, 3) uint8: the visited views, then the turned ones
    # (episode, step, view, instruction, expert action, its rule as an index in REGIMES): the history
    # is that of ``step``, the current view is ``frames[episode][view]`` (``view == step`` for a
    # visited state) and the prompt names ``instructions[instruction]``.
    samples: list[tuple[int, int, int, int, int, int]]
    instructions: list[str]  # the episodes' own, then the other goals' of each episode
    goal_cells: np.ndarray  # (samples, rows, cols) bool: the merged tokens of the current view showing the named goal
    collected: dict[str, Any] = field(default_factory=dict)  # the settings that made them: ``collection_settings``


COLLECTION = ("episodes", "noise", "seed", "max_steps", "turned_views", "other_goals", "dagger")  # what collect reads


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


def collect(
    settings: TrainSettings,
    log: Callable[[str], None] = print,
    split: str = "train",
    learner: Callable[[Any], int] | None = None,
) -> Demonstrations:
    """Roll the noisy expert (and ``learner``, a ``PolicyDriver``, on a ``dagger`` share of the
    steps) out on the first ``settings.episodes`` episodes of ``split``."""
    from freqcache_hf.navsim.world import world

    if (settings.dagger > 0) != (learner is not None):
        raise FreqCacheError("DAgger collection needs a policy to go on from (--init), and only DAgger uses one")
    rng = random.Random(settings.seed)
    env = world()
    frames, samples, instructions, cells = [], [], [], []
    for index in range(settings.episodes):
        episode = make_episode(split, index)
        fields = goal_fields(episode)
        driver = _NoisyExpert(env, Expert(episode, fields), _other_goal_experts(episode, settings.other_goals),
                              settings, rng, learner)  # fmt: skip
        trajectory = run_episode(env, episode, driver, settings.max_steps, fields)
        frames.append(np.stack(trajectory.frames + [view for _, view, *_ in driver.turned]))
        episode_samples, episode_cells = driver.samples(index, len(trajectory.frames), own=len(instructions))
        samples += episode_samples
        cells += episode_cells
        instructions += [episode.instruction] + [other.episode.instruction for other in driver.others]
        if index % 50 == 0:
            log(f"collected {index + 1}/{settings.episodes} episodes, {len(samples)} samples")
    return Demonstrations(frames, samples, instructions, np.stack(cells), collection_settings(settings, split))


GROUNDING_PIXELS = 16  # pixels of the goal that make a token's 28 x 28 cell one showing it


def goal_cells(view: np.ndarray, without: np.ndarray, cell: int = 28) -> np.ndarray:
    """(rows, cols) bool: the merged tokens of ``view`` that show the object ``without`` lacks
    (at least ``GROUNDING_PIXELS`` of the token's pixels differ)."""
    shown = (view != without).any(-1)
    height, width = shown.shape
    counts = shown.reshape(height // cell, cell, width // cell, cell).sum((1, 3))
    return counts >= GROUNDING_PIXELS


class _NoisyExpert:
    """One episode's driver: the expert's action, or with probability ``noise`` a random motion;
    it records the expert's label at every visited state, at the turned views and for the other
    goals, each with the tokens of its view that show its goal (see the module docstring)."""

    def __init__(self, env: Any, expert: Expert, others: list[Expert], settings: TrainSettings,
                 rng: random.Random, learner: Callable[[Any], int] | None = None) -> None:  # fmt: skip
        self.env, self.expert, self.others, self.settings, self.rng = env, expert, others, settings, rng
        self.learner = learner
        self.visited: list[tuple[int, int, np.ndarray]] = []  # (label, rule, goal cells) per step
        self.turned: list[tuple[int, np.ndarray, int, int, np.ndarray]] = []  # (step, view, label, rule, cells)
        self.renamed: list[tuple[int, int, int, int, np.ndarray]] = []  # (step, which other, label, rule, cells)

    def __call__(self, state: Any) -> int:
        label, regime = self.expert.decide(*state.pose, state.progress)
        goals, direction = self.expert.episode.goals, state.pose[2]
        goal = goals[min(state.progress, len(goals) - 1)]
        cells = goal_cells(state.frames[-1], self.env.view_without(goal, direction))
        self.visited.append((label, REGIMES.index(regime), cells))
        if regime in ("servo", "final"):
            self.turned += _turned_views(self.env, self.expert, state, self.settings.turned_views, goal)
        for k, other in enumerate(self.others):  # single-goal episodes only: progress is 0
            other_label, other_regime = other.decide(*state.pose, 0)
            other_cells = goal_cells(state.frames[-1], self.env.view_without(other.episode.goals[0], direction))
            self.renamed.append((state.step, k, other_label, REGIMES.index(other_regime), other_cells))
        if self.learner is not None and self.rng.random() < self.settings.dagger:
            action = self.learner(state)
            return label if action == STOP and label != STOP else action
        if label != STOP and self.rng.random() < self.settings.noise:
            return self.rng.choice((FORWARD, LEFT, RIGHT))
        return label

    def samples(self, episode: int, count: int, own: int) -> tuple[list[tuple[int, ...]], list[np.ndarray]]:
        """The recorded samples and their goal cells, for ``count`` visited views and the
        episode's own instruction at index ``own`` (the other goals' follow it)."""
        out = [(episode, step, step, own, label, regime) for step, (label, regime, _) in enumerate(self.visited)]
        turned = enumerate(self.turned, start=count)  # the turned views follow the visited ones
        out += [(episode, step, view, own, label, regime) for view, (step, _, label, regime, _) in turned]
        out += [(episode, step, step, own + 1 + k, label, regime) for step, k, label, regime, _ in self.renamed]
        cells = [record[-1] for record in [*self.visited, *self.turned, *self.renamed]]
        return out, cells


def _turned_views(
    env: Any, expert: Expert, state: Any, turns: int, goal: int
) -> list[tuple[int, np.ndarray, int, int, np.ndarray]]:
    """(step, view, expert action, rule, goal cells) at the headings 1..``turns`` turns either way
    of the state's."""
    x, z, direction = state.pose
    out = []
    for k in [k for n in range(1, turns + 1) for k in (n, -n)]:
        heading = direction + math.radians(TURN_STEP * k)
        label, regime = expert.decide(x, z, heading, state.progress)
        view = env.view_towards(heading)
        cells = goal_cells(view, env.view_without(goal, heading))
        out.append((state.step, view, label, REGIMES.index(regime), cells))
    return out


def _other_goal_experts(episode: Episode, count: int) -> list[Expert]:
    """Experts for the first ``count`` other objects of a single-goal episode's room as its goal
    (the distractors sharing the goal's colour and kind come first)."""
    if len(episode.goals) > 1:
        return []
    others = [k for k in range(len(episode.objects)) if k != episode.goals[0]][:count]
    return [Expert(replace(episode, goals=(k,))) for k in others]


def save_demonstrations(demos: Demonstrations, path: Path) -> None:
    """Keep collected demonstrations (a retrained policy then skips the collection)."""
    arrays = {f"frames_{i}": frames for i, frames in enumerate(demos.frames)}
    np.savez(path, samples=np.array(demos.samples), instructions=np.array(demos.instructions),
             goal_cells=demos.goal_cells, collected=json.dumps(demos.collected), **arrays)  # fmt: skip


def load_demonstrations(path: Path) -> Demonstrations:
    data = np.load(path)
    older = data["samples"].shape[1] != 6 or not {"goal_cells", "collected"} <= set(data.files)  # lacked these
    if older:
        raise FreqCacheError(f"{path} holds demonstrations of an older layout; collect them again")
    count = sum(name.startswith("frames_") for name in data.files)
    samples = [tuple(int(v) for v in row) for row in data["samples"]]
    frames = [data[f"frames_{i}"] for i in range(count)]
    collected = json.loads(str(data["collected"]))
    return Demonstrations(frames, samples, data["instructions"].tolist(), data["goal_cells"], collected)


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
    """Training batches: token ids (right-padded), attention mask, pixel values, grids, the
    position of each prompt's last token, the target token, and the grounding targets: the
    positions of the current view's tokens and whether each shows the named goal."""

    def __init__(self, demos: Demonstrations, processor: Any, settings: TrainSettings) -> None:
        self.demos, self.settings = demos, settings
        self.mean = tuple(processor.image_processor.image_mean)
        self.std = tuple(processor.image_processor.image_std)
        self.targets = action_token_ids(processor.tokenizer)
        self.pad = processor.tokenizer.pad_token_id
        height, width = demos.frames[0].shape[1:3]
        self.tokens_per_image = (height // 28) * (width // 28)  # row-major, as goal_cells' cells
        self.grid = [1, height // 14, width // 14]
        self._ids: dict[tuple[int, int], list[int]] = {}
        self.processor = processor
        self.image_token_id = processor.tokenizer.convert_tokens_to_ids(processor.image_token)  # 4.51's lacks the id
        # Transformers 5 computes M-RoPE's 2-D image positions only when told which tokens are
        # image tokens; without mm_token_type_ids a forward silently falls back to 1-D positions.
        self.token_types = "mm_token_type_ids" in processor.model_input_names

    def prompt_ids(self, instruction: int, n_history: int) -> list[int]:
        """Token ids of the prompt naming ``instructions[instruction]`` with ``n_history`` history
        images (cached: they depend on nothing else)."""
        key = (instruction, n_history)
        if key not in self._ids:
            messages = step_messages(self.demos.instructions[instruction], n_history)
            text = self.processor.apply_chat_template(messages, add_generation_prompt=True)
            pad = self.processor.image_token * self.tokens_per_image
            ids = self.processor.tokenizer(text.replace(self.processor.image_token, pad))["input_ids"]
            self._ids[key] = ids
        return self._ids[key]

    def make(self, chosen: list[int], mirrored: list[bool] | None = None) -> dict[str, torch.Tensor]:
        """A batch of the samples ``demos.samples[i]`` for ``i`` in ``chosen``; a ``mirrored``
        sample's views and goal cells are flipped left-right and its turn swapped (the mirror image
        of a room is another room the expert would solve so), except a search turn, which is the
        same in every room."""
        views, rows, targets, labels, cells = [], [], [], [], []
        for k, index in enumerate(chosen):
            episode, step, view, instruction, label, regime = self.demos.samples[index]
            history = sample_history(step, self.settings.num_history)
            sample_views = [self.demos.frames[episode][i] for i in [*history, view]]
            sample_cells = self.demos.goal_cells[index]
            if mirrored is not None and mirrored[k]:
                sample_views = [np.ascontiguousarray(view[:, ::-1]) for view in sample_views]
                sample_cells = sample_cells[:, ::-1]
                label = label if regime == SEARCH else MIRRORED.get(label, label)
            views += sample_views
            rows.append(self.prompt_ids(instruction, len(history)))
            targets.append(self.targets[label])
            labels.append(label)
            cells.append(sample_cells.reshape(-1))
        length = max(len(r) for r in rows)
        input_ids = torch.full((len(rows), length), self.pad)
        attention = torch.zeros((len(rows), length), dtype=torch.long)
        for i, row in enumerate(rows):
            input_ids[i, : len(row)] = torch.tensor(row)
            attention[i, : len(row)] = 1
        batch = {
            "input_ids": input_ids,
            "attention_mask": attention,
            "pixel_values": patchify(torch.from_numpy(np.stack(views)), self.mean, self.std),
            "image_grid_thw": torch.tensor([self.grid] * len(views)),
            "last": torch.tensor([len(r) - 1 for r in rows]),
            "target": torch.tensor(targets),
            "label": torch.tensor(labels),
            "cell_positions": self.current_view_positions(input_ids),
            "goal_cells": torch.from_numpy(np.stack(cells)).float(),
        }
        if self.token_types:
            batch["mm_token_type_ids"] = (input_ids == self.image_token_id).long()
        return batch

    def current_view_positions(self, input_ids: torch.Tensor) -> torch.Tensor:
        """(batch, tokens per image): where each prompt holds its current view, its last image tokens."""
        image = input_ids == self.image_token_id
        return torch.stack([torch.nonzero(row)[-self.tokens_per_image :, 0] for row in image])

    def model_inputs(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """What the model's forward takes, as the processor would have given it."""
        names = ["input_ids", "attention_mask", "pixel_values", "image_grid_thw"]
        return {name: batch[name] for name in names + (["mm_token_type_ids"] if self.token_types else [])}


def train(
    model: Any,
    processor: Any,
    demos: Demonstrations,
    settings: TrainSettings,
    log: Callable[[str], None] = print,
    after_epoch: Callable[[list[dict]], None] | None = None,
) -> list[dict]:
    """Behaviour cloning: cross-entropy of the expert's answer token at each prompt's last
    position (STOP weighted ``stop_weight``), plus ``grounding_weight`` times the grounding
    probe's loss; AdamW with linear warm-up and cosine decay. ``after_epoch(history)`` runs after
    each epoch with the epochs so far (the script keeps a checkpoint there). Trains where the model
    is (``model.device``); the batches are built on the CPU and moved there."""
    torch.manual_seed(settings.seed)
    device = model.device
    order_rng = random.Random(settings.seed)
    batches = Batches(demos, processor, settings)
    probe = None
    parameters = list(model.parameters())
    if settings.grounding_weight > 0:  # trained beside the model, dropped afterwards
        probe = torch.nn.Linear(model.get_output_embeddings().in_features, 1).to(device)
        parameters += list(probe.parameters())
    per_epoch = math.ceil(len(demos.samples) / settings.batch_size)
    optimiser, schedule = _optimiser(parameters, settings, per_epoch * settings.epochs)
    weights = torch.ones(model.lm_head.out_features, device=device)
    weights[batches.targets[STOP]] = settings.stop_weight
    history = []
    model.train()
    for epoch in range(settings.epochs):
        samples = list(range(len(demos.samples)))
        order_rng.shuffle(samples)
        seen, correct, loss_sum, grounded, begin = 0, 0, 0.0, 0.0, time.time()
        for start in range(0, len(samples), settings.batch_size):
            chosen = samples[start : start + settings.batch_size]
            batch = batches.make(chosen, [order_rng.random() < settings.mirror for _ in chosen])
            batch = {name: tensor.to(device) for name, tensor in batch.items()}
            logits, answer, grounding = _losses(model, batches, batch, weights, probe)
            loss = answer + settings.grounding_weight * grounding
            optimiser.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(parameters, 1.0)
            optimiser.step()
            schedule.step()
            seen += len(chosen)
            correct += int((logits.argmax(-1) == batch["target"]).sum())
            loss_sum += loss.item() * len(chosen)
            grounded += grounding.item() * len(chosen)
            if (start // settings.batch_size) % 100 == 0:
                log(
                    f"epoch {epoch} batch {start // settings.batch_size}/{per_epoch} loss {loss_sum / seen:.3f} "
                    f"acc {correct / seen:.3f} grounding {grounded / seen:.3f} ({time.time() - begin:.0f} s)"
                )
        history.append({"epoch": epoch, "loss": loss_sum / seen, "accuracy": correct / seen,
                        "grounding_loss": grounded / seen, "seconds": time.time() - begin})  # fmt: skip
        log(json.dumps(history[-1]))
        if after_epoch is not None:
            model.eval()
            after_epoch(history)
            model.train()
    model.eval()
    return history


def _optimiser(parameters: list[torch.nn.Parameter], settings: TrainSettings, total: int) -> tuple[Any, Any]:
    """AdamW and its schedule: ``warmup`` batches of linear warm-up, then cosine decay to 0 at ``total``."""
    optimiser = torch.optim.AdamW(parameters, lr=settings.lr, weight_decay=settings.weight_decay)

    def rate(i: int) -> float:
        if i < settings.warmup:
            return (i + 1) / settings.warmup
        return 0.5 * (1 + math.cos(math.pi * (i - settings.warmup) / max(1, total - settings.warmup)))

    return optimiser, torch.optim.lr_scheduler.LambdaLR(optimiser, rate)


def _losses(
    model: Any, batches: Batches, batch: dict, weights: torch.Tensor, probe: torch.nn.Linear | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The answer logits, the answer's cross-entropy and the grounding loss (0 without a probe)."""
    outputs = model(**batches.model_inputs(batch), output_hidden_states=probe is not None)
    logits = outputs.logits[torch.arange(len(batch["last"]), device=batch["last"].device), batch["last"]]
    answer = torch.nn.functional.cross_entropy(logits, batch["target"], weight=weights.to(logits.dtype))
    if probe is None:
        return logits, answer, torch.zeros((), dtype=answer.dtype)
    return logits, answer, grounding_loss(probe, outputs.hidden_states, batch)


def grounding_loss(probe: torch.nn.Linear, hidden_states: tuple[torch.Tensor, ...], batch: dict) -> torch.Tensor:
    """Binary cross-entropy of the probe telling the current view's goal tokens from the rest, on
    the hidden states one layer below the last: the last layer's attention reads them, so the
    answer can use what the probe asks for."""
    states = hidden_states[-2]
    rows = torch.arange(states.shape[0], device=states.device)[:, None]
    scores = probe(states[rows, batch["cell_positions"]]).squeeze(-1)
    return torch.nn.functional.binary_cross_entropy_with_logits(scores, batch["goal_cells"].to(scores.dtype))


def answer_logits(model: Any, inputs: dict[str, torch.Tensor], last: torch.Tensor) -> torch.Tensor:
    """Logits of the first answer token: each prompt's last position."""
    logits = model(**inputs).logits
    return logits[torch.arange(logits.shape[0]), last]


def save_policy(model: Any, out: Path, settings: TrainSettings, history: list[dict], init: dict | None = None) -> None:
    """The trained policy as an ordinary checkpoint folder, with ``training.json`` beside it
    (``init``: the ``training.json`` of the policy this run went on from, if any)."""
    from freqcache_hf.checkpoints import save_checkpoint

    save_checkpoint(model, out, "policy")
    record = {"settings": asdict(settings), "device": model.device.type, "epochs": history, "init": init}
    (out / "training.json").write_text(json.dumps(record, indent=2) + "\n")
