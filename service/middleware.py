"""Request-body size limits as an ASGI middleware, answering in problem+json.

A declared ``Content-Length`` over the route's limit is refused before the body is read. A streamed (chunked) body is
counted as it arrives, and the read that crosses the limit raises :class:`BodyTooLarge` (a 413 ``HTTPException``, the
one kind FastAPI's body parser lets through untouched) which :mod:`service.errors` renders. The upload route counts
too, as it writes, so this is a second line.
"""

from __future__ import annotations

from collections.abc import Callable

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import problem_response


class BodyTooLarge(HTTPException):
    def __init__(self, limit: int, what: str) -> None:
        super().__init__(413, f"{what} is over the limit of {limit} bytes")


class BodyLimitMiddleware:
    """``limit_for(method, path) -> (limit bytes, what)`` picks each request's limit."""

    def __init__(self, app: ASGIApp, limit_for: Callable[[str, str], tuple[int, str]]) -> None:
        self.app = app
        self.limit_for = limit_for

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit, what = self.limit_for(scope.get("method", "GET"), scope.get("path", ""))
        declared = None
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = -1
                break
        if declared is not None and (declared < 0 or declared > limit):
            bad = declared < 0
            detail = "Content-Length is not a non-negative integer" if bad else \
                f"{what} of {declared} bytes is over the limit of {limit} bytes"
            status, code = (400, "bad-input") if bad else (413, "payload-too-large")
            response = problem_response(status, code, detail, scope.get("path"), headers={"Connection": "close"})
            await response(scope, receive, send)
            return
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit, what)
            return message

        await self.app(scope, limited_receive, send)

