"""Client errors: every non-2xx answer becomes a :class:`CalibBEVClientError` carrying the problem document."""

from __future__ import annotations

from typing import Any


class CalibBEVClientError(Exception):
    """An error answer from the service (RFC 9457 problem) or a failed connection (``status`` None)."""

    def __init__(self, status: int | None, title: str, detail: str, *, code: str | None = None,
                 type: str | None = None, errors: list[dict[str, Any]] | None = None,
                 body: dict[str, Any] | None = None) -> None:
        super().__init__(f"{status or 'no response'} {title}: {detail}")
        self.status = status
        self.title = title
        self.detail = detail
        self.code = code
        self.type = type
        self.errors = errors or []
        self.body = body or {}

    @classmethod
    def from_response(cls, status: int, body: Any, text: str) -> CalibBEVClientError:
        if isinstance(body, dict) and "title" in body:
            return cls(status, str(body.get("title")), str(body.get("detail", "")), code=body.get("code"),
                       type=body.get("type"), errors=body.get("errors"), body=body)
        return cls(status, "HTTP error", text[:500] or f"status {status}")


class JobTimeoutError(CalibBEVClientError, TimeoutError):
    """``wait()`` gave up before the job finished."""

    def __init__(self, job_id: str, timeout: float, state: str) -> None:
        super().__init__(None, "Timeout", f"job {job_id} still {state} after {timeout:g} s", code="client-timeout")
        self.job_id = job_id
        self.state = state
