"""What one request does on the model's thread: a chat step or a robot's ``/eval_dual`` step,
then the sessions' accounting. A step either happens whole (the session's step count goes on, its
cache and frames are kept) or not at all; a model that raises mid-step leaves that session's
FreqCache history dropped (its next step recomputes in full, and says so) and every other
session as it was. (An ``/eval_dual`` step whose look-down turn fails has happened: its first
call ran, its frame is kept and its step counts; the error says so.)"""

from __future__ import annotations

import secrets
from typing import Any

from freqcache_serve.chat import ChatStep, Sampling
from freqcache_serve.errors import ApiError
from freqcache_serve.internnav import LOOK_DOWN, DualRequest, RobotEpisode, look_down_prompt, parse_answer
from freqcache_serve.sessions import ServedSession, SessionTable
from freqcache_serve.worker import StepResult, Worker


def chat_step(worker: Worker, table: SessionTable, session: ServedSession | None, chat: ChatStep) -> StepResult:
    """One chat request in ``session`` (None: a one-off session, closed after the step)."""
    name = session.id if session is not None else f"oneoff-{secrets.token_hex(8)}"
    after_eviction = session is not None and session.evicted
    try:
        text, facts = guarded(worker, session, lambda: worker.generate(name, chat.messages, chat.images, chat.sampling))
    finally:
        if session is None:
            worker.controller.close(name)
    step = advance(table, worker, session)
    return result(text, facts, session, step, after_eviction)


def dual_step(worker: Worker, table: SessionTable, session: ServedSession, request: DualRequest) -> tuple[dict, list]:
    """One ``/eval_dual`` frame of the robot ``session``: InternNav's answer keys, and the step
    results (two after a look-down)."""
    settings = worker.settings
    if request.reset or session.robot is None:
        if session.evicted and not request.reset:
            raise ApiError(
                409,
                "session_evicted",
                f"session {session.id!r}'s episode was evicted (idle while the server needed memory): "
                "send reset: true to start it again",
                "json.reset",
            )
        worker.controller.close(session.id)
        session.robot = RobotEpisode(request.instruction or settings.instruction, settings.num_history)
        session.evicted = False
    episode: RobotEpisode = session.robot
    frame = request.image.resize(settings.resize)
    messages, images = episode.prompt(frame)
    greedy = Sampling(settings.max_tokens, do_sample=False)
    after_eviction = session.evicted  # the cache dropped by a failed step; the frames kept
    text, facts = guarded(worker, session, lambda: worker.generate(session.id, messages, images, greedy))
    calls, keys = [(text, facts)], parse_answer(text)
    try:
        if keys.get("discrete_action") == LOOK_DOWN:
            messages, images = look_down_prompt(messages, images, text, request.image)
            text, facts = guarded(worker, session, lambda: worker.generate(session.id, messages, images, greedy))
            calls.append((text, facts))
            keys = parse_answer(text)
    except ApiError as error:
        error.message += "; the step's first call ran and counts (its look-down turn did not)"
        raise
    finally:  # the first call happened: the frame joins the episode, the step counts
        episode.keep(frame)
        step = advance(table, worker, session)
    return keys, [result(t, f, session, step, after_eviction and k == 0) for k, (t, f) in enumerate(calls)]


def guarded(worker: Worker, session: ServedSession | None, step: Any) -> tuple[str, dict]:
    """``step()``; a failure inside the model drops the session's FreqCache history (a 500 that
    says so), a refused request (ApiError) leaves it as it was."""
    try:
        return step()
    except ApiError:
        raise
    except Exception as error:
        if session is not None:
            worker.controller.close(session.id)
            session.evicted = True
        reason = (str(error).strip().splitlines() or [""])[0][:200]
        dropped = f"; session {session.id!r}'s cache was dropped: its next step recomputes in full" if session else ""
        raise ApiError(
            500, "model_error", f"the model failed on this step ({type(error).__name__}: {reason}){dropped}"
        ) from error


def advance(table: SessionTable, worker: Worker, session: ServedSession | None) -> int | None:
    """The step happened: the session's count goes on, the budget is kept. The step's index
    within its session (None for a one-off request)."""
    step = None
    if session is not None:
        step, session.steps, session.evicted = session.steps, session.steps + 1, False
    table.account(worker.controller, session.id if session is not None else None)
    return step


def result(text: str, facts: dict, session: ServedSession | None, step: int | None, after_eviction: bool) -> StepResult:
    return StepResult(
        text=text,
        finish_reason=facts["finish_reason"],
        n_prompt=facts["n_prompt"],
        n_answer=facts["n_answer"],
        session=session.id if session is not None else None,
        step=step,
        after_eviction=after_eviction,
        record=facts["record"],
        latency_ms={"generate": round(facts["total_ms"], 3)},
        logprobs=facts["logprobs"],
        evicted=session is not None and session.evicted,
    )
