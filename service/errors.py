"""The ONE place where errors become HTTP responses: RFC 9457 ``application/problem+json``.

* :class:`calibbev.errors.CalibBEVError` and its subclasses (the library's hierarchy, plus the service's own below)
  answer with the class's ``code`` and message, and the HTTP status :data:`STATUSES` gives the class (read through
  :func:`status_of`, which walks the class's MRO: a subclass without an entry gets its nearest ancestor's status).
  The library knows only codes; HTTP statuses live here and nowhere else.
* FastAPI's :class:`RequestValidationError` answers 422 with an ``errors`` list (one entry per bad field).
* Starlette's :class:`HTTPException` (unknown route, wrong method...) keeps its status.
* Anything else is a 500 whose detail hides the internals (the traceback goes to the log).

A problem has ``type`` (a URI naming the problem kind, ``https://calibbev.dev/problems/<code>``), ``title``,
``status``, ``detail``, ``instance`` (the request path), and the extension members ``code`` (the stable slug) and,
where there is one, ``errors`` / ``context``.
"""

from __future__ import annotations

import errno
import logging
import re
import sys
import tempfile
from http import HTTPStatus
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy import exc as sqlalchemy_exc
from sqlalchemy.exc import SQLAlchemyError
from starlette.exceptions import HTTPException as StarletteHTTPException

from calibbev.errors import (
    BadInputError,
    CalibBEVError,
    CancelledError,
    ConfigMismatchError,
    ConflictError,
    InsufficientDataError,
    LimitExceededError,
    NotFoundError,
    UnsupportedFormatError,
)

log = logging.getLogger("calibbev.service")

PROBLEM_JSON = "application/problem+json"
PROBLEM_BASE = "https://calibbev.dev/problems/"

TITLES: dict[str, str] = {
    "bad-input": "Bad input",
    "bad-shape": "Array of the wrong shape",
    "invalid-rig": "Invalid rig",
    "corrupt-file": "Corrupt or truncated file",
    "message-decode-error": "Undecodable message in a log",
    "unsupported-format": "Unsupported format",
    "unsupported-media-type": "Unsupported media type",
    "limit-exceeded": "Limit exceeded",
    "payload-too-large": "Payload too large",
    "insufficient-data": "Insufficient data",
    "not-found": "Not found",
    "config-mismatch": "Configuration mismatch",
    "conflict": "Conflict",
    "cancelled": "Cancelled",
    "validation-error": "Request validation failed",
    "idempotency-key-reused": "Idempotency key reused with a different request",
    "unauthorized": "Authentication required",
    "forbidden": "Insufficient scope",
    "service-unavailable": "Service unavailable",
    "internal-error": "Internal server error",
    "worker-lost": "Worker lost",
    "timeout": "Job timed out",
    "engine-unavailable": "Calibration engine unavailable",
    "database-unavailable": "Database unavailable",
    "storage-unavailable": "Storage unavailable",
    "insufficient-storage": "Insufficient storage",
    "request-timeout": "Request body timed out",
    "uri-too-long": "URI too long",
    "header-too-large": "Request header fields too large",
    "method-not-allowed": "Method not allowed",
    "http-error": "Malformed request",
}


# ----------------------------------------------------------------------------------------------------------------------
# The service's own error classes (same hierarchy, so one handler serves them all)
# ----------------------------------------------------------------------------------------------------------------------


class UnauthorizedError(CalibBEVError):
    """No API key, or one that is not configured."""

    code = "unauthorized"


class ForbiddenError(CalibBEVError):
    """A valid API key without the scope the operation needs."""

    code = "forbidden"


class UnsupportedMediaTypeError(UnsupportedFormatError):
    """A request body with a Content-Type the endpoint does not take."""

    code = "unsupported-media-type"


class PayloadTooLargeError(LimitExceededError):
    """A request body over the configured size limit."""

    code = "payload-too-large"


class IdempotencyKeyReusedError(BadInputError):
    """An ``Idempotency-Key`` replayed with a different request body (RFC draft: 422)."""

    code = "idempotency-key-reused"


class ServiceUnavailableError(CalibBEVError):
    """A dependency (database, broker, worker) is not available."""

    code = "service-unavailable"


class DatabaseUnavailableError(ServiceUnavailableError):
    """The database cannot be reached, is read-only, or its file is gone (503 with ``Retry-After``)."""

    code = "database-unavailable"


