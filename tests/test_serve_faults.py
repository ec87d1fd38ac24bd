"""``freqcache serve`` under faults, on a real process: a full queue, a step past its time limit, a
busy session, a client gone mid-step, a model that raises, SIGTERM, SIGKILL and a restart, and a
memory budget smaller than the sessions. Each fault's loop is a few requests; every wait is
bounded."""

from __future__ import annotations

import json
import signal
import socket
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from serve_helpers import chat_body, running, start_server
from test_serve import comparable, dual_fields, robot_steps, solo_run

pytest.importorskip("fastapi")
SLOW, FAULT = "SLOWLY", "FAULTY"
FAULTS_ENV = {"FREQCACHE_TEST_SLOW": f"{SLOW}:2", "FREQCACHE_TEST_FAULT": FAULT}


@pytest.fixture(scope="module")
def server(tiny_model_dir, tmp_path_factory):
    log = tmp_path_factory.mktemp("faults") / "server.log"
    with running(Path(tiny_model_dir), log, "--queue-size", "2", "--timeout", "1", env=FAULTS_ENV) as process:
        yield process


@pytest.fixture(scope="module")
def solo(solo_model):
    return solo_model


def step_body(frames, session: str | None, word: str = "", robot: int = 0, step: int = 0) -> dict:
    messages, images = robot_steps(frames, robot, step + 1)[step]
    if word:
        messages = [{**messages[0], "content": [*messages[0]["content"], {"type": "text", "text": word}]}]
    return chat_body(messages, images, max_tokens=4, **({"user": session} if session else {}))


def steps_of(server, session: str) -> int:
    return server.request("GET", f"/v1/sessions/{session}").json()["steps"]


def wait_until(condition, seconds: float = 10) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, "timed out waiting"
        time.sleep(0.05)


def test_full_queue_is_503_and_a_late_step_does_not_run(server, frames):
    """Queue of 2: a slow step runs, a second waits, a third is 503 with Retry-After; the second,
    still waiting past the 1 s limit, is 504 and its session did not step."""
    a, b, c = (server.new_session() for _ in range(3))
    with ThreadPoolExecutor(2) as pool:
        slow = pool.submit(server.post_json, "/v1/chat/completions", step_body(frames, a, SLOW))
        time.sleep(0.4)
        waiting = pool.submit(server.post_json, "/v1/chat/completions", step_body(frames, b))
        time.sleep(0.4)
        full = server.post_json("/v1/chat/completions", step_body(frames, c))
        assert (full.status, full.error["code"]) == (503, "queue_full") and full.headers["retry-after"] == "1"
        late = waiting.result(30)
        assert (late.status, late.error["code"]) == (504, "timeout"), late.body
        assert slow.result(30).status == 200
    assert (steps_of(server, a), steps_of(server, b), steps_of(server, c)) == (1, 0, 0)
    assert server.post_json("/v1/chat/completions", step_body(frames, b)).json()["freqcache"]["step"] == 0


def test_second_step_of_a_held_session_is_409(server, frames):
    session = server.new_session()
    with ThreadPoolExecutor(1) as pool:
        slow = pool.submit(server.post_json, "/v1/chat/completions", step_body(frames, session, SLOW))
        wait_until(lambda: server.request("GET", f"/v1/sessions/{session}").json()["busy"])
        second = server.post_json("/v1/chat/completions", step_body(frames, session, step=1))
        assert (second.status, second.error["code"]) == (409, "session_busy")
        deleting = server.request("DELETE", f"/v1/sessions/{session}")
        assert (deleting.status, deleting.error["code"]) == (409, "session_busy")
        assert slow.result(30).status == 200
    assert steps_of(server, session) == 1


def test_client_gone_mid_step_the_step_still_happens(server, frames):
    """The client closes its socket while its step runs: the step finishes (the cache is never
    half-written) and the session's next record says so (its step index is 1)."""
    session = server.new_session()
    body = json.dumps(step_body(frames, session, SLOW)).encode()
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as raw:
        head = "POST /v1/chat/completions HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        raw.sendall(f"{head}Content-Length: {len(body)}\r\n\r\n".encode() + body)
        time.sleep(0.5)
    wait_until(lambda: steps_of(server, session) == 1)
    reply = server.post_json("/v1/chat/completions", step_body(frames, session, step=1)).json()
    assert reply["freqcache"]["step"] == 1 and reply["freqcache"]["record"]["step"] == 1


