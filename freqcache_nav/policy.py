"""System 2: a Qwen2.5-VL checkpoint that answers, as generated text, where the named goal is in
the current view (``sighting.py``), built the way InternVLA-N1's System 2 answers its pixel goal.

Two prompts, the one a policy was trained on being recorded in its ``training.json``
(``policy_prompt``): ``goal``, the goal ("go to the red box") then the current view, as the
policies before history frames were trained; and ``internnav``, InternNav's System-2 prompt
(``freqcache_hf.prompts.internnav_messages``: its task text with the instruction, up to
``history`` earlier views after "These are your historical observations:", sampled as InternNav
samples them, then a phrase drawn at random and the current view). Either way the answer is
about the current view alone. The answer is decoded greedily and
constrained to the answer's grammar (a row digit then a column digit, or ``none``), as a robot's
controller parses its model's output; an untrained model then still drives, which the tests need.
How sure the answer is comes from the same call: the first answer token's log-odds of a row
digit against ``none``, under the model's own logits.

``map_head.safetensors`` beside the weights (written by training) is the per-token goal map's
linear head on the last hidden state of each current-view token: the auxiliary loss of training,
and at evaluation a second reading of the view beside the answer (``MapHeadReader``, full compute
only). It was meant as the answer's upper bound; at its 0.5 threshold the shipped one sees less
than the answer does (docs/navigation.md).
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from freqcache_hf.prompts import internnav_messages, sample_history
from freqcache_nav.errors import NavError
from freqcache_nav.sighting import NONE_WORD, Answer, answer_words, parse_answer, sighting_from_map

MAP_HEAD_FILE = "map_head.safetensors"
MAX_ANSWER_TOKENS = 2
PROMPTS = ("goal", "internnav")  # see the module docstring
MAX_HISTORY = 8  # InternNav's default num_history


def goal_instruction(goal_name: str) -> str:
    """The instruction System 2 is given for one goal, under either prompt."""
    return f"go to the {goal_name}"


def goal_messages(goal_name: str) -> list[dict]:
    """The ``goal`` prompt: the goal, then the current view."""
    return [{"role": "user", "content": [{"type": "text", "text": goal_instruction(goal_name)}, {"type": "image"}]}]


def system2_messages(goal_name: str, prompt: str, n_history: int, rng: random.Random) -> list[dict]:
    """System 2's messages for one step: ``n_history`` history image slots (``internnav`` only),
    then the current view's, which is always the last image."""
    if prompt == "goal":
        if n_history:
            raise NavError("the goal prompt has no history frames: a policy trained on it sees the current view")
        return goal_messages(goal_name)
    if prompt == "internnav":
        return internnav_messages(goal_instruction(goal_name), n_history, rng)
    raise NavError(f"unknown System 2 prompt {prompt!r}; choose one of: {', '.join(PROMPTS)}")


def policy_prompt(model_dir: Path) -> tuple[str, int]:
    """The prompt and the most history frames a policy was trained with, from its
    ``training.json`` (``goal`` and 0 for one trained before history frames, or without a record)."""
    path = Path(model_dir) / "training.json"
    settings = json.loads(path.read_text()).get("settings", {}) if path.is_file() else {}
    return str(settings.get("prompt", "goal")), int(settings.get("max_history", 0))


def answer_token_ids(tokenizer: Any, grid: tuple[int, int]) -> dict[str, int]:
    """Token id of every word of the answer's grammar (the digits of the grid and ``none``); each
    must be one token of the checkpoint's tokenizer."""
    ids = {}
    for word in answer_words(grid):
        tokens = tokenizer.encode(word, add_special_tokens=False)
        if len(tokens) != 1:
            raise NavError(f"the tokenizer splits the answer word {word!r} into {len(tokens)} tokens: no policy")
        ids[word] = tokens[0]
    return ids


class AnswerGrammar:
    """A logits processor for ``generate``: the first answer token is a row digit or ``none``,
    the second a column digit, or the end of the turn after ``none``."""

    def __init__(self, tokenizer: Any, grid: tuple[int, int]) -> None:
        ids = answer_token_ids(tokenizer, grid)
        self.none, self.end = ids[NONE_WORD], tokenizer.convert_tokens_to_ids("<|im_end|>")
        self.rows = torch.tensor([ids[str(r)] for r in range(grid[0])] + [self.none])
        self.cols = torch.tensor([ids[str(c)] for c in range(grid[1])])
        self.row_ids = set(self.rows.tolist()) - {self.none}

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        last = int(input_ids[0, -1])
        allowed = self.cols if last in self.row_ids else torch.tensor([self.end]) if last == self.none else self.rows
        masked = torch.full_like(scores, float("-inf"))
        allowed = allowed.to(scores.device)
        masked[:, allowed] = scores[:, allowed]
        return masked

    def log_odds(self, first_logits: torch.Tensor) -> float:
        """log P(a row digit) - log P(``none``) from the first answer token's unmasked logits."""
        logits = first_logits.float()
        row_ids = self.rows[:-1].to(logits.device)  # self.rows ends with ``none``
        return float(torch.logsumexp(logits[row_ids], 0) - logits[self.none])


def view_grid(model: Any, inputs: Any) -> tuple[int, int]:
    """(rows, cols) of the current view's merged tokens (the model's ``spatial_merge_size``
    patches a token, a side)."""
    merge = model.config.vision_config.spatial_merge_size
    _, height, width = (int(v) for v in inputs["image_grid_thw"][-1])
    return height // merge, width // merge