class StorageUnavailableError(ServiceUnavailableError):
    """The data directory cannot be written (a read-only file system, an I/O error)."""

    code = "storage-unavailable"


class InsufficientStorageError(CalibBEVError):
    """The disk (or the database) is full, or a write would take the data directory below its free-space floor."""

    code = "insufficient-storage"


class RequestTimeoutError(BadInputError):
    """The client stopped sending the request body for longer than the idle timeout."""

    code = "request-timeout"


class UriTooLongError(BadInputError):
    """The request target (path and query) is over the limit."""

    code = "uri-too-long"


class HeaderTooLargeError(BadInputError):
    """The request's header fields are over the limit."""

    code = "header-too-large"


# ----------------------------------------------------------------------------------------------------------------------
# HTTP statuses
# ----------------------------------------------------------------------------------------------------------------------

#: The HTTP status of each error class. A class without an entry answers with its nearest ancestor's (so
#: ``ShapeError``, ``CorruptFileError``, ``PayloadTooLargeError``... inherit from ``BadInputError``,
#: ``LimitExceededError``...); ``CalibBEVError`` itself, the root, is 500.
STATUSES: dict[type[CalibBEVError], int] = {
    CalibBEVError: 500,
    BadInputError: 422,
    UnsupportedFormatError: 415,
    LimitExceededError: 413,
    InsufficientDataError: 422,
    NotFoundError: 404,
    ConfigMismatchError: 409,
    ConflictError: 409,
    CancelledError: 409,
    UnauthorizedError: 401,
    ForbiddenError: 403,
    ServiceUnavailableError: 503,
    InsufficientStorageError: 507,
    RequestTimeoutError: 408,
    UriTooLongError: 414,
    HeaderTooLargeError: 431,
}

#: Seconds a client is told to wait (``Retry-After``) before retrying a 503.
RETRY_AFTER_SECONDS = 5


def status_of(exc: CalibBEVError | type[CalibBEVError]) -> int:
    """The HTTP status of an error (or error class): the :data:`STATUSES` entry of the first class in its MRO that
    has one."""
    cls = exc if isinstance(exc, type) else type(exc)
    for klass in cls.__mro__:
        status = STATUSES.get(klass)
        if status is not None:
            return status
    return 500  # not a CalibBEVError at all: an internal error


# ----------------------------------------------------------------------------------------------------------------------
# Infrastructure faults: one mapping from database and file-system exceptions to answers
# ----------------------------------------------------------------------------------------------------------------------

_DISK_FULL_ERRNOS = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}
_STORAGE_ERRNOS = {errno.EROFS, errno.EIO}
# PostgreSQL SQLSTATEs: 53100 disk_full; 25006 read_only_sql_transaction; classes 08 (connection), 53 (resources),
# 57P (operator intervention: shutdown, cannot connect now), 40001/40P01 are transient too but handled by retries.
_PG_FULL = {"53100"}
_PG_UNAVAILABLE_PREFIXES = ("08", "53", "57P", "25006", "58")


def _sqlite_code(orig: BaseException) -> str:
    name = getattr(orig, "sqlite_errorname", None)
    if name:
        return str(name)
    text = str(orig).lower()
    for needle, code in (("readonly", "SQLITE_READONLY"), ("read-only", "SQLITE_READONLY"),
                         ("disk is full", "SQLITE_FULL"), ("unable to open", "SQLITE_CANTOPEN"),
                         ("disk i/o", "SQLITE_IOERR"), ("locked", "SQLITE_BUSY"), ("no such table", "NO_SCHEMA")):
        if needle in text:
            return code
    return ""


