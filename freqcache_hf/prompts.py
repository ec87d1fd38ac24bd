"""Prompt templates for navigation steps, as chat messages for a Qwen2.5-VL processor.

``qwen``: the plain Qwen2.5-VL chat — the current frame, then the instruction.
``internvla-n1``: shaped like InternVLA-N1's System-2 prompt — the navigation-assistant text with
the instruction, then (when there are any) the history frames after "These are your historical
observations:", then the current observation and the question asking for the next action or a
pixel goal. The wording follows InternNav's prompt in spirit; it is not copied from it.
History frames are sampled as InternNav samples them: evenly over the steps so far
(``np.linspace``), re-sampled every step.

``internnav``: InternNav's own System-2 prompt construction, rebuilt step for step
(``InternNavPrompts``: text that changes between steps, follow-up turns).

``step_prompts(template, instruction, num_history)`` gives, for any of them, an object whose
``step(frame)`` returns each step's messages and images.
"""

from __future__ import annotations

import random
import re

import numpy as np

TEMPLATES = ("qwen", "internvla-n1", "internnav")

INTERNVLA_N1_TASK = "You are an autonomous navigation assistant. Your task is to {instruction}"
INTERNVLA_N1_HISTORY = " These are your historical observations: "
INTERNVLA_N1_CURRENT = " This is your current observation: "
INTERNVLA_N1_QUESTION = (
    " Where should you go next to stay on track? Please output the next action, one of STOP, ↑, ←, →, ↓, "
    'or the pixel coordinates "y x" of the next waypoint in the image.'
)


def sample_history(step: int, max_history: int = 8) -> list[int]:
    """Indices of the earlier steps shown as history at ``step``: up to ``max_history`` of
    0 .. step-1, evenly spaced (np.linspace), without repeats."""
    if step <= 0 or max_history <= 0:
        return []
    indices = np.linspace(0, step - 1, num=min(step, max_history), dtype=int)
    return sorted(set(indices.tolist()))


