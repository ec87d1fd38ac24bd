"""What the model tests share: InternNav's System-2 prompts on the office walk, as processor inputs."""

from __future__ import annotations

from typing import Any

from freqcache_hf.prompts import InternNavPrompts

INSTRUCTION = "Walk along the corridor and stop at the second door on the left."


def inputs_for(processor: Any, messages: list[dict], images: list) -> Any:
    """The processor's tensors for one prompt (chat template, generation prompt added)."""
    text = processor.apply_chat_template(messages, add_generation_prompt=True)
    return processor(text=[text], images=images, return_tensors="pt")


def internnav_inputs(processor: Any, frames: Any, steps: int, num_history: int, seed: int = 0) -> list[Any]:
    """Each step's inputs as InternNav's System 2 builds them, on every third office frame."""
    prompts = InternNavPrompts(INSTRUCTION, num_history=num_history, seed=seed)
    return [inputs_for(processor, *prompts.step(frames.image(3 * t))) for t in range(steps)]
