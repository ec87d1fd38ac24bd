"""The routes: the ASGI app ``create_app`` builds around one loaded model.

Every route but ``/health`` asks for the bearer token when the server has one. Every request
body is bounded (413), every error is one JSON body (``errors.ApiError``), and everything a
request holds is checked (``chat``, ``internnav``) before its step is queued (``worker``).
"""

from __future__ import annotations

import contextlib
import hmac
import json
import sys
import traceback
from collections.abc import AsyncIterator
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, PlainTextResponse
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from freqcache_serve.chat import completion, read_chat
from freqcache_serve.errors import ApiError, bad_request
from freqcache_serve.internnav import read_dual
from freqcache_serve.metrics import Metrics
from freqcache_serve.sessions import DEFAULT_ROBOT, SessionTable
from freqcache_serve.settings import ServeSettings
from freqcache_serve.steps import chat_step, dual_step
from freqcache_serve.worker import Worker

SESSION_HEADER = "x-session-id"
MAX_FORM_PARTS = 8


class Server:
    """What the routes share: the settings, the model's worker, the sessions, the metrics."""

    def __init__(self, model: Any, processor: Any, settings: ServeSettings) -> None:
        self.settings = settings
        self.worker = Worker(model, processor, settings)
        self.table = SessionTable(settings.max_sessions, settings.memory_budget, settings.replica)
        self.metrics = Metrics()
        tokenizer = processor.tokenizer
        added = [token.content for token in tokenizer.added_tokens_decoder.values() if token.special]
        self.special_tokens = sorted(set(tokenizer.all_special_tokens) | set(added))

    def authorize(self, request: Request) -> None:
        """401 unless the request carries the bearer token (when the server has one)."""
        if self.settings.token is None:
            return
        given = request.headers.get("authorization", "")
        if not hmac.compare_digest(given.encode(), f"Bearer {self.settings.token}".encode()):
            raise ApiError(
                401,
                "unauthorized",
                "a valid 'Authorization: Bearer <token>' header is required",
                headers={"WWW-Authenticate": "Bearer"},
            )

    def gauges(self) -> dict[str, Any]:
        """What ``/metrics`` reports as gauges."""
        return {
            "sessions": len(self.table.sessions),
            "bytes_held": self.table.bytes_held,
            "memory_budget_bytes": self.settings.memory_budget,
            "queue_depth": self.worker.pending,
        }


def create_app(model: Any, processor: Any, settings: ServeSettings) -> FastAPI:
    """The server for ``model`` (loaded with any cache strategy, ``none`` included)."""
    server = Server(model, processor, settings)

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        yield
        server.worker.shutdown()  # after the in-flight requests finished (uvicorn waits for them)

    app = FastAPI(title="freqcache serve", docs_url=None, redoc_url=None, openapi_url=None, lifespan=lifespan)
    app.state.server = server
    app.add_middleware(Gate, server=server)
    app.add_exception_handler(ApiError, api_error)
    app.add_exception_handler(Exception, internal_error)
    add_info_routes(app, server)
    add_session_routes(app, server)
    add_step_routes(app, server)
    return app


def add_info_routes(app: FastAPI, server: Server) -> None:
    controller = server.worker.controller

    @app.get("/health")
    async def health() -> dict:
        return {
            "status": "ok",
            "model": server.settings.model_name,
            "cache_strategy": controller.strategy_name,
            "settings": controller.settings(),
            "max_logprobs": server.settings.max_logprobs,
            "replica": server.settings.replica,
            "sessions": len(server.table.sessions),
            "queue_depth": server.worker.pending,
        }

    @app.get("/metrics")
    async def metrics(request: Request) -> PlainTextResponse:
        server.authorize(request)
        counters = {"evictions_total": server.table.evictions}
        return PlainTextResponse(
            server.metrics.render(server.gauges(), counters), media_type="text/plain; version=0.0.4"
        )

    @app.get("/v1/models")
    async def models(request: Request) -> dict:
        server.authorize(request)
        return {
            "object": "list",
            "data": [{"id": server.settings.model_name, "object": "model", "owned_by": "freqcache"}],
        }


def add_session_routes(app: FastAPI, server: Server) -> None:
    table, worker = server.table, server.worker

    @app.post("/v1/sessions", status_code=201)
    async def create_session(request: Request) -> dict:
        server.authorize(request)
        return {"id": table.create().id, "object": "session"}

    @app.get("/v1/sessions/{session_id}")
    async def show_session(session_id: str, request: Request) -> dict:
        server.authorize(request)
        session = table.get(session_id)
        return {
            "id": session.id,
            "object": "session",
            "steps": session.steps,
            "bytes": session.nbytes,
            "evicted": session.evicted,
            "busy": session.busy,
        }

    @app.delete("/v1/sessions/{session_id}")
    async def delete_session(session_id: str, request: Request) -> dict:
        server.authorize(request)
        session = table.get(session_id)
        with table.hold(session):  # refused while one of its steps is in flight
            await worker.submit(lambda: worker.controller.close(session_id))
        table.remove(session)
        return {"id": session_id, "object": "session", "deleted": True}


