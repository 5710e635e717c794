"""Input limits as ASGI middlewares, answering in problem+json.

:class:`RequestGuardMiddleware` (outermost) gives every request an id (``X-Request-ID``: the client's when it is a
sane token, else a new one; echoed in the response and in every problem body, and written in the log lines about the
request), answers a request target over ``max_url_bytes`` with 414 and header fields over ``max_header_bytes`` with
431, and, on a server without API keys, refuses everyone when :class:`service.security.BindGuard` found it listening
beyond loopback (503).

:class:`BodyLimitMiddleware`: a declared ``Content-Length`` over the route's limit is refused before the body is
read. A streamed (chunked) body is counted as it arrives, and the read that crosses the limit raises
:class:`BodyTooLarge` (a 413 ``HTTPException``, the one kind FastAPI's body parser lets through untouched) which
:mod:`service.errors` renders. The upload route counts too, as it writes, so this is a second line. A body that sends
nothing for ``idle_timeout`` seconds raises :class:`BodyIdle` (408) at the read that waited, so whatever was reading
(the upload's writer) cleans up. A JSON body (``application/json`` or ``+json``) is read whole (it is small: the
route's limit) and scanned before anything parses it: nesting deeper than ``max_json_depth`` and the non-JSON
numbers ``NaN`` / ``Infinity`` are 422s, so that no parser meets a recursion limit and no non-finite number reaches
the database.
"""

from __future__ import annotations

import re
import secrets
from collections.abc import Callable
from typing import Any

import anyio
from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import RETRY_AFTER_SECONDS, problem_response

_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:\-]{1,64}$")
_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.S)
_NON_FINITE = re.compile(rb"(?<![A-Za-z0-9_])-?(?:NaN|Infinity)(?![A-Za-z0-9_])")
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")


def _steps() -> Any:
    import numpy as np

    step = np.zeros(256, dtype=np.int64)
    step[list(b"[{")] = 1
    step[list(b"]}")] = -1
    return step


_STEP = _steps()


def json_body_problem(body: bytes, max_depth: int) -> str | None:
    """Why ``body`` (JSON text) must be refused before it is parsed, or None: nesting deeper than ``max_depth``, or a
    ``NaN`` / ``Infinity`` number. Strings are blanked first (brackets in them do not count); the depth is the
    running sum of +1 per opening and -1 per closing bracket (linear passes in C, no recursion)."""
    import numpy as np

    stripped = _JSON_STRING.sub(b'""', body)
    if _NON_FINITE.search(stripped):
        return "JSON numbers must be finite: NaN and Infinity are not JSON"
    brackets = stripped.translate(None, _NOT_BRACKETS)
    if not brackets:
        return None
    depth = int(np.cumsum(_STEP[np.frombuffer(brackets, dtype=np.uint8)], dtype=np.int64).max())
    if depth > max_depth:
        return f"the JSON body nests {depth} levels deep, over the limit of {max_depth} (CALIBBEV_MAX_JSON_DEPTH)"
    return None


class BodyTooLarge(HTTPException):
    def __init__(self, limit: int, what: str) -> None:
        super().__init__(413, f"{what} is over the limit of {limit} bytes")


class BodyIdle(HTTPException):
    def __init__(self, seconds: float) -> None:
        super().__init__(408, f"the request body stalled: nothing arrived for {seconds:g} s "
                              "(CALIBBEV_UPLOAD_IDLE_TIMEOUT_SECONDS); what was received has been discarded",
                         headers={"Connection": "close"})


def _header(scope: Scope, name: bytes) -> bytes | None:
    for k, v in scope.get("headers", ()):
        if k == name:
            return v
    return None


