"""Prompt templates for navigation steps, as chat messages for a Qwen2.5-VL processor.

``qwen``: the plain Qwen2.5-VL chat — the current frame, then the instruction.
``internvla-n1``: shaped like InternVLA-N1's System-2 prompt — the navigation-assistant text with
the instruction, the current observation, and the question asking for the next action or pixel
goal. The wording follows InternNav's prompt in spirit; it is not copied from it.
"""

from __future__ import annotations

TEMPLATES = ("qwen", "internvla-n1")

INTERNVLA_N1_TASK = "You are an autonomous navigation assistant. Your task is to {instruction}"
INTERNVLA_N1_QUESTION = (
    " This is your current observation. Where should you go next to stay on track? Please output the "
    'next action, one of STOP, ↑, ←, →, ↓, or the pixel coordinates "y x" of the next waypoint in the image.'
)


def navigation_messages(instruction: str, template: str = "qwen") -> list[dict]:
    """Chat messages for one step with one image placeholder (the current frame)."""
    if template == "qwen":
        return [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": instruction}]}]
    if template == "internvla-n1":
        task = instruction.strip()
        task = task[0].lower() + task[1:] if task else task
        return [
            {
                "role": "user",
                "content": [
                    {"type": "text", "text": INTERNVLA_N1_TASK.format(instruction=task)},
                    {"type": "image"},
                    {"type": "text", "text": INTERNVLA_N1_QUESTION},
                ],
            }
        ]
    raise ValueError(f"unknown prompt template {template!r}; choose one of: {', '.join(TEMPLATES)}")
