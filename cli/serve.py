"""The work behind ``freqcache serve``: check the settings, bind the address, load the model
once, then hand both to uvicorn (``freqcache_serve``: the routes, the sessions, the model's
thread). Every check that needs no model runs first; the address is taken before the model loads,
so a busy port is one line, not a minute of loading."""

from __future__ import annotations

import importlib.util
import re
import signal
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from freqcache_cli import runner
from freqcache_cli.checks import RunError, check_checkpoint, parse_arms, parse_device

EXTRA = ("fastapi", "uvicorn", "multipart")  # python-multipart's module: /eval_dual's forms
UNITS = {"": 1, "B": 1, "KB": 10**3, "MB": 10**6, "GB": 10**9, "KIB": 2**10, "MIB": 2**20, "GIB": 2**30}


@dataclass(frozen=True)
class ServedModel:
    """The checkpoint to serve and how it is loaded (``settings``: ``--set``'s, unparsed)."""

    path: Path | None
    strategy: str = "freqcache"
    settings: dict[str, Any] = field(default_factory=dict)
    dtype: str = "float32"
    device: str = "auto"


def check_extra() -> None:
    """The serve extra's packages are installed, or one line says how to install them."""
    missing = [name for name in EXTRA if importlib.util.find_spec(name) is None]
    if missing:
        raise RunError(f"freqcache serve needs the serve extra ({', '.join(missing)} missing): "
                       "pip install 'freqcache-hf[serve]'")  # fmt: skip


def parse_bytes(value: str, option: str) -> int:
    """``8GiB``, ``512MB``, ``1000000``: a size in bytes."""
    match = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([A-Za-z]*)\s*", value)
    unit = match[2].upper() if match else None
    if match is None or unit not in UNITS:
        raise RunError(f"{option} expects a size such as 8GiB, 512MB or 1000000, got {value!r}")
    return int(float(match[1]) * UNITS[unit])


def bind(host: str, port: int) -> socket.socket:
    """A listening socket on ``host:port`` (port 0: any free one)."""
    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
        sock = socket.socket(family, kind, proto)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
        sock.listen(2048)
    except OSError as error:
        raise RunError(f"cannot listen on {host}:{port}: {error.strerror or error}") from None
    return sock


def serve(settings: Any, served: ServedModel, log: Callable[[str], None]) -> None:
    """Serve ``served`` with ``settings`` (a ``freqcache_serve.settings.ServeSettings``) until
    SIGINT or SIGTERM: in-flight requests finish first."""
    check_extra()
    if served.dtype not in runner.DTYPES:
        raise RunError(f"unknown dtype {served.dtype!r}; choose one of: {', '.join(runner.DTYPES)}")
    arm = parse_arms([served.strategy], served.settings)[served.strategy]
    device = parse_device(served.device)
    if served.path is not None:
        check_checkpoint(served.path)
    sock = bind(settings.host, settings.port)
    path = runner.checkpoint_path(served.path, log)
    model, processor = runner.load_checkpoint(path, arm.settings, served.dtype, device, stock_controller=True)
    import uvicorn

    from freqcache_serve.app import create_app

    config = uvicorn.Config(create_app(model, processor, settings), log_level="warning", access_log=False)
    host, port = sock.getsockname()[:2]
    host = f"[{host}]" if ":" in host else host
    if settings.insecure:
        log(f"note: listening on {host} without a token (--insecure-no-auth): anyone who reaches it can use it")
    print(f"freqcache serve: listening on http://{host}:{port} (strategy {arm.strategy}, model {path})", flush=True)
    # uvicorn finishes the requests in flight on SIGTERM, then raises the signal again under the handler
    # it found: a no-op here, so a server stopped that way exits 0 (SIGINT stays Ctrl-C: exit 130).
    signal.signal(signal.SIGTERM, lambda *_: None)
    uvicorn.Server(config).run(sockets=[sock])
