"""The server's settings: one frozen value, checked once where it is made (the command line or a
test), before the model loads."""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.validate import check_fields

MIB = 1024 * 1024
MIN_TOKEN_LENGTH = 16  # a bearer token shorter than this is guessable


@dataclass(frozen=True)
class ServeSettings:
    """How the server listens, what a request may hold and what it may keep.

    Attributes:
        host, port: where it listens (port 0: any free port, printed at start).
        token: the bearer token every route but ``/health`` asks for (None: none asked); a
            host other than loopback needs one, or ``insecure``.
        insecure: listen beyond loopback without a token (said once at start).
        memory_budget: bytes all sessions may hold together (K/V, frame store, vision features,
            kept frames); past it, the least recently used idle sessions are evicted.
        max_sessions: sessions that may exist at once.
        queue_size: steps waiting or running at once; one more is answered 503 with Retry-After.
        timeout_s: a step not started this long after it arrived does not run (504).
        max_body_bytes: the largest request body (413 above it).
        max_images, max_image_pixels, max_request_pixels: images in one request, pixels (width x
            height) in one, and in all of them.
        max_tokens: the most answer tokens a request may ask for, and what it gets if it asks none.
        max_logprobs: the most ``top_logprobs`` a request may ask for.
        model_name: the name the OpenAI route answers with (``model`` field).
        instruction: ``/eval_dual``'s instruction when the request's JSON gives none.
        num_history: history frames ``/eval_dual`` samples into InternNav's System-2 prompt.
        resize: ``/eval_dual``'s frames are resized to this (width, height) first, as InternNav does.
        replica: this server's name among several behind one balancer: the session ids it issues
            begin ``NAME.``, so that the balancer routes each session to the replica that holds it
            (docs/serve.md, "Several servers").
    """

    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None
    insecure: bool = False
    memory_budget: int = 8 * 1024 * MIB
    max_sessions: int = 256
    queue_size: int = 32
    timeout_s: float = 60.0
    max_body_bytes: int = 32 * MIB
    max_images: int = 16
    max_image_pixels: int = 2048 * 2048
    max_request_pixels: int = 4096 * 4096
    max_tokens: int = 128
    max_logprobs: int = 20
    model_name: str = "freqcache"
    instruction: str = "Walk to the goal."
    num_history: int = 8
    resize_width: int = 384
    resize_height: int = 384
    replica: str | None = None

    def __post_init__(self) -> None:
        try:
            check_fields(self, "serve setting")
        except ValueError as error:
            raise FreqCacheError(str(error)) from None
        for name, low in (
            ("port", 0),
            ("memory_budget", 0),
            ("max_sessions", 1),
            ("queue_size", 1),
            ("max_body_bytes", 1024),
            ("max_images", 1),
            ("max_image_pixels", 1),
            ("max_request_pixels", 1),
            ("max_tokens", 1),
            ("max_logprobs", 0),
            ("num_history", 0),
            ("resize_width", 28),
            ("resize_height", 28),
        ):
            if getattr(self, name) < low:
                raise FreqCacheError(f"serve setting {name} must be at least {low}, got {getattr(self, name)}")
        if self.replica is not None and not re.fullmatch(r"[a-z0-9-]{1,16}", self.replica):
            raise FreqCacheError(f"serve setting replica must be 1 to 16 of a-z, 0-9 and -, got {self.replica!r}")
        if self.port > 65535:
            raise FreqCacheError(f"serve setting port must be at most 65535, got {self.port}")
        if not self.timeout_s > 0:
            raise FreqCacheError(f"serve setting timeout_s must be above 0, got {self.timeout_s}")
        if self.token is not None and len(self.token) < MIN_TOKEN_LENGTH:
            raise FreqCacheError(f"serve setting token must be at least {MIN_TOKEN_LENGTH} characters (guessable)")
        if not is_loopback(self.host) and self.token is None and not self.insecure:
            raise FreqCacheError(
                f"host {self.host!r} is reachable from other machines: give a bearer-token file "
                "(--token-file), or say --insecure-no-auth"
            )

    @property
    def resize(self) -> tuple[int, int]:
        return self.resize_width, self.resize_height


def is_loopback(host: str) -> bool:
    """Whether ``host`` only listens on this machine (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
