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

import logging
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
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
}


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


def error_to_dict(exc: CalibBEVError) -> dict[str, Any]:
    """A library/service error as a problem body without ``instance`` (stored as a failed job's ``error``)."""
    errors, context = _split_detail(exc.detail)
    return problem_body(status_of(exc), exc.code, exc.message, errors=errors, context=context)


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


async def _calibbev_handler(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, CalibBEVError)
    errors, context = _split_detail(exc.detail)
    status = status_of(exc)
    headers = {"WWW-Authenticate": 'ApiKey header="X-API-Key"'} if status == 401 else None
    if status >= 500:
        log.error("%s %s: %s", request.method, request.url.path, exc.message)
    return problem_response(status, exc.code, exc.message, request.url.path, headers=headers, errors=errors,
                            context=context)


async def _validation_handler(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errs = validation_errors(exc.errors())
    shown = "; ".join(f"{e['field']}: {e['message']}" for e in errs[:5])
    more = f" (and {len(errs) - 5} more)" if len(errs) > 5 else ""
    return problem_response(422, "validation-error", f"the request is invalid: {shown}{more}", request.url.path,
                            errors=errs)


async def _http_handler(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    code = {404: "not-found", 405: "method-not-allowed", 401: "unauthorized", 403: "forbidden",
            413: "payload-too-large", 415: "unsupported-media-type"}.get(exc.status_code, "http-error")
    detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
    if exc.status_code == 404 and detail == "Not Found":
        detail = f"no such resource: {request.method} {request.url.path}"
    return problem_response(exc.status_code, code, detail, request.url.path, headers=dict(exc.headers or {}) or None)


async def _unhandled_handler(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error in %s %s", request.method, request.url.path, exc_info=exc)
    return problem_response(500, "internal-error", "an internal error occurred; it has been logged",
                            request.url.path)


def install_error_handlers(app: FastAPI) -> None:
    """Register the translations above on ``app`` (called once by :func:`service.app.create_app`)."""
    app.add_exception_handler(CalibBEVError, _calibbev_handler)
    app.add_exception_handler(RequestValidationError, _validation_handler)
    app.add_exception_handler(StarletteHTTPException, _http_handler)
    app.add_exception_handler(Exception, _unhandled_handler)
