"""The server's one error type: an HTTP status, a stable code and one clear line, sent as
OpenAI's error body (``{"error": {"message", "type", "code", "param"}}``)."""

from __future__ import annotations

from dataclasses import dataclass, field

TYPES = {
    400: "invalid_request_error",
    401: "authentication_error",
    404: "not_found_error",
    409: "conflict_error",
    413: "invalid_request_error",
    415: "invalid_request_error",
    503: "overloaded_error",
    504: "timeout_error",
}


@dataclass
class ApiError(Exception):
    """A request the server refuses or could not complete; ``param`` names the field at fault."""

    status: int
    code: str
    message: str
    param: str | None = None
    headers: dict[str, str] = field(default_factory=dict)

    def __str__(self) -> str:
        return self.message

    def body(self) -> dict:
        kind = TYPES.get(self.status, "server_error")
        return {"error": {"message": self.message, "type": kind, "code": self.code, "param": self.param}}


def bad_request(code: str, message: str, param: str | None = None) -> ApiError:
    """A 400: the request itself is wrong."""
    return ApiError(400, code, message, param)