def infra_fault(exc: BaseException) -> CalibBEVError | None:
    """The client-facing error of an infrastructure exception, or None when ``exc`` is not one (a bug: 500).

    * the database cannot be reached, is read-only, locked past its busy timeout, or has lost its schema (a deleted
      SQLite file recreated empty) -> :class:`DatabaseUnavailableError` (503, ``Retry-After``);
    * the database or the disk is full (``SQLITE_FULL``, PostgreSQL ``disk_full``, ``ENOSPC``/``EDQUOT``) ->
      :class:`InsufficientStorageError` (507);
    * the data directory is on a read-only file system or gives I/O errors -> :class:`StorageUnavailableError` (503).
    """
    if isinstance(exc, CalibBEVError):
        return exc if isinstance(exc, (ServiceUnavailableError, InsufficientStorageError)) else None
    if isinstance(exc, OSError) and not isinstance(exc, sqlalchemy_exc.SQLAlchemyError):
        if exc.errno in _DISK_FULL_ERRNOS:
            return InsufficientStorageError("the server's disk is full: nothing was stored; try again once space "
                                            "has been freed")
        if exc.errno in _STORAGE_ERRNOS:
            return StorageUnavailableError("the server's data directory cannot be written (read-only file system "
                                           "or I/O error); try again later")
        return None
    if not isinstance(exc, sqlalchemy_exc.SQLAlchemyError):
        return None
    if isinstance(exc, sqlalchemy_exc.TimeoutError):
        return DatabaseUnavailableError("the database is overloaded (no connection became free in time); try again")
    orig = getattr(exc, "orig", None)
    if isinstance(exc, (sqlalchemy_exc.IntegrityError, sqlalchemy_exc.DataError)):
        return None
    if orig is not None and type(orig).__module__.startswith("sqlite3"):
        code = _sqlite_code(orig)
        if code.startswith("SQLITE_FULL"):
            return InsufficientStorageError("the database is full (no disk space left for it): nothing was stored; "
                                            "try again once space has been freed")
        if code.startswith("SQLITE_READONLY"):
            return DatabaseUnavailableError("the database is read-only: nothing can be stored until it is writable "
                                            "again; try again later")
        if code.startswith("SQLITE_BUSY") or code.startswith("SQLITE_LOCKED"):
            return DatabaseUnavailableError("the database is busy (locked by another writer); try again")
        if code == "NO_SCHEMA":
            return DatabaseUnavailableError("the database has lost its tables (was its file replaced?); try again "
                                            "later")
        if isinstance(exc, sqlalchemy_exc.OperationalError) or code:
            return DatabaseUnavailableError("the database is unavailable; try again later")
        return None
    sqlstate = str(getattr(orig, "sqlstate", None) or getattr(orig, "pgcode", None) or "")
    if sqlstate in _PG_FULL:
        return InsufficientStorageError("the database is full: nothing was stored; try again once space has been "
                                        "freed")
    if sqlstate.startswith(_PG_UNAVAILABLE_PREFIXES):
        what = "read-only" if sqlstate == "25006" else "unavailable"
        return DatabaseUnavailableError(f"the database is {what}; try again later")
    if isinstance(exc, (sqlalchemy_exc.OperationalError, sqlalchemy_exc.InterfaceError)) or getattr(
            exc, "connection_invalidated", False):
        return DatabaseUnavailableError("the database is unavailable; try again later")
    return None


# ----------------------------------------------------------------------------------------------------------------------
# Words for the client: server paths out of every detail
# ----------------------------------------------------------------------------------------------------------------------

#: Folders whose paths never reach a client (the data dir is added by :func:`set_private_roots`).
_private_roots: list[str] = sorted({str(Path(p)) for p in (sys.prefix, sys.base_prefix, tempfile.gettempdir(),
                                                           Path(__file__).resolve().parents[1], Path.home())
                                    if str(p) not in ("", "/")}, key=len, reverse=True)
_API_PREFIXES = ("/v1/", "/v1:", "/healthz", "/readyz", "/metrics", "/docs", "/openapi", "/redoc", "/ui/")
_ABS_PATH = re.compile(r"(?<![\w/:.~-])/(?:[\w.@+~-]+/)+[\w.@+~-]*")
_DATA_NAMES = [
    (re.compile(r"(?:^|/)uploads/(upl_[0-9A-Za-z]+)\.mcap$"), r"the log of upload \1"),
    (re.compile(r"(?:^|/)tmp/(upl_[0-9A-Za-z]+)\.part$"), r"upload \1 (being received)"),
    (re.compile(r"(?:^|/)jobs/(job_[0-9A-Za-z]+)/frames/([^/]+)$"), r"frame file \2 of job \1"),
    (re.compile(r"(?:^|/)jobs/(job_[0-9A-Za-z]+)/artifacts/([^/]+)$"), r"artifact \2 of job \1"),
    (re.compile(r"(?:^|/)jobs/(job_[0-9A-Za-z]+)(?:/frames)?/?$"), r"the frames of job \1"),
]