class System2:
    """The policy checkpoint as System 2: its inputs for a step and its answer (a sighting).

    ``prompt`` and ``history`` say how the step's prompt is built (see the module docstring);
    ``blank`` shows it grey views of the same size, every frame (the control that shows vision
    is used), ``blank_current`` only the current view, history frames real (the control that
    shows no history frame answers for the current view). ``reset(seed)`` starts an episode:
    the phrase before the current view is drawn from that seed, so runs repeat."""

    def __init__(self, model: Any, processor: Any, blank: bool = False, prompt: str = "goal", history: int = 0,
                 blank_current: bool = False) -> None:  # fmt: skip
        system2_messages("a goal", prompt, history, random.Random(0))  # checks the combination
        self.model, self.processor, self.blank, self.blank_current = model, processor, blank, blank_current
        self.prompt, self.history = prompt, history
        self.tokenizer = processor.tokenizer
        self.rng = random.Random(0)
        self._generate_kwargs: dict[tuple[int, int], dict[str, Any]] = {}  # per grid, built once

    def reset(self, seed: int) -> None:
        """A new episode: the drawn phrases start again from ``seed``."""
        self.rng = random.Random(seed)

    def step_images(self, frames: Sequence[np.ndarray]) -> list[np.ndarray]:
        """The step's images: up to ``history`` of the earlier views, sampled as InternNav
        samples them (``sample_history``), then the current view (the last of ``frames``)."""
        history = [frames[i] for i in sample_history(len(frames) - 1, self.history)]
        current = frames[-1]
        if self.blank or self.blank_current:
            current = np.full_like(current, 128)
        if self.blank:
            history = [np.full_like(view, 128) for view in history]
        return [*history, current]

    def messages(self, frames: Sequence[np.ndarray], goal_name: str) -> tuple[list[dict], list[Image.Image]]:
        """The chat messages and images asking where ``goal_name`` is in the current view (the
        last of ``frames``, the episode's views so far)."""
        images = self.step_images(frames)
        messages = system2_messages(goal_name, self.prompt, len(images) - 1, self.rng)
        return messages, [Image.fromarray(view) for view in images]

    def inputs(self, frames: Sequence[np.ndarray], goal_name: str) -> Any:
        """Processor inputs (batch of one) of :meth:`messages`, on the model's device."""
        return self.processor_inputs(*self.messages(frames, goal_name))

    def processor_inputs(self, messages: list[dict], images: list[Image.Image]) -> Any:
        """Processor inputs (batch of one) of one step's messages and images, on the model's device
        (each call of :meth:`messages` draws the step's phrase: build them once a step)."""
        text = self.processor.apply_chat_template(messages, add_generation_prompt=True)
        return self.processor(text=[text], images=images, return_tensors="pt").to(self.model.device)

    def generate_kwargs(self, inputs: Any) -> dict[str, Any]:
        """``generate``'s arguments for an answer on ``inputs``' grid (the grammar is built once a grid)."""
        from transformers import LogitsProcessorList

        grid = view_grid(self.model, inputs)
        if grid not in self._generate_kwargs:
            grammar = AnswerGrammar(self.tokenizer, grid)
            self._generate_kwargs[grid] = {"max_new_tokens": MAX_ANSWER_TOKENS, "do_sample": False,
                                           "logits_processor": LogitsProcessorList([grammar]),
                                           "output_logits": True, "return_dict_in_generate": True}  # fmt: skip
        return self._generate_kwargs[grid]

    def answer(self, generate: Callable[..., Any], inputs: Any) -> Answer:
        """What ``generate`` (``model.generate`` or a cache controller's) answers, and how sure."""
        kwargs = self.generate_kwargs(inputs)
        output = generate(**inputs, **kwargs)
        text = self.tokenizer.decode(output.sequences[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True)
        grammar = kwargs["logits_processor"][0]
        return Answer(parse_answer(text, view_grid(self.model, inputs)), grammar.log_odds(output.logits[0][0]))


def load_map_head(model_dir: Path, hidden_size: int) -> torch.nn.Linear:
    """The goal map's head saved beside a policy's weights."""
    from safetensors.torch import load_file

    path = Path(model_dir) / MAP_HEAD_FILE
    if not path.is_file():
        raise NavError(f"{model_dir} has no {MAP_HEAD_FILE}: it is no policy trained with a goal map")
    head = torch.nn.Linear(hidden_size, 1)
    head.load_state_dict(load_file(str(path)))
    return head.eval()


class MapHeadReader:
    """System 2 read through its map head: the sighting of the head's goal map, read from the
    last hidden state of every current-view token under full compute."""

    def __init__(self, model: Any, head: torch.nn.Linear, image_token_id: int, threshold: float = 0.5) -> None:
        self.model, self.head, self.image_token_id, self.threshold = (
            model,
            head.to(model.device),
            image_token_id,
            threshold,
        )

    def token_log_odds(self, inputs: Any) -> torch.Tensor:
        """(rows, cols): the head's log-odds, less the threshold's, for each current-view token."""
        outputs = self.model(**inputs, output_hidden_states=True)
        rows, cols = view_grid(self.model, inputs)
        positions = torch.nonzero(inputs["input_ids"][0] == self.image_token_id)[-rows * cols :, 0]  # the current view
        logits = self.head(outputs.hidden_states[-1][0, positions]).squeeze(-1).float()
        return (logits - math.log(self.threshold / (1 - self.threshold))).reshape(rows, cols)

    def answer(self, inputs: Any) -> Answer:
        """The goal map's sighting; how sure: its most certain token's log-odds."""
        log_odds = self.token_log_odds(inputs)
        return Answer(sighting_from_map((log_odds > 0).cpu().numpy()), float(log_odds.max()))