def navigation_messages(instruction: str, template: str = "qwen", n_history: int = 0) -> list[dict]:
    """Chat messages for one step of this project's templates (``qwen``, ``internvla-n1``):
    ``n_history`` history image placeholders (InternVLA-N1 only), then the current frame's."""
    if template == "qwen":
        if n_history:
            raise ValueError("history frames need the internvla-n1 prompt template")
        return [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": instruction}]}]
    if template == "internvla-n1":
        task = instruction.strip()
        task = task[0].lower() + task[1:] if task else task
        content: list[dict] = [{"type": "text", "text": INTERNVLA_N1_TASK.format(instruction=task)}]
        if n_history:
            content.append({"type": "text", "text": INTERNVLA_N1_HISTORY})
            content += [{"type": "image"} for _ in range(n_history)]
        content += [
            {"type": "text", "text": INTERNVLA_N1_CURRENT},
            {"type": "image"},
            {"type": "text", "text": INTERNVLA_N1_QUESTION},
        ]
        return [{"role": "user", "content": content}]
    raise ValueError(f"unknown prompt template {template!r}; choose one of: qwen, internvla-n1")


# --- InternNav's System-2 prompt, rebuilt step for step -----------------------------------------
# InternNav builds one text with "<image>" placeholders, splits it at them (newlines dropped, parts
# stripped, empty parts skipped) and draws the words before the current image at random each
# step; after a "look down" answer it sends a follow-up turn. The structure and the drawn phrases
# below are what FreqCache's matching has to follow; the task wording is this project's own.

IMAGE_PLACEHOLDER = "<image>"
INTERNNAV_TASK = (
    "You are an autonomous navigation assistant. Your task is to {instruction}. Where should you go next to "
    "stay on track? Please output the next waypoint's coordinates in the image. Please output STOP when you "
    "have successfully completed the task."
)
INTERNNAV_HISTORY = " These are your historical observations: {placeholders}."
INTERNNAV_CONJUNCTIONS = (
    "you can see ",
    "in front of you is ",
    "there is ",
    "you can spot ",
    "you are toward the ",
    "ahead of you is ",
    "in your sight is ",
)


def split_at_images(text: str) -> list[dict]:
    """Chat-message content from a text with ``<image>`` placeholders, split as InternNav splits
    it: newlines removed, each text part stripped, empty parts dropped."""
    content: list[dict] = []
    for part in re.split(f"({re.escape(IMAGE_PLACEHOLDER)})", text):
        if part == IMAGE_PLACEHOLDER:
            content.append({"type": "image"})
        elif part.replace("\n", "").strip():
            content.append({"type": "text", "text": part.replace("\n", "").strip()})
    return content


def internnav_messages(instruction: str, n_history: int, rng: random.Random) -> list[dict]:
    """One System-2 step's messages: the task with the instruction, ``n_history`` history image
    placeholders after the history sentence (none at step 0), then a randomly drawn phrase and
    the current image."""
    text = INTERNNAV_TASK.format(instruction=instruction.rstrip(". "))
    if n_history:
        text += INTERNNAV_HISTORY.format(placeholders=(IMAGE_PLACEHOLDER + "\n") * n_history)
    text += f" {rng.choice(INTERNNAV_CONJUNCTIONS)}{IMAGE_PLACEHOLDER}."
    return [{"role": "user", "content": split_at_images(text)}]


def internnav_follow_up(messages: list[dict], answer: str, rng: random.Random) -> list[dict]:
    """The look-down turn: the last step's messages, the model's answer as the assistant's
    message, and a new user turn with one more image (the view after looking down)."""
    turn = split_at_images(f" {rng.choice(INTERNNAV_CONJUNCTIONS)}{IMAGE_PLACEHOLDER}.")
    return [
        *messages,
        {"role": "assistant", "content": [{"type": "text", "text": answer}]},
        {"role": "user", "content": turn},
    ]


class InternNavPrompts:
    """Each System-2 call's messages and images, built the way InternNav's evaluator builds them.

    ``step(frame)`` is a regular step: the frame joins the episode's frames, up to
    ``num_history`` earlier ones are sampled as history (``np.linspace``), and the words before
    the current image are drawn at random. ``follow_up(answer, view)`` is the look-down turn
    after that step. Images are whatever the caller passes (PIL images for a processor).
    """

    def __init__(self, instruction: str, num_history: int = 8, seed: int = 0) -> None:
        self.instruction = instruction
        self.num_history = num_history
        self.rng = random.Random(seed)
        self.frames: list[object] = []
        self.messages: list[dict] = []
        self.images: list[object] = []

    def step(self, frame: object) -> tuple[list[dict], list[object]]:
        history = [self.frames[i] for i in sample_history(len(self.frames), self.num_history)]
        self.frames.append(frame)
        self.messages = internnav_messages(self.instruction, len(history), self.rng)
        self.images = [*history, frame]
        return self.messages, self.images

    def follow_up(self, answer: str, view: object) -> tuple[list[dict], list[object]]:
        self.messages = internnav_follow_up(self.messages, answer, self.rng)
        self.images = [*self.images, view]
        return self.messages, self.images


class TemplatePrompts:
    """Each step's messages and images with this project's ``qwen`` or ``internvla-n1`` template,
    up to ``num_history`` earlier frames sampled as history (``internvla-n1`` only)."""

    def __init__(self, instruction: str, template: str = "qwen", num_history: int = 0) -> None:
        navigation_messages(instruction, template, n_history=num_history)  # checks the combination
        self.instruction, self.template, self.num_history = instruction, template, num_history
        self.frames: list[object] = []

    def step(self, frame: object) -> tuple[list[dict], list[object]]:
        history = [self.frames[i] for i in sample_history(len(self.frames), self.num_history)]
        self.frames.append(frame)
        return navigation_messages(self.instruction, self.template, n_history=len(history)), [*history, frame]


def step_prompts(template: str, instruction: str, num_history: int = 0) -> TemplatePrompts | InternNavPrompts:
    """A prompt builder for ``template`` (one of ``TEMPLATES``); ``internnav`` draws its words
    with a fixed seed, so runs repeat."""
    if template == "internnav":
        return InternNavPrompts(instruction, num_history=num_history, seed=0)
    if template not in TEMPLATES:
        raise ValueError(f"unknown prompt template {template!r}; choose one of: {', '.join(TEMPLATES)}")
    return TemplatePrompts(instruction, template, num_history)


# --- the same messages for an OpenAI-compatible server (`freqcache serve`, vLLM, SGLang) ------------


def data_url(image: object, image_format: str = "PNG") -> str:
    """A PIL image as a base64 data URL (PNG: lossless, so a server sees the pixels sent)."""
    import base64
    import io

    buffer = io.BytesIO()
    image.save(buffer, format=image_format)  # type: ignore[attr-defined]
    return f"data:image/{image_format.lower()};base64," + base64.b64encode(buffer.getvalue()).decode()


def openai_messages(messages: list[dict], images: list[object], image_format: str = "PNG") -> list[dict]:
    """Chat-template messages (``{"type": "image"}`` slots) as OpenAI's chat messages, the images
    filled into the slots in order as ``image_url`` data URLs."""
    pictures = iter(images)
    converted = []
    for message in messages:
        content = [
            {"type": "image_url", "image_url": {"url": data_url(next(pictures), image_format)}}
            if part["type"] == "image"
            else part
            for part in message["content"]
        ]
        converted.append({"role": message["role"], "content": content})
    return converted