def test_model_fault_drops_that_session_alone(server, solo, frames):
    """A step that raises inside the model: 500 with one clear line; that session's cache is
    dropped (its next step recomputes in full and says so), another session is untouched (its
    steps equal its solo run)."""
    hit, other = server.new_session(), server.new_session()
    for session, robot in ((hit, 0), (other, 1)):
        assert server.post_json("/v1/chat/completions", step_body(frames, session, robot=robot)).status == 200
    failed = server.post_json("/v1/chat/completions", step_body(frames, hit, FAULT, step=1))
    assert (failed.status, failed.error["code"]) == (500, "model_error")
    assert "injected fault" in failed.error["message"] and "its next step recomputes in full" in failed.error["message"]
    after = server.post_json("/v1/chat/completions", step_body(frames, hit, step=1)).json()["freqcache"]
    assert after["after_eviction"] and after["record"]["full_recompute"] == "first step" and after["step"] == 1
    served = [server.post_json("/v1/chat/completions", step_body(frames, other, robot=1, step=t)) for t in (1, 2)]
    steps = robot_steps(frames, 1, 3)
    expected = solo_run(solo, "fault-other", steps, max_new_tokens=4)[1:]
    got = [(r.json()["choices"][0]["message"]["content"], comparable(r.json()["freqcache"]["record"])) for r in served]
    assert got == expected


def test_sigterm_finishes_the_step_in_flight(tiny_model_dir, tmp_path, frames):
    server = start_server(Path(tiny_model_dir), tmp_path / "log", env=FAULTS_ENV)
    try:
        session = server.new_session()
        with ThreadPoolExecutor(1) as pool:
            slow = pool.submit(server.post_json, "/v1/chat/completions", step_body(frames, session, SLOW))
            time.sleep(0.5)
            server.process.send_signal(signal.SIGTERM)
            assert slow.result(30).status == 200
        assert server.process.wait(30) == 0
    finally:
        server.stop()


def test_sigkill_then_restart(tiny_model_dir, tmp_path, frames):
    """After SIGKILL and a restart, an old session id is a clear 404; new sessions work."""
    first = start_server(Path(tiny_model_dir), tmp_path / "first.log")
    try:
        old = first.new_session()
        assert first.post_json("/v1/chat/completions", step_body(frames, old)).status == 200
    finally:
        assert first.stop(signal.SIGKILL) == -signal.SIGKILL
    with running(Path(tiny_model_dir), tmp_path / "second.log") as second:
        gone = second.post_json("/v1/chat/completions", step_body(frames, old))
        assert (gone.status, gone.error["code"]) == (404, "unknown_session")
        assert "restarted" in gone.error["message"]
        assert second.post_json("/v1/chat/completions", step_body(frames, second.new_session())).status == 200


BUDGET = 4 * 2**20


def test_memory_budget_evicts_least_recently_used(tiny_model_dir, tmp_path, frames):
    """Four sessions in a 4 MiB budget (a robot holds about 2.7 MB here, a chat session 0.9): after
    every step the sessions hold at most the budget; the least recently used is evicted first; an
    evicted chat session's next step recomputes in full and says so; an evicted robot
    (/eval_dual) is refused until it resets."""
    with running(Path(tiny_model_dir), tmp_path / "log", "--memory-budget", "4MiB", "--history", "2") as server:
        robot = server.new_session()
        assert server.post_form("/eval_dual", dual_fields(), {"X-Session-Id": robot}).status == 200
        chats = [server.new_session() for _ in range(3)]
        for step in range(2):
            for index, session in enumerate(chats):
                reply = server.post_json("/v1/chat/completions", step_body(frames, session, robot=index, step=step))
                assert reply.status == 200
                assert server.metrics()["freqcache_bytes_held"] <= BUDGET
        assert server.metrics()["freqcache_evictions_total"] >= 1
        refused = server.post_form(
            "/eval_dual", dual_fields(json=json.dumps({"reset": False})), {"X-Session-Id": robot}
        )
        assert (refused.status, refused.error["code"]) == (409, "session_evicted")
        assert server.post_form("/eval_dual", dual_fields(), {"X-Session-Id": robot}).status == 200
        evicted = [s for s in chats if server.request("GET", f"/v1/sessions/{s}").json()["evicted"]]
        assert evicted, "a chat session should have been evicted"
        again = server.post_json(
            "/v1/chat/completions", step_body(frames, evicted[0], robot=chats.index(evicted[0]), step=2)
        )
        report = again.json()["freqcache"]
        assert report["after_eviction"] and report["record"]["full_recompute"] == "first step" and report["step"] == 2
