"""A real ``freqcache serve`` process on loopback for the server's tests, and a small HTTP client
that only ever talks to 127.0.0.1. Every wait is bounded; a server is stopped (SIGTERM, then
SIGKILL) when its block ends."""

from __future__ import annotations

import contextlib
import http.client
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from PIL import Image

from freqcache_hf.prompts import openai_messages

HOST = "127.0.0.1"
START_TIMEOUT_S = 120
LISTENING = re.compile(r"listening on http://127\.0\.0\.1:(\d+)")
LAUNCHER = Path(__file__).with_name("serve_launcher.py")
FILE_TYPE = "Content-Type: application/octet-stream"


@dataclass
class Response:
    status: int
    headers: dict[str, str]
    body: bytes

    def json(self) -> dict:
        return json.loads(self.body)

    @property
    def error(self) -> dict:
        return self.json()["error"]


@dataclass
class ServerProcess:
    process: subprocess.Popen
    port: int
    log: Path

    def request(
        self, method: str, path: str, body: bytes | None = None, headers: dict | None = None, timeout: float = 60
    ) -> Response:
        connection = http.client.HTTPConnection(HOST, self.port, timeout=timeout)
        try:
            connection.request(method, path, body=body, headers=headers or {})
            reply = connection.getresponse()
            return Response(reply.status, {k.lower(): v for k, v in reply.getheaders()}, reply.read())
        finally:
            connection.close()

    def post_json(self, path: str, body: object, headers: dict | None = None, timeout: float = 60) -> Response:
        data = body if isinstance(body, bytes) else json.dumps(body).encode()
        return self.request("POST", path, data, {"Content-Type": "application/json", **(headers or {})}, timeout)

    def post_form(self, path: str, fields: dict, headers: dict | None = None, timeout: float = 60) -> Response:
        data, content_type = multipart(fields)
        return self.request("POST", path, data, {"Content-Type": content_type, **(headers or {})}, timeout)

    def new_session(self, headers: dict | None = None) -> str:
        reply = self.request("POST", "/v1/sessions", b"", headers)
        assert reply.status == 201, reply.body
        return reply.json()["id"]

    def metrics(self, headers: dict | None = None) -> dict[str, float]:
        text = self.request("GET", "/metrics", headers=headers).body.decode()
        pairs = [line.rsplit(" ", 1) for line in text.splitlines() if line[:1] != "#"]
        return {name: float(value) for name, value in pairs}

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.port}"

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 60) -> int:
        if self.process.poll() is None:
            self.process.send_signal(sig)
        try:
            return self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait(10)


def start_server(model_dir: Path, log: Path, *args: str, env: dict | None = None) -> ServerProcess:
    """``freqcache serve MODEL --port 0 ARGS`` (through ``serve_launcher.py``, which may inject a
    fault), once it says where it listens."""
    command = [sys.executable, str(LAUNCHER), "serve", str(model_dir), "--host", HOST, "--port", "0", *args]
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", **(env or {})}
    with open(log, "w") as handle:
        process = subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT, env=environment)
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        match = LISTENING.search(log.read_text())
        if match:
            return ServerProcess(process, int(match[1]), log)
        if process.poll() is not None:
            raise AssertionError(f"the server exited with {process.returncode}:\n{log.read_text()[-3000:]}")
        time.sleep(0.1)
    process.kill()
    raise AssertionError(f"the server did not start in {START_TIMEOUT_S} s:\n{log.read_text()[-3000:]}")


@contextlib.contextmanager
def running(model_dir: Path, log: Path, *args: str, env: dict | None = None) -> Iterator[ServerProcess]:
    server = start_server(model_dir, log, *args, env=env)
    try:
        yield server
    finally:
        server.stop()


def multipart(fields: dict) -> tuple[bytes, str]:
    """A multipart/form-data body: a bytes value is a file, a str a plain field."""
    boundary = uuid.uuid4().hex
    parts = []
    for name, value in fields.items():
        if isinstance(value, bytes):
            head = f'Content-Disposition: form-data; name="{name}"; filename="{name}"\r\n' + FILE_TYPE
            parts.append(f"--{boundary}\r\n{head}\r\n\r\n".encode() + value + b"\r\n")
        else:
            parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode())
    return b"".join(parts) + f"--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


def png_bytes(image: Image.Image) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()


def chat_body(messages: list[dict], images: list[Image.Image], **fields: object) -> dict:
    """A chat request for the template ``messages`` (``{"type": "image"}`` slots filled in order)."""
    return {"messages": openai_messages(messages, images), "temperature": 0, **fields}
