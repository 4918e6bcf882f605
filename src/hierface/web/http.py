"""Responses, security headers, bounded JSON bodies and errors shared by every hierface web app."""

from __future__ import annotations

import asyncio
import json

from starlette.exceptions import HTTPException
from starlette.requests import ClientDisconnect, Request
from starlette.responses import JSONResponse, Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

#: seconds a client may take to send a request body
BODY_TIMEOUT_S = 10.0

DEFAULT_CSP = "default-src 'self'; media-src 'self'; object-src 'none'; frame-ancestors 'none'"


class RequestError(Exception):
    """A refused request: HTTP status and a message for the client (sent as ``{"error": message}``).

    ``close`` asks for the connection to be closed after the answer (the request's body was not read).
    """

    def __init__(self, status: int, message: str, *, close: bool = False) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.close = close


def error_response(status: int, message: str, *, close: bool = False) -> JSONResponse:
    """``{"error": message}`` with ``status``; ``close`` adds ``Connection: close``."""
    headers = {"Connection": "close"} if close else None
    return JSONResponse({"error": message}, status_code=status, headers=headers)


class SecurityHeaders:
    """ASGI middleware: security headers and ``Cache-Control: no-store`` on every HTTP response
    that does not set them itself.

    Parameters
    ----------
    app : the wrapped ASGI app
    csp : the Content-Security-Policy
    """

    def __init__(self, app: ASGIApp, *, csp: str = DEFAULT_CSP) -> None:
        self.app = app
        self.headers = [(b"x-content-type-options", b"nosniff"), (b"x-frame-options", b"DENY"),
                        (b"referrer-policy", b"no-referrer"), (b"content-security-policy", csp.encode()),
                        (b"cache-control", b"no-store")]

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                have = {k.lower() for k, _ in message.get("headers", [])}
                message["headers"] = list(message.get("headers", [])) + [
                    (k, v) for k, v in self.headers if k not in have]
            await send(message)

        await self.app(scope, receive, send_with_headers)


async def request_error_handler(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestError)
    return error_response(exc.status, exc.message, close=exc.close)


async def http_error_handler(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, HTTPException)
    messages = {404: "not found", 405: "method not allowed"}
    return error_response(exc.status_code, messages.get(exc.status_code, str(exc.detail)))


#: exception handlers for ``Starlette(exception_handlers=...)``: JSON errors everywhere
EXCEPTION_HANDLERS = {RequestError: request_error_handler, HTTPException: http_error_handler}


async def read_body(request: Request, *, max_bytes: int, timeout: float = BODY_TIMEOUT_S,
                    require_length: bool = True) -> bytes:
    """The request body, at most ``max_bytes``, sent within ``timeout`` seconds.

    Raises :class:`RequestError`: 411 without ``Content-Length`` (or with a chunked body, when
    ``require_length``), 400 for a bad length, 413 when too large, 408 when too slow.
    """
    if request.headers.get("transfer-encoding") and require_length:
        raise RequestError(411, "send a Content-Length, not a chunked body", close=True)
    length = request.headers.get("content-length")
    if length is None and require_length:
        raise RequestError(411, "Content-Length required", close=True)
    if length is not None:
        try:
            n = int(length)
        except ValueError:
            raise RequestError(400, "bad Content-Length", close=True) from None
        if n < 0:
            raise RequestError(400, "bad Content-Length", close=True)
        if n > max_bytes:
            raise RequestError(413, f"request body too large (at most {max_bytes} bytes)", close=True)

    async def collect() -> bytes:
        parts, total = [], 0
        async for chunk in request.stream():
            total += len(chunk)
            if total > max_bytes:
                raise RequestError(413, f"request body too large (at most {max_bytes} bytes)", close=True)
            parts.append(chunk)
        return b"".join(parts)

    try:
        return await asyncio.wait_for(collect(), timeout)
    except asyncio.TimeoutError:
        raise RequestError(408, f"the request body did not arrive within {timeout:.0f} s", close=True) from None
    except ClientDisconnect:
        raise RequestError(400, "the client went away", close=True) from None


async def read_json(request: Request, *, max_bytes: int) -> dict:
    """A JSON-object body (``Content-Type: application/json``, at most ``max_bytes``); ``{}`` if empty."""
    raw = await read_body(request, max_bytes=max_bytes)
    ctype = (request.headers.get("content-type") or "").split(";")[0].strip().lower()
    if ctype != "application/json":
        raise RequestError(415, "send JSON (Content-Type: application/json)")
    if not raw.strip():
        return {}
    try:
        obj = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise RequestError(400, "the body is not valid JSON") from None
    if not isinstance(obj, dict):
        raise RequestError(400, "the body must be a JSON object")
    return obj