def add_step_routes(app: FastAPI, server: Server) -> None:
    table, worker, settings = server.table, server.worker, server.settings

    @app.post("/v1/chat/completions")
    async def chat_completions(request: Request) -> JSONResponse:
        server.authorize(request)
        body = await read_json(request)
        chat = await run_in_threadpool(
            read_chat, body, request.headers.get(SESSION_HEADER), settings, server.special_tokens
        )
        session = table.get(chat.session) if chat.session is not None else None
        with table.hold(session) if session is not None else contextlib.nullcontext():
            result = await worker.submit(lambda: chat_step(worker, table, session, chat))
        server.metrics.step("chat", result.record, result.latency_ms["generate"] / 1000)
        return JSONResponse(completion(result, settings))

    @app.post("/eval_dual")
    async def eval_dual(request: Request) -> JSONResponse:
        server.authorize(request)
        dual = await run_in_threadpool(read_dual, await read_form(request), settings)
        header = request.headers.get(SESSION_HEADER)
        if dual.session is not None and header is not None and dual.session != header:
            raise bad_request(
                "invalid_field", "json.session and the X-Session-Id header name different sessions", "json.session"
            )
        session = table.get(dual.session or header or DEFAULT_ROBOT)
        with table.hold(session):
            keys, results = await worker.submit(lambda: dual_step(worker, table, session, dual))
        for result in results:
            server.metrics.step("eval_dual", result.record, result.latency_ms["generate"] / 1000)
        return JSONResponse({**keys, "answer": results[-1].text, "freqcache": [r.report() for r in results]})


async def read_json(request: Request) -> Any:
    """The request's JSON body (415 unless declared JSON, 400 unless it parses)."""
    if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
        raise ApiError(415, "unsupported_media_type", "the body must be JSON (Content-Type: application/json)")
    try:
        return json.loads(await request.body())
    except (ValueError, RecursionError):
        raise bad_request("invalid_json", "the body is not valid JSON") from None


async def read_form(request: Request) -> dict[str, bytes | str]:
    """A multipart form as field name to bytes (a file) or str; a field given twice is refused."""
    if request.headers.get("content-type", "").split(";")[0].strip() != "multipart/form-data":
        raise ApiError(415, "unsupported_media_type", "/eval_dual takes multipart/form-data (image, depth, json)")
    try:
        form = await request.form(max_files=MAX_FORM_PARTS, max_fields=MAX_FORM_PARTS)
    except ApiError:
        raise
    except Exception as error:  # python-multipart's and Starlette's words for a broken form
        raise bad_request("invalid_form", f"the multipart body does not parse ({error})") from None
    fields: dict[str, bytes | str] = {}
    try:
        for name, value in form.multi_items():
            if name in fields:
                raise bad_request("invalid_form", f"the field {name[:64]!r} is given twice", name[:64])
            fields[name] = await value.read() if isinstance(value, UploadFile) else value
    finally:
        await form.close()  # the spooled files behind large parts
    return fields


async def api_error(_: Request, error: Exception) -> JSONResponse:
    """An ApiError as its status, headers and OpenAI-shaped body."""
    assert isinstance(error, ApiError)
    return JSONResponse(error.body(), status_code=error.status, headers=error.headers)


async def internal_error(_: Request, error: Exception) -> JSONResponse:
    """A bug, not bad input: the traceback to the server's log, one line to the client."""
    traceback.print_exception(error, file=sys.stderr)
    body = {
        "error": {
            "message": f"internal error: {type(error).__name__}",
            "type": "server_error",
            "code": "internal_error",
            "param": None,
        }
    }
    return JSONResponse(body, status_code=500)


class BodyTooLarge(ApiError):
    """413: raised while the body arrives, as soon as it passes the limit."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, "body_too_large", f"the request body is above the server's {limit} bytes")


class Gate:
    """ASGI middleware: every request's status counted by route; bodies above the limit refused,
    by their Content-Length before they are read, else as they arrive."""

    def __init__(self, app: Any, server: Server) -> None:
        self.app, self.server, self.limit = app, server, server.settings.max_body_bytes

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        route, status = route_of(scope["path"]), [500]

        async def counted_send(message: dict) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            declared = dict(scope["headers"]).get(b"content-length")
            if declared is not None and (not declared.isdigit() or int(declared) > self.limit):
                error = (
                    BodyTooLarge(self.limit)
                    if declared.isdigit()
                    else bad_request("invalid_header", "bad Content-Length")
                )
                await (await api_error(None, error))(scope, receive, counted_send)  # type: ignore[arg-type]
                return None
            await self.app(scope, self.limited(receive), counted_send)
        finally:
            self.server.metrics.request(route, status[0])

    def limited(self, receive: Any) -> Any:
        received = [0]

        async def receive_limited() -> dict:
            message = await receive()
            received[0] += len(message.get("body", b""))
            if received[0] > self.limit:
                raise BodyTooLarge(self.limit)
            return message

        return receive_limited


ROUTES = {"/health", "/metrics", "/v1/models", "/v1/sessions", "/v1/chat/completions", "/eval_dual"}


def route_of(path: str) -> str:
    """The route a path is counted under (a session's own path as one)."""
    if path.startswith("/v1/sessions/"):
        return "/v1/sessions/{id}"
    return path if path in ROUTES else "other"
