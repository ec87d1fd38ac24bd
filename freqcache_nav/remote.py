"""System 2 behind a ``freqcache serve`` server (``freqcache eval --server URL``): the same prompt
and answer grammar as in-process, sent over OpenAI's chat route.

The grammar travels as ``guided_choice`` (every "row column" of the view's grid, and "none"), so
the server decodes under the same constraint the in-process logits processor sets; how sure the
answer is (the first answer token's log-odds of a row digit against "none", under the model's
own logits) comes from the first token's ``top_logprobs``, which must hold every row digit and
"none" (a server started with ``--max-logprobs`` at least the policy's vocabulary guarantees it).
Each episode is a session of its own on the server. The client is the standard library's.
"""

from __future__ import annotations

import json
import math
import urllib.error
import urllib.parse
import urllib.request

from freqcache_hf.prompts import openai_messages
from freqcache_nav.errors import NavError
from freqcache_nav.sighting import NONE_WORD, Answer, parse_answer

TIMEOUT_S = 600


def check_url(url: str) -> str:
    """``url`` without a trailing slash, if it is an http(s) URL with a host."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise NavError(f"--server {url!r}: give the server's http:// or https:// URL")
    return url.rstrip("/")


class RemoteSystem2:
    """System 2's prompts (``System2.messages``) answered by the server at ``url``, for a view of
    ``grid`` (rows, cols) tokens; ``token``: the server's bearer token, if it asks for one."""

    def __init__(self, url: str, grid: tuple[int, int], token: str | None = None) -> None:
        self.url, self.grid, self.token = check_url(url), grid, token
        self.choices = [f"{r}{c}" for r in range(grid[0]) for c in range(grid[1])] + [NONE_WORD]
        self.top_logprobs = 0

    def call(self, method: str, path: str, body: dict | None = None) -> dict:
        """One request; the server's error as a NavError with its message."""
        data = json.dumps(body).encode() if body is not None else b"" if method == "POST" else None
        request = urllib.request.Request(f"{self.url}{path}", data=data, method=method, headers=self.headers())
        try:
            with urllib.request.urlopen(request, timeout=TIMEOUT_S) as reply:
                return json.load(reply)
        except urllib.error.HTTPError as error:
            detail = json.loads(error.read() or b"{}").get("error", {}).get("message", error.reason)
            raise NavError(f"the server at {self.url} answered {error.code} to {method} {path}: {detail}") from None
        except (urllib.error.URLError, OSError) as error:
            raise NavError(f"cannot reach the server at {self.url}: {getattr(error, 'reason', error)}") from None

    def headers(self) -> dict[str, str]:
        token = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        return {"Content-Type": "application/json", **token}

    def health(self) -> dict:
        """The server's ``/health`` (its settings, its ``max_logprobs``)."""
        health = self.call("GET", "/health")
        self.top_logprobs = int(health["max_logprobs"])
        return health

    def open_session(self) -> str:
        """A new session on the server (one per episode)."""
        return self.call("POST", "/v1/sessions")["id"]

    def close_session(self, session: str) -> None:
        """Delete the episode's session."""
        self.call("DELETE", f"/v1/sessions/{session}")

    def answer(self, messages: list[dict], images: list, session: str) -> tuple[Answer, dict]:
        """The answer for one step's messages and images (``System2.messages``), as
        ``System2.answer`` gives it in-process, and the step's record."""
        body = {
            "messages": openai_messages(messages, images),
            "max_tokens": 2,
            "temperature": 0,
            "guided_choice": self.choices,
            "logprobs": True,
            "top_logprobs": self.top_logprobs,
            "user": session,
        }
        reply = self.call("POST", "/v1/chat/completions", body)
        text = reply["choices"][0]["message"]["content"]
        first = reply["choices"][0]["logprobs"]["content"][0]["top_logprobs"]
        return Answer(parse_answer(text, self.grid), self.log_odds(first)), reply["freqcache"]["record"]

    def log_odds(self, top: list[dict]) -> float:
        """log P(a row digit) - log P(none) from the first answer token's top logprobs."""
        logprobs = {entry["token"]: entry["logprob"] for entry in top}
        words = [str(r) for r in range(self.grid[0])] + [NONE_WORD]
        missing = [word for word in words if word not in logprobs]
        if missing:
            raise NavError(
                f"the server's top_logprobs ({len(top)}) miss the answer words {missing}: start it with "
                "--max-logprobs at least the policy's vocabulary"
            )
        rows = [logprobs[str(r)] for r in range(self.grid[0])]
        peak = max(rows)
        return peak + math.log(sum(math.exp(v - peak) for v in rows)) - logprobs[NONE_WORD]