def set_private_roots(*roots: Path | str) -> None:
    """Add folders (the service's data dir) whose paths are replaced in client-facing text."""
    global _private_roots
    _private_roots = sorted({*_private_roots, *(str(Path(r)) for r in roots if str(r) not in ("", "/"))},
                            key=len, reverse=True)


def _describe_path(path: str) -> str:
    tail = path[len(path.rstrip(":.")):]  # a sentence's punctuation after the path is not part of it
    path = path[:len(path) - len(tail)]
    for pattern, words in _DATA_NAMES:
        m = pattern.search(path)
        if m:
            return m.expand(words) + tail
    return "[a server file]" + tail


def public_text(text: str, names: dict[str, str] | None = None) -> str:
    """``text`` with every server path replaced by words: the ``names`` given (path -> what the client calls it),
    then paths in the data dir by what they are (``the log of upload upl_...``), then any other absolute file path
    (under the server's private folders, or any ``/a/b`` form that is not an API path) by ``[a server file]``."""
    if not text:
        return text
    for path, words in sorted((names or {}).items(), key=lambda kv: len(kv[0]), reverse=True):
        if path:
            text = text.replace(path, words)
    for root in _private_roots:
        if root in text:
            text = re.sub(re.escape(root) + r"(?:/[^\s'\",;)\]]*)?", lambda m: _describe_path(m.group(0)), text)

    def other(m: re.Match[str]) -> str:
        token = m.group(0)
        return token if token.startswith(_API_PREFIXES) else _describe_path(token)

    return _ABS_PATH.sub(other, text)


def _scrub_value(value: Any, names: dict[str, str] | None = None) -> Any:
    if isinstance(value, str):
        return public_text(value, names)
    if isinstance(value, dict):
        return {k: _scrub_value(v, names) for k, v in value.items()}
    if isinstance(value, list):
        return [_scrub_value(v, names) for v in value]
    return value


# ----------------------------------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------------------------------


def problem_body(status: int, code: str, detail: str, instance: str | None = None, **extra: Any) -> dict[str, Any]:
    """The JSON members of a problem response."""
    try:
        phrase = HTTPStatus(status).phrase
    except ValueError:
        phrase = "Error"
    body: dict[str, Any] = {"type": PROBLEM_BASE + code, "title": TITLES.get(code, phrase), "status": status,
                            "detail": detail, "code": code}
    if instance is not None:
        body["instance"] = instance
    body.update({k: v for k, v in extra.items() if v is not None})
    return body


def problem_response(status: int, code: str, detail: str, instance: str | None = None,
                     headers: dict[str, str] | None = None, **extra: Any) -> JSONResponse:
    return JSONResponse(problem_body(status, code, detail, instance, **extra), status_code=status,
                        media_type=PROBLEM_JSON, headers=headers)


def error_to_dict(exc: CalibBEVError, names: dict[str, str] | None = None) -> dict[str, Any]:
    """A library/service error as a problem body without ``instance`` (stored as a failed job's ``error``). Server
    paths in its words are replaced: ``names`` maps a path to what the client calls it ("the log of upload X"), and
    any other path under the server's folders becomes a description (:func:`public_text`)."""
    errors, context = _split_detail(exc.detail)
    return problem_body(status_of(exc), exc.code, public_text(exc.message, names),
                        errors=_scrub_value(errors, names) if errors is not None else None,
                        context=_scrub_value(context, names) if context is not None else None)


def _split_detail(detail: dict[str, Any]) -> tuple[list[Any] | None, dict[str, Any] | None]:
    detail = dict(detail or {})
    errors = detail.pop("errors", None)
    return (errors if isinstance(errors, list) else None), (_jsonable(detail) or None)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set)):
        return [_jsonable(v) for v in value]
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    return str(value)


