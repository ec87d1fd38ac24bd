"""The server's sessions: one per robot, issued with an unguessable id, each held by at most one
request at a time, all of them together kept within one memory budget.

The table itself is touched on the event loop (create, delete, hold); what a session holds
(FreqCache's history, ``/eval_dual``'s frames) only on the model's thread, where ``account``
measures it and evicts the least recently used idle sessions past the budget. An evicted
session stays known: its cache and frames are gone, and its next step says so (the chat route
recomputes it in full; ``/eval_dual`` refuses it until the robot resets, since its history is
what the prompt is built from).
"""

from __future__ import annotations

import contextlib
import secrets
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from freqcache_serve.errors import ApiError

ID_BYTES = 18  # 144 random bits: unguessable
DEFAULT_ROBOT = "default"  # /eval_dual without a session id: InternNav's client, one robot per server


@dataclass
class ServedSession:
    """One robot's session. ``evicted``: its cache was dropped since its last step; ``robot``:
    ``/eval_dual``'s episode (frames and prompts), None before its first frame."""

    id: str
    created: float
    last_used: float
    steps: int = 0
    busy: bool = False
    evicted: bool = False
    robot: Any = None
    nbytes: int = 0


class SessionTable:
    """Sessions by id, and the bytes they hold."""

    def __init__(self, max_sessions: int, memory_budget: int, replica: str | None = None) -> None:
        self.max_sessions, self.memory_budget = max_sessions, memory_budget
        self.prefix = f"{replica}." if replica else ""  # a balancer routes a session by it
        self.sessions: dict[str, ServedSession] = {}
        self.bytes_held = 0
        self.evictions = 0
        self._add(DEFAULT_ROBOT)

    def create(self) -> ServedSession:
        """A new session; at the limit, the least recently used idle session that holds nothing
        (never stepped, or evicted) makes room, else 503."""
        if len(self.sessions) >= self.max_sessions:
            idle = [
                s
                for s in self.sessions.values()
                if s.id != DEFAULT_ROBOT and not s.busy and (s.evicted or s.steps == 0)
            ]
            if not idle:
                raise ApiError(
                    503,
                    "too_many_sessions",
                    f"the server holds its limit of {self.max_sessions} sessions, each holding its "
                    "history: delete one first",
                    headers={"Retry-After": "1"},
                )
            self.sessions.pop(min(idle, key=lambda s: s.last_used).id)
        return self._add(self.prefix + secrets.token_urlsafe(ID_BYTES))

    def _add(self, session_id: str) -> ServedSession:
        now = time.monotonic()
        self.sessions[session_id] = ServedSession(session_id, now, now)
        return self.sessions[session_id]

    def get(self, session_id: str) -> ServedSession:
        """The session of ``session_id``, or 404."""
        session = self.sessions.get(session_id)
        if session is None:
            raise ApiError(
                404,
                "unknown_session",
                f"unknown session {session_id[:64]!r}: never created here, deleted, or from before the "
                "server restarted; create one with POST /v1/sessions",
                "session",
            )
        return session

    @contextlib.contextmanager
    def hold(self, session: ServedSession) -> Iterator[ServedSession]:
        """The session for one request; a second request while it is held is refused (409)."""
        if session.busy:
            raise ApiError(
                409, "session_busy", f"session {session.id!r} has a step in flight: send one step at a time", "session"
            )
        session.busy = True
        try:
            yield session
        finally:
            session.busy = False
            session.last_used = time.monotonic()

    def remove(self, session: ServedSession) -> None:
        """Forget ``session`` (its FreqCache history was closed on the model's thread); the bytes
        held are measured again after the next step."""
        if session.busy:
            raise ApiError(409, "session_busy", f"session {session.id!r} has a step in flight", "session")
        self.sessions.pop(session.id, None)
        if session.id == DEFAULT_ROBOT:  # always there: deleting it starts it again
            self._add(DEFAULT_ROBOT)

    def account(self, controller: Any, current: str | None) -> list[str]:
        """Measure every session (on the model's thread) and, while all of them hold more than
        the budget, evict the least recently used idle ones; ``current`` (the session that just
        stepped) goes last, and a session whose step waits in the queue is left alone. The ids
        evicted."""
        sessions = list(self.sessions.values())  # the event loop may add or remove one meanwhile
        for session in sessions:
            session.nbytes = held_bytes(controller, session)
        held = sum(session.nbytes for session in sessions)
        evicted = []
        candidates = [s for s in sessions if s.id == current or not s.busy]
        for session in sorted(candidates, key=lambda s: (s.id == current, s.last_used)):
            if held <= self.memory_budget:
                break
            if session.nbytes:
                held -= session.nbytes
                self.evict(controller, session)
                evicted.append(session.id)
        self.bytes_held = held
        return evicted

    def evict(self, controller: Any, session: ServedSession) -> None:
        """Drop what ``session`` holds (it stays known: see the module docstring)."""
        controller.close(session.id)
        session.robot, session.evicted, session.nbytes = None, True, 0
        self.evictions += 1


def held_bytes(controller: Any, session: ServedSession) -> int:
    """What ``session`` holds: FreqCache's history of it and ``/eval_dual``'s kept frames."""
    cached = controller.sessions.get(session.id)
    return (cached.nbytes() if cached is not None else 0) + (session.robot.nbytes() if session.robot else 0)
