"""System 2: a Qwen2.5-VL checkpoint that answers, as generated text, where the named goal is in
the current view (``sighting.py``), built the way InternVLA-N1's System 2 answers its pixel goal.

The prompt is the goal ("go to the red box"), then the current view; no history frames (the
task needs none: System 1 keeps what state there is). The answer is decoded greedily and
constrained to the answer's grammar (a row digit then a column digit, or ``none``), as a robot's
controller parses its model's output; an untrained model then still drives, which the tests need.
How sure the answer is comes from the same call: the first answer token's log-odds of a row
digit against ``none``, under the model's own logits.

``map_head.safetensors`` beside the weights (written by training) is the per-token goal map's
linear head on the last hidden state of each current-view token: the auxiliary loss of training,
and at evaluation a second reading of the view beside the answer (``MapHeadReader``, full compute
only). It was meant as the answer's upper bound; at its 0.5 threshold the shipped one sees less
than the answer does (README, "Closed loop").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.navsim.sighting import NONE_WORD, Answer, parse_answer, sighting_from_map

MAP_HEAD_FILE = "map_head.safetensors"
MAX_ANSWER_TOKENS = 2


def goal_messages(goal_name: str) -> list[dict]:
    """System 2's prompt: the goal, then the current view."""
    return [{"role": "user", "content": [{"type": "text", "text": f"go to the {goal_name}"}, {"type": "image"}]}]


def answer_token_ids(tokenizer: Any, grid: tuple[int, int]) -> dict[str, int]:
    """Token id of every word of the answer's grammar (the digits of the grid and ``none``); each
    must be one token of the checkpoint's tokenizer."""
    ids = {}
    for word in [NONE_WORD, *(str(k) for k in range(max(grid)))]:
        tokens = tokenizer.encode(word, add_special_tokens=False)
        if len(tokens) != 1:
            raise FreqCacheError(f"the tokenizer splits the answer word {word!r} into {len(tokens)} tokens: no policy")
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


def view_grid(inputs: Any) -> tuple[int, int]:
    """(rows, cols) of the current view's merged tokens."""
    _, height, width = (int(v) for v in inputs["image_grid_thw"][-1])
    return height // 2, width // 2


class System2:
    """The policy checkpoint as System 2: its inputs for a step and its answer (a sighting).
    ``blank`` shows it grey views of the same size (the control that shows vision is used)."""

    def __init__(self, model: Any, processor: Any, blank: bool = False) -> None:
        self.model, self.processor, self.blank = model, processor, blank
        self.tokenizer = processor.tokenizer
        self._generate_kwargs: dict[tuple[int, int], dict[str, Any]] = {}  # per grid, built once

    def inputs(self, view: np.ndarray, goal_name: str) -> Any:
        """Processor inputs (batch of one) asking where ``goal_name`` is in ``view``, on the model's device."""
        view = np.full_like(view, 128) if self.blank else view
        text = self.processor.apply_chat_template(goal_messages(goal_name), add_generation_prompt=True)
        inputs = self.processor(text=[text], images=[Image.fromarray(view)], return_tensors="pt")
        return inputs.to(self.model.device)

    def generate_kwargs(self, inputs: Any) -> dict[str, Any]:
        """``generate``'s arguments for an answer on ``inputs``' grid (the grammar is built once a grid)."""
        from transformers import LogitsProcessorList

        grid = view_grid(inputs)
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
        return Answer(parse_answer(text, view_grid(inputs)), grammar.log_odds(output.logits[0][0]))


def load_map_head(model_dir: Path, hidden_size: int) -> torch.nn.Linear:
    """The goal map's head saved beside a policy's weights."""
    from safetensors.torch import load_file

    path = Path(model_dir) / MAP_HEAD_FILE
    if not path.is_file():
        raise FreqCacheError(f"{model_dir} has no {MAP_HEAD_FILE}: it is no policy trained with a goal map")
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
        positions = torch.nonzero(inputs["input_ids"][0] == self.image_token_id)[:, 0]
        logits = self.head(outputs.hidden_states[-1][0, positions]).squeeze(-1).float()
        return (logits - math.log(self.threshold / (1 - self.threshold))).reshape(view_grid(inputs))

    def answer(self, inputs: Any) -> Answer:
        """The goal map's sighting; how sure: its most certain token's log-odds."""
        log_odds = self.token_log_odds(inputs)
        return Answer(sighting_from_map((log_odds > 0).cpu().numpy()), float(log_odds.max()))
