"""Two ``freqcache serve`` replicas behind nginx (the recipe of docs/serve.md, "Several servers"):
sessions are created on either, and every later step of a session reaches the replica that holds
it, so each robot's answers and records equal its solo in-process run. Skipped where nginx is not
installed (CI installs it)."""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest
from serve_helpers import HOST, ServerProcess, running
from test_serve import robot_steps, served_run, solo_run

from freqcache_serve.balancer import nginx_config

pytestmark = [
    pytest.mark.skipif(shutil.which("nginx") is None, reason="needs nginx (Debian: nginx-light)"),
    pytest.mark.skipif(pytest.importorskip("fastapi") is None, reason="needs the serve extra"),
]


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind((HOST, 0))
        return probe.getsockname()[1]


def test_sessions_stay_on_their_replica(tiny_model_dir, tmp_path, frames, solo_model):
    with (
        running(Path(tiny_model_dir), tmp_path / "a.log", "--replica", "a") as a,
        running(Path(tiny_model_dir), tmp_path / "b.log", "--replica", "b") as b,
    ):
        port = free_port()
        config = nginx_config(
            f"{HOST}:{port}", {"a": f"{HOST}:{a.port}", "b": f"{HOST}:{b.port}"}, pid_dir=str(tmp_path)
        )
        (tmp_path / "nginx.conf").write_text(config)
        with open(tmp_path / "nginx.log", "w") as log:
            nginx = subprocess.Popen(
                ["nginx", "-c", str(tmp_path / "nginx.conf"), "-p", str(tmp_path)], stdout=log, stderr=subprocess.STDOUT
            )
        try:
            balancer = ServerProcess(nginx, port, tmp_path / "nginx.log")
            deadline = time.monotonic() + 30
            while True:
                try:
                    if balancer.request("GET", "/health", timeout=5).status == 200:
                        break
                except OSError:
                    assert time.monotonic() < deadline, (tmp_path / "nginx.log").read_text()
                    time.sleep(0.2)
            sessions = [balancer.new_session() for _ in range(4)]
            assert {s.split(".")[0] for s in sessions} == {"a", "b"}  # round robin created them on both
            for robot, session in enumerate(sessions):
                steps = robot_steps(frames, robot, 3)
                served = served_run(balancer, session, steps, headers={"X-Session-Id": session})
                assert served == solo_run(solo_model, f"replica-{robot}", steps)
                assert all(record["n_reused"] > 0 for _, record in served[1:])
            other = b if sessions[0].startswith("a.") else a
            assert other.request("GET", f"/v1/sessions/{sessions[0]}").status == 404  # it lives on one replica
        finally:
            nginx.terminate()
            nginx.wait(30)