def _field(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def validation_errors(errors: Any) -> list[dict[str, str]]:
    """FastAPI/pydantic error dicts -> ``[{field, message, type}]`` (inputs and contexts are left out)."""
    return [{"field": _field(tuple(e.get("loc", ()))), "message": str(e.get("msg", "")).removeprefix("Value error, "),
             "type": str(e.get("type", ""))} for e in errors]


def request_id_of(request: Request) -> str | None:
    return getattr(request.state, "request_id", None)


def _headers_for(status: int) -> dict[str, str] | None:
    if status == 401:
        return {"WWW-Authenticate": 'ApiKey header="X-API-Key"'}
    if status == 503:
        return {"Retry-After": str(RETRY_AFTER_SECONDS)}
    return None


def render_error(request: Request, exc: CalibBEVError) -> JSONResponse:
    """The problem response of a library/service error. Its words are the client's; server paths are replaced by
    what they name (the original text goes to the log with the request id when anything was replaced)."""
    errors, context = _split_detail(exc.detail)
    status = status_of(exc)
    rid = request_id_of(request)
    detail = public_text(exc.message)
    if detail != exc.message:
        log.info("[%s] %s %s -> %s: %s", rid, request.method, request.url.path, status, exc.message)
    if errors is not None:
        errors = _scrub_value(errors)
    if context is not None:
        context = _scrub_value(context)
    if status >= 500:
        log.error("[%s] %s %s: %s", rid, request.method, request.url.path, exc.message)
    return problem_response(status, exc.code, detail, request.url.path, headers=_headers_for(status), errors=errors,
                            context=context, request_id=rid)


async def _calibbev_handler(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, CalibBEVError)
    return render_error(request, exc)


async def _validation_handler(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errs = validation_errors(exc.errors())
    shown = "; ".join(f"{e['field']}: {e['message']}" for e in errs[:5])
    more = f" (and {len(errs) - 5} more)" if len(errs) > 5 else ""
    return problem_response(422, "validation-error", f"the request is invalid: {shown}{more}", request.url.path,
                            errors=errs, request_id=request_id_of(request))


async def _http_handler(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    code = {404: "not-found", 405: "method-not-allowed", 401: "unauthorized", 403: "forbidden", 408: "request-timeout",
            413: "payload-too-large", 415: "unsupported-media-type"}.get(exc.status_code, "http-error")
    detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
    if exc.status_code == 404 and detail == "Not Found":
        detail = f"no such resource: {request.method} {request.url.path}"
    headers = dict(exc.headers or {})
    headers.update(_headers_for(exc.status_code) or {})
    return problem_response(exc.status_code, code, detail, request.url.path, headers=headers or None,
                            request_id=request_id_of(request))


async def _infrastructure_handler(request: Request, exc: Exception) -> JSONResponse:
    """Database and file-system exceptions: a fault of the infrastructure (503 / 507) or, if not one, a 500."""
    fault = infra_fault(exc)
    if fault is None:
        return await _unhandled_handler(request, exc)
    rid = request_id_of(request)
    log.warning("[%s] %s %s: %s (%s: %s)", rid, request.method, request.url.path, fault.code, type(exc).__name__,
                exc)
    services = getattr(request.app.state, "services", None)
    if services is not None:
        services.db.on_fault(fault)
    return render_error(request, fault)


async def _recursion_handler(request: Request, exc: Exception) -> JSONResponse:
    """Input nested beyond what any parser here can walk: the client's fault, whatever layer noticed it."""
    log.warning("[%s] %s %s: input nested too deeply (%s)", request_id_of(request), request.method,
                request.url.path, exc)
    return render_error(request, BadInputError("the request nests too deeply to be read (see the JSON depth limit, "
                                               "CALIBBEV_MAX_JSON_DEPTH)"))


async def _unhandled_handler(request: Request, exc: Exception) -> JSONResponse:
    rid = request_id_of(request)
    log.error("[%s] unhandled error in %s %s", rid, request.method, request.url.path, exc_info=exc)
    return problem_response(500, "internal-error", f"an internal error occurred; it has been logged with request id "
                            f"{rid}" if rid else "an internal error occurred; it has been logged", request.url.path,
                            request_id=rid)


def install_error_handlers(app: FastAPI) -> None:
    """Register the translations above on ``app`` (called once by :func:`service.app.create_app`)."""
    app.add_exception_handler(CalibBEVError, _calibbev_handler)
    app.add_exception_handler(RequestValidationError, _validation_handler)
    app.add_exception_handler(StarletteHTTPException, _http_handler)
    app.add_exception_handler(SQLAlchemyError, _infrastructure_handler)
    app.add_exception_handler(OSError, _infrastructure_handler)
    app.add_exception_handler(RecursionError, _recursion_handler)
    app.add_exception_handler(Exception, _unhandled_handler)
