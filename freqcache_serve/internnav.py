"""InternNav's real-world route, ``POST /eval_dual``: the multipart request its client sends (an
RGB JPEG ``image``, a 16-bit PNG ``depth``, a ``json`` form field with ``reset``), a robot's
episode kept on the server, and the answer in the keys its client reads.

As InternNav's real-world agent does, each frame is resized (384x384), joins the episode's
frames, and System 2 is asked with InternNav's prompt: the task with the instruction, up to
``num_history`` earlier frames sampled evenly (``freqcache_hf.prompts.sample_history``), then the
first of its phrases and the current frame; an answer of one "↓" asks again after looking down,
the same frame unresized in a follow-up turn. Digits in the answer are a pixel goal (``[x, y]``
from "y x"), else its arrows are discrete actions (STOP 0, ↑ 1, ← 2, → 3, ↓ 5). There is no
System 1 here, so no ``trajectory`` key: a pixel goal is answered as ``pixel_goal`` alone.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

import numpy as np
from PIL import Image

from freqcache_hf.prompts import internnav_follow_up, internnav_messages, sample_history
from freqcache_serve.errors import bad_request
from freqcache_serve.images import colour_image, depth_image
from freqcache_serve.settings import ServeSettings

ACTIONS = {"STOP": 0, "↑": 1, "←": 2, "→": 3, "↓": 5}
LOOK_DOWN = [ACTIONS["↓"]]
JSON_FIELDS = {"reset", "idx", "instruction", "session"}


class FirstPhrase:
    """InternNav's real-world agent says its first phrase ("you can see ") before every current
    frame, where its evaluator draws one at random: a ``random.Random`` stand-in that does so."""

    def choice(self, options: tuple[str, ...]) -> str:
        return options[0]


@dataclass(frozen=True)
class DualRequest:
    """One checked ``/eval_dual`` request: the frame (RGB, as sent), the depth (metres; read and
    checked, unused without a System 1), whether the episode starts again, and its instruction."""

    image: Image.Image
    depth: np.ndarray | None
    reset: bool
    instruction: str | None
    session: str | None


def read_dual(form: dict, settings: ServeSettings) -> DualRequest:
    """The multipart form's fields (name to bytes or str) as a ``DualRequest``."""
    fields = read_json_field(form.get("json"))
    image = form.get("image")
    if not isinstance(image, bytes):
        raise bad_request("missing_field", "the multipart field 'image' (the RGB frame, a file) is required", "image")
    frame = colour_image(image, "image", settings.max_image_pixels)
    depth = form.get("depth")
    if depth is not None and not isinstance(depth, bytes):
        raise bad_request("invalid_field", "the multipart field 'depth' must be a file (16-bit PNG)", "depth")
    depth_map = depth_image(depth, "depth", settings.max_image_pixels) if depth is not None else None
    if depth_map is not None and depth_map.shape[:2] != (frame.height, frame.width):
        raise bad_request(
            "invalid_field",
            f"depth is {depth_map.shape[1]}x{depth_map.shape[0]}, the image "
            f"{frame.width}x{frame.height}: they must be one size",
            "depth",
        )
    return DualRequest(frame, depth_map, fields["reset"], fields.get("instruction"), fields.get("session"))


def read_json_field(text: object) -> dict:
    """The ``json`` form field: ``{"reset": bool, "idx": int, "instruction": str, "session": str}``."""
    if not isinstance(text, str):
        raise bad_request("missing_field", "the multipart field 'json' ({\"reset\": true|false}) is required", "json")
    try:
        fields = json.loads(text)
    except (ValueError, RecursionError):
        raise bad_request("invalid_json", "the field 'json' is not JSON", "json") from None
    if not isinstance(fields, dict) or not isinstance(fields.get("reset"), bool):
        raise bad_request("invalid_field", "the field 'json' must be an object with a boolean 'reset'", "json")
    unknown = sorted(set(fields) - JSON_FIELDS)
    if unknown:
        raise bad_request(
            "unsupported_field",
            f"json.{unknown[0]} is not a field /eval_dual reads ({', '.join(sorted(JSON_FIELDS))})",
            f"json.{unknown[0]}",
        )
    for name in ("instruction", "session"):
        if name in fields and (not isinstance(fields[name], str) or not fields[name].strip()):
            raise bad_request("invalid_field", f"json.{name} must be a non-empty string", f"json.{name}")
    return fields


class RobotEpisode:
    """One robot's episode: its frames (resized, uint8) and how its prompts are built."""

    def __init__(self, instruction: str, num_history: int) -> None:
        self.instruction, self.num_history = instruction, num_history
        self.frames: list[np.ndarray] = []

    def nbytes(self) -> int:
        """Bytes of the kept frames."""
        return sum(frame.nbytes for frame in self.frames)

    def prompt(self, frame: Image.Image) -> tuple[list[dict], list[Image.Image]]:
        """The step's messages and images, ``frame`` (resized) the current one; the frame joins
        the episode with ``keep`` once the step has run."""
        history = [Image.fromarray(self.frames[i]) for i in sample_history(len(self.frames), self.num_history)]
        messages = internnav_messages(self.instruction, len(history), FirstPhrase())  # type: ignore[arg-type]
        return messages, [*history, frame]

    def keep(self, frame: Image.Image) -> None:
        """``frame`` (resized) joins the episode, once its step ran."""
        self.frames.append(np.asarray(frame, dtype=np.uint8))


def look_down_prompt(messages: list[dict], images: list, answer: str, view: Image.Image) -> tuple[list, list]:
    """The follow-up turn after "↓": the answer, then the same frame unresized."""
    return internnav_follow_up(messages, answer, FirstPhrase()), [*images, view]  # type: ignore[arg-type]


def parse_answer(text: str) -> dict:
    """InternNav's keys for System 2's answer: ``pixel_goal`` ``[x, y]`` when it holds two numbers
    ("y x"), else ``discrete_action``, its arrows' action ids in order."""
    numbers = [int(n) for n in re.findall(r"\d+", text)]
    if len(numbers) >= 2:
        return {"pixel_goal": [numbers[1], numbers[0]]}
    pattern = "|".join(re.escape(action) for action in ACTIONS)
    return {"discrete_action": [ACTIONS[match] for match in re.findall(pattern, text)]}
