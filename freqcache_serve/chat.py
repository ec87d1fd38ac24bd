"""OpenAI's chat-completions request, read into one checked step (``ChatStep``) before anything
runs, and the response built from the step's result.

Rules, in order (the first that fails answers 400 and names its field):

1. The body is a JSON object whose fields are all ones this route reads (a setting the server
   would ignore is refused, not dropped).
2. ``model`` names the served model, if given; ``n`` is 1; ``stream`` is false; ``stop`` is null.
3. ``messages`` is a non-empty list of ``{"role", "content"}`` with role system, user or
   assistant, the last one the user's; content is a string or a list of ``text`` and
   ``image_url`` parts, each image a base64 data URL; text holds none of the tokenizer's special
   tokens (they would forge image slots).
4. At most ``max_images`` images, each within ``max_image_pixels``.
5. ``max_tokens`` (or ``max_completion_tokens``) is 1 ... the server's limit; ``temperature``
   0 ... 2 (0: greedy; absent: the checkpoint's generation config); ``top_p`` in (0, 1];
   ``seed`` an integer; ``logprobs`` a boolean, ``top_logprobs`` 0 ... the server's
   ``max_logprobs`` (with ``logprobs``); ``guided_choice`` a list of strings
   (:mod:`freqcache_serve.grammar`).
6. The session is the ``user`` field, or the ``X-Session-Id`` header; both given, they agree.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from PIL import Image

from freqcache_serve.errors import ApiError, bad_request
from freqcache_serve.grammar import read_choices
from freqcache_serve.images import from_data_url
from freqcache_serve.settings import ServeSettings

FIELDS = {
    "model",
    "messages",
    "max_tokens",
    "max_completion_tokens",
    "temperature",
    "top_p",
    "seed",
    "n",
    "stream",
    "stop",
    "user",
    "logprobs",
    "top_logprobs",
    "guided_choice",
}
ROLES = ("system", "user", "assistant")


@dataclass(frozen=True)
class Sampling:
    """How the answer is decoded: ``do_sample`` None leaves it to the checkpoint's generation config."""

    max_new_tokens: int
    do_sample: bool | None = None
    temperature: float | None = None
    top_p: float | None = None
    seed: int | None = None
    top_logprobs: int | None = None  # None: no logprobs; 0: the chosen token's alone
    choices: tuple[str, ...] | None = None  # guided_choice (freqcache_serve.grammar)

    def generate_kwargs(self) -> dict[str, Any]:
        kwargs: dict[str, Any] = {"max_new_tokens": self.max_new_tokens}
        if self.do_sample is not None:
            kwargs["do_sample"] = self.do_sample
        if self.do_sample:
            kwargs["temperature"] = self.temperature
            if self.top_p is not None:
                kwargs["top_p"] = self.top_p
        return kwargs


@dataclass(frozen=True)
class ChatStep:
    """One checked chat request: the chat template's messages (images as ``{"type": "image"}``),
    the images in order, the decoding, and the session it steps (None: a one-off session)."""

    messages: list[dict]
    images: list[Image.Image]
    sampling: Sampling
    session: str | None


def read_chat(
    body: object, header_session: str | None, settings: ServeSettings, special_tokens: Sequence[str]
) -> ChatStep:
    """The request ``body`` (parsed JSON) as a ``ChatStep``, or the first rule's ApiError."""
    if not isinstance(body, dict):
        raise bad_request("invalid_body", "the body must be a JSON object")
    unknown = sorted(set(body) - FIELDS)
    if unknown:
        raise bad_request(
            "unsupported_field",
            f"unsupported field {unknown[0]!r} (this server reads: {', '.join(sorted(FIELDS))})",
            unknown[0],
        )
    check_model_and_shape(body, settings)
    messages, images = read_messages(body.get("messages"), settings, special_tokens)
    return ChatStep(messages, images, read_sampling(body, settings), read_session(body.get("user"), header_session))


def check_model_and_shape(body: dict, settings: ServeSettings) -> None:
    """Rule 2."""
    if "model" in body and body["model"] != settings.model_name:
        raise ApiError(
            404,
            "model_not_found",
            f"the model {str(body['model'])[:64]!r} is not served here (this server serves {settings.model_name!r})",
            "model",
        )
    if body.get("n", 1) != 1:
        raise bad_request("unsupported_value", f"n must be 1 (one answer a step), got {str(body['n'])[:32]}", "n")
    if body.get("stream", False) is not False:
        raise bad_request(
            "unsupported_value", "stream must be false: answers come whole, with their step record", "stream"
        )
    if body.get("stop") is not None:
        raise bad_request("unsupported_value", "stop sequences are not supported (stop must be null)", "stop")


def read_messages(
    messages: object, settings: ServeSettings, special_tokens: Sequence[str]
) -> tuple[list[dict], list[Image.Image]]:
    """Rules 3 and 4: the template's messages and the images."""
    if not isinstance(messages, list) or not messages:
        raise bad_request("invalid_messages", "messages must be a non-empty list", "messages")
    converted, images = [], []
    for index, message in enumerate(messages):
        param = f"messages[{index}]"
        if not isinstance(message, dict) or message.get("role") not in ROLES or "content" not in message:
            raise bad_request(
                "invalid_message", f"{param} must be {{'role': one of {', '.join(ROLES)}, 'content': ...}}", param
            )
        parts = read_content(message["content"], f"{param}.content", special_tokens)
        for part_param, url in [(p, part.pop("url")) for p, part in parts if "url" in part]:
            images.append(next_image(url, part_param, images, settings))
        converted.append({"role": message["role"], "content": [part for _, part in parts]})
    if converted[-1]["role"] != "user":
        raise bad_request(
            "invalid_messages",
            "the last message must be the user's (the answer follows it)",
            f"messages[{len(messages) - 1}].role",
        )
    return converted, images


