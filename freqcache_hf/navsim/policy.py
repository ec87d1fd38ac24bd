"""A Qwen2.5-VL model as the robot's policy: InternVLA-N1's prompt shape, the action as the answer.

Each step the model sees the instruction, up to ``num_history`` earlier views (sampled as
InternNav samples them, ``np.linspace`` over the steps so far) and the current view, and answers
one token: ``STOP``, ``↑`` (forward 0.25 m), ``←`` or ``→`` (turn 15 degrees). The prompt is built by
``freqcache_hf.prompts.TemplatePrompts`` (template ``internvla-n1``), so training and evaluation
see the same text.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from PIL import Image

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.navsim.task import ACTION_WORDS, Episode
from freqcache_hf.prompts import navigation_messages, sample_history

NUM_HISTORY = 2
TEMPLATE = "internvla-n1"


def action_token_ids(tokenizer: Any) -> dict[int, int]:
    """Token id of each action's answer; every answer must be one token of the checkpoint's
    tokenizer (the policy decodes one token per step)."""
    ids = {}
    for action, word in ACTION_WORDS.items():
        tokens = tokenizer.encode(word, add_special_tokens=False)
        if len(tokens) != 1:
            raise FreqCacheError(f"the tokenizer splits the answer {word!r} into {len(tokens)} tokens: not a policy")
        ids[action] = tokens[0]
    return ids


def step_messages(instruction: str, n_history: int) -> list[dict]:
    return navigation_messages(instruction, TEMPLATE, n_history=n_history)


def step_images(frames: list[np.ndarray], num_history: int, blank: bool = False) -> list[Image.Image]:
    """The history views and the current one (the last of ``frames``) as PIL images; ``blank``
    replaces every view by a grey one of the same size (the control that shows vision is used)."""
    step = len(frames) - 1
    chosen = [frames[i] for i in sample_history(step, num_history)] + [frames[step]]
    if blank:
        chosen = [np.full_like(frame, 128) for frame in chosen]
    return [Image.fromarray(frame) for frame in chosen]


def step_inputs(
    processor: Any, episode: Episode, frames: list[np.ndarray], num_history: int, blank: bool = False
) -> Any:
    """Processor inputs (batch of one) for the step whose current view is ``frames[-1]``."""
    images = step_images(frames, num_history, blank)
    messages = step_messages(episode.instruction, len(images) - 1)
    text = processor.apply_chat_template(messages, add_generation_prompt=True)
    return processor(text=[text], images=images, return_tensors="pt")


class ActionsOnly:
    """A logits processor for ``generate``: every token but the actions' gets -inf, so the
    answer is always an action (a robot's controller parses its model's output the same way;
    an untrained model then still drives, which the tests need)."""

    def __init__(self, tokenizer: Any) -> None:
        self.allowed = torch.tensor(sorted(action_token_ids(tokenizer).values()))

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        masked = torch.full_like(scores, float("-inf"))
        allowed = self.allowed.to(scores.device)
        masked[:, allowed] = scores[:, allowed]
        return masked


def generate_kwargs(tokenizer: Any) -> dict[str, Any]:
    """The ``generate`` arguments of one policy step: one greedy token, actions only."""
    from transformers import LogitsProcessorList

    return {"max_new_tokens": 1, "do_sample": False, "logits_processor": LogitsProcessorList([ActionsOnly(tokenizer)])}


class ActionReader:
    """The action a generated answer names; an answer that is no action is an error, not a guess."""

    def __init__(self, tokenizer: Any) -> None:
        self.by_token = {token: action for action, token in action_token_ids(tokenizer).items()}

    def __call__(self, sequences: torch.Tensor, prompt_length: int) -> int:
        token = int(sequences[0, prompt_length])
        if token not in self.by_token:
            raise FreqCacheError(f"the policy answered token {token}, which is no action; is this a navsim policy?")
        return self.by_token[token]


class PolicyDriver:
    """A policy checkpoint as a driver for ``rollout.run_episode``: its greedy answer to each
    step's views. Called, it answers with full compute (training's DAgger rollouts, the trace
    benchmark); ``freqcache eval`` calls ``inputs`` and ``answer`` itself, to time the answer and
    to give it a cache controller's ``generate``. ``blank`` shows it grey views (see
    ``step_images``)."""

    def __init__(self, model: Any, processor: Any, num_history: int, blank: bool = False) -> None:
        self.model, self.processor, self.num_history, self.blank = model, processor, num_history, blank
        self.generate_kwargs = generate_kwargs(processor.tokenizer)
        self.reader = ActionReader(processor.tokenizer)

    def inputs(self, state: Any) -> Any:
        """The processor inputs of the step whose views are ``state.frames``, on the model's device."""
        inputs = step_inputs(self.processor, state.episode, state.frames, self.num_history, self.blank)
        return inputs.to(self.model.device)

    def answer(self, generate: Callable[..., torch.Tensor], inputs: Any) -> int:
        """The action that ``generate`` (``model.generate`` or a controller's) answers to ``inputs``."""
        output = generate(**inputs, **self.generate_kwargs)
        return self.reader(output, inputs["input_ids"].shape[1])

    def __call__(self, state: Any) -> int:
        with torch.no_grad():
            return self.answer(self.model.generate, self.inputs(state))
