"""The demonstrations: the noisy expert's episodes, every visited view labelled under every object's
name with its goal map (see :mod:`freqcache_nav.training`), kept and loaded as ``.npz``."""

from __future__ import annotations

import json
import random
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from freqcache_nav.errors import NavError
from freqcache_nav.expert import Expert
from freqcache_nav.rollout import goal_fields, run_episode
from freqcache_nav.task import FORWARD, KINDS, LEFT, RIGHT, STOP, colour_and_kind, make_episode
from freqcache_nav.training.settings import LOOKALIKES, TrainSettings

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
        raise NavError(f"they were collected with {theirs}, not {ours}")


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
        raise NavError(f"{path} holds demonstrations of an older layout; collect them again")
    count = sum(name.startswith("frames_") for name in data.files)
    samples = [(int(e), int(v), str(n)) for e, v, n in zip(data["episodes"], data["views"], data["names"], strict=True)]
    frames = [data[f"frames_{i}"] for i in range(count)]
    return Demonstrations(frames, samples, data["goal_maps"], json.loads(str(data["collected"])))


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
