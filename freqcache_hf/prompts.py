"""Prompt templates for navigation steps, as chat messages for a Qwen2.5-VL processor.

``qwen``: the plain Qwen2.5-VL chat — the current frame, then the instruction.
``internvla-n1``: shaped like InternVLA-N1's System-2 prompt — the navigation-assistant text with
the instruction, then (when there are any) the history frames after "These are your historical
observations:", then the current observation and the question asking for the next action or a
pixel goal. The wording follows InternNav's prompt in spirit; it is not copied from it.
History frames are sampled as InternNav samples them: evenly over the steps so far
(``np.linspace``), re-sampled every step.
"""

from __future__ import annotations

import numpy as np

TEMPLATES = ("qwen", "internvla-n1")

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
    """Chat messages for one step: ``n_history`` history image placeholders (InternVLA-N1 only),
    then the current frame's."""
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
    raise ValueError(f"unknown prompt template {template!r}; choose one of: {', '.join(TEMPLATES)}")