class RequestGuardMiddleware:
    """Request ids, URL and header-size limits, and the bind guard (see the module doc)."""

    def __init__(self, app: ASGIApp, max_url_bytes: int, max_header_bytes: int, bind_guard: Any = None) -> None:
        self.app = app
        self.max_url = max_url_bytes
        self.max_header = max_header_bytes
        self.guard = bind_guard

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = (_header(scope, b"x-request-id") or b"").decode("latin-1")
        rid = given if _REQUEST_ID.match(given) else "req_" + secrets.token_hex(8)
        scope.setdefault("state", {})["request_id"] = rid
        rid_header = (b"x-request-id", rid.encode())

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), rid_header]
            await send(message)

        path = scope.get("path", "")
        target = len(scope.get("raw_path") or path.encode()) + len(scope.get("query_string", b""))
        problem = None
        if target > self.max_url:
            problem = (414, "uri-too-long", f"the request target is {target} bytes, over the limit of {self.max_url} "
                       "(CALIBBEV_MAX_URL_BYTES)", {"Connection": "close"})
        else:
            head = sum(len(k) + len(v) + 4 for k, v in scope.get("headers", ()))
            if head > self.max_header:
                problem = (431, "header-too-large", f"the request's header fields are {head} bytes, over the limit "
                           f"of {self.max_header} (CALIBBEV_MAX_HEADER_BYTES)", {"Connection": "close"})
            elif self.guard is not None and path not in ("/healthz", "/readyz"):
                refusal = self.guard.check(final=True)
                if refusal is not None:
                    problem = (503, "service-unavailable", refusal, {"Retry-After": str(RETRY_AFTER_SECONDS)})
        if problem is not None:
            status, code, detail, headers = problem
            await problem_response(status, code, detail, path, headers=headers, request_id=rid)(
                scope, receive, send_with_id)
            return
        await self.app(scope, receive, send_with_id)


class BodyLimitMiddleware:
    """``limit_for(method, path) -> (limit bytes, what, scan JSON)`` picks each request's limit, and whether a JSON
    body is scanned (not the raw uploads); ``idle_timeout`` (seconds) bounds the wait for each part of the body; JSON
    bodies deeper than ``max_json_depth`` are refused."""

    def __init__(self, app: ASGIApp, limit_for: Callable[[str, str], tuple[int, str, bool]],
                 idle_timeout: float = 60.0,
                 max_json_depth: int = 32) -> None:
        self.app = app
        self.limit_for = limit_for
        self.idle_timeout = idle_timeout
        self.max_json_depth = max_json_depth

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit, what, scan_json = self.limit_for(scope.get("method", "GET"), scope.get("path", ""))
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
        idle = self.idle_timeout
        body_done = False

        async def limited_receive() -> Message:
            nonlocal received, body_done
            if body_done:  # after the body, a receive waits for a disconnect: no idle timeout on that
                return await receive()
            try:
                with anyio.fail_after(idle):
                    message = await receive()
            except TimeoutError:
                raise BodyIdle(idle) from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit, what)
                body_done = not message.get("more_body", False)
            else:
                body_done = True
            return message

        ctype = (_header(scope, b"content-type") or b"").split(b";")[0].strip().lower()
        if scan_json and (ctype == b"application/json" or ctype.endswith(b"+json")):
            await self._json(scope, limited_receive, send)
            return
        await self.app(scope, limited_receive, send)

    async def _json(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Read the (bounded) JSON body whole, scan it, and hand the app a replay of it."""
        chunks: list[bytes] = []
        try:
            while True:
                message = await receive()
                if message["type"] != "http.request":
                    await self.app(scope, _replay([message]), send)  # a disconnect: let the app see it
                    return
                chunks.append(message.get("body", b""))
                if not message.get("more_body", False):
                    break
        except HTTPException as exc:
            await problem_response(exc.status_code, "request-timeout" if exc.status_code == 408 else
                                   "payload-too-large", str(exc.detail), scope.get("path"),
                                   headers={"Connection": "close"})(scope, receive, send)
            return
        body = b"".join(chunks)
        if len(body) > 256 * 1024:  # a big body's scan (~70 ms per MiB) is not the event loop's to wait for
            why = await anyio.to_thread.run_sync(json_body_problem, body, self.max_json_depth)
        else:
            why = json_body_problem(body, self.max_json_depth)
        if why is not None:
            await problem_response(422, "bad-input", why, scope.get("path"),
                                   request_id=scope.get("state", {}).get("request_id"))(scope, receive, send)
            return
        await self.app(scope, _replay([{"type": "http.request", "body": body, "more_body": False}], receive), send)


def _replay(messages: list[Message], then: Receive | None = None) -> Receive:
    """A receive callable that gives ``messages`` first, then defers to ``then`` (a disconnect wait)."""
    queue = list(messages)

    async def receive() -> Message:
        if queue:
            return queue.pop(0)
        if then is not None:
            return await then()
        return {"type": "http.disconnect"}

    return receive