def next_image(url: object, param: str, images: list[Image.Image], settings: ServeSettings) -> Image.Image:
    """The image at ``url``, within the request's limits given the ``images`` before it."""
    if len(images) == settings.max_images:
        raise bad_request("too_many_images", f"more than {settings.max_images} images in one request", param)
    image = from_data_url(url, param, settings.max_image_pixels)
    total = image.width * image.height + sum(i.width * i.height for i in images)
    if total > settings.max_request_pixels:
        raise ApiError(
            413,
            "images_too_large",
            f"the request's images hold more than the server's {settings.max_request_pixels} pixels together",
            param,
        )
    return image


def read_content(content: object, param: str, special_tokens: Sequence[str]) -> list[tuple[str, dict]]:
    """A message's content as (param, template part) pairs; image parts keep their URL under
    ``"url"`` until decoded."""
    if isinstance(content, str):
        content = [{"type": "text", "text": content}]
    if not isinstance(content, list):
        raise bad_request("invalid_content", f"{param} must be a string or a list of parts", param)
    parts = []
    for index, part in enumerate(content):
        part_param = f"{param}[{index}]"
        kind = part.get("type") if isinstance(part, dict) else None
        if kind == "text" and isinstance(part.get("text"), str):
            parts.append((part_param, {"type": "text", "text": part["text"]}))
        elif kind == "image_url":
            url = part.get("image_url")
            url = url.get("url") if isinstance(url, dict) else url
            parts.append((f"{part_param}.image_url", {"type": "image", "url": url}))
        else:
            raise bad_request(
                "invalid_content",
                f"{part_param} must be {{'type': 'text', 'text': str}} or "
                "{'type': 'image_url', 'image_url': {'url': data URL}}",
                part_param,
            )
    # The template joins a message's text parts: a token split across two is checked whole.
    check_text("".join(part["text"] for _, part in parts if part["type"] == "text"), param, special_tokens)
    return parts


def check_text(text: str, param: str, special_tokens: Sequence[str]) -> None:
    for token in special_tokens:
        if token in text:
            raise bad_request("special_token_in_text", f"{param} holds the special token {token!r}", param)


def read_sampling(body: dict, settings: ServeSettings) -> Sampling:
    """Rule 5."""
    field = "max_completion_tokens" if "max_completion_tokens" in body else "max_tokens"
    limit = number(body, field, int, 1, settings.max_tokens)
    temperature = number(body, "temperature", float, 0.0, 2.0)
    top_p = number(body, "top_p", float, 0.0, 1.0)
    if top_p == 0.0:
        raise bad_request("invalid_value", "top_p must be above 0", "top_p")
    seed = number(body, "seed", int, -(2**63), 2**63 - 1)
    do_sample = None if temperature is None else temperature > 0
    limit = settings.max_tokens if limit is None else limit
    return Sampling(
        limit,
        do_sample,
        temperature,
        top_p,
        seed,
        read_logprobs(body, settings),
        read_choices(body.get("guided_choice")),
    )


def read_logprobs(body: dict, settings: ServeSettings) -> int | None:
    """``logprobs`` and ``top_logprobs``: how many alternatives each answer token reports (None: no
    logprobs), of the model's own distribution (before any grammar or sampling setting)."""
    wanted = body.get("logprobs", False)
    if not isinstance(wanted, bool):
        raise bad_request("invalid_value", "logprobs must be true or false", "logprobs")
    top = number(body, "top_logprobs", int, 0, settings.max_logprobs)
    if top is not None and not wanted:
        raise bad_request("invalid_value", "top_logprobs needs logprobs: true", "top_logprobs")
    return (top or 0) if wanted else None


def number(body: dict, name: str, kind: type, low: float, high: float) -> Any:
    """``body[name]`` (None when absent or null) if it is a ``kind`` within [low, high]."""
    value = body.get(name)
    if value is None:
        return None
    ok = isinstance(value, int | float) and not isinstance(value, bool) and -1e300 < value < 1e300
    if kind is int:
        ok = ok and float(value).is_integer()
    if not ok or not low <= value <= high:
        raise bad_request(
            "invalid_value",
            f"{name} must be {'an integer' if kind is int else 'a number'} from {low:g} to {high:g}, got {value!r}",
            name,
        )
    return kind(value)


def read_session(user: object, header: str | None) -> str | None:
    """Rule 6."""
    if user is not None and not isinstance(user, str):
        raise bad_request("invalid_value", "user must be a string (the session id)", "user")
    if user is not None and header is not None and user != header:
        raise bad_request("invalid_value", "the user field and the X-Session-Id header name different sessions", "user")
    return user if user is not None else header


def completion(step_result: Any, settings: ServeSettings) -> dict:
    """OpenAI's chat-completion response, with FreqCache's step record under ``freqcache``."""
    return {
        "id": f"chatcmpl-{secrets.token_hex(12)}",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": settings.model_name,
        "choices": [
            {
                "index": 0,
                "message": {"role": "assistant", "content": step_result.text},
                "finish_reason": step_result.finish_reason,
                "logprobs": step_result.logprobs,
            }
        ],
        "usage": {
            "prompt_tokens": step_result.n_prompt,
            "completion_tokens": step_result.n_answer,
            "total_tokens": step_result.n_prompt + step_result.n_answer,
        },
        "freqcache": step_result.report(),
    }
