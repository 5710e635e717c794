"""The one exception hierarchy of CalibBEV.

Every error the library raises on purpose derives from :class:`CalibBEVError`. Each class carries a ``code``, a stable
machine-readable slug (e.g. ``invalid-rig``), and nothing about transport: the library knows no HTTP. The service maps
these classes, in one place (``service/errors.py``), to HTTP statuses and RFC 9457 problem responses, so that bad input
never becomes a 500.
"""

from __future__ import annotations


class CalibBEVError(Exception):
    """Base class. ``code`` is a stable machine-readable slug; ``message`` the human-readable text; ``detail`` extra
    structured context (e.g. ``{"errors": [...]}``, one entry per invalid field)."""

    code: str = "internal-error"

    def __init__(self, message: str, *, detail: dict | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.detail = detail or {}


class BadInputError(CalibBEVError, ValueError):
    """The caller gave something malformed (wrong shape, invalid value, broken file)."""

    code = "bad-input"


class ShapeError(BadInputError):
    """A tensor or array had the wrong shape at a public boundary."""

    code = "bad-shape"


class RigValidationError(BadInputError):
    """A rig specification failed validation; the message names the offending field(s)."""

    code = "invalid-rig"


class CorruptFileError(BadInputError):
    """A file is truncated, corrupted or not what its name claims."""

    code = "corrupt-file"


class MessageDecodeError(CorruptFileError):
    """One message of a log could not be decoded (malformed payload, inconsistent sizes, an undecodable video
    picture). Readers count and skip these."""

    code = "message-decode-error"


class UnsupportedFormatError(BadInputError):
    """A format, encoding or schema that CalibBEV does not read (or write)."""

    code = "unsupported-format"


class LimitExceededError(BadInputError):
    """An input exceeds a configured limit (record size, image dimensions, point count, body size)."""

    code = "limit-exceeded"


class InsufficientDataError(CalibBEVError):
    """The input is valid but does not contain enough to do the job (no synced frames, no points in view...)."""

    code = "insufficient-data"


class NotFoundError(CalibBEVError, LookupError):
    """A named thing (sensor, frame, file, resource id) does not exist."""

    code = "not-found"


class ConfigMismatchError(CalibBEVError):
    """A checkpoint or run directory was made with a configuration that does not match the one requested."""

    code = "config-mismatch"


class ConflictError(CalibBEVError):
    """The request conflicts with the current state of a resource (e.g. an idempotency key reused with another body)."""

    code = "conflict"


class CancelledError(CalibBEVError):
    """A long-running operation (a calibration job) was cancelled by its caller between two units of work."""

    code = "cancelled"
