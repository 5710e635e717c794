"""Generated identifiers and opaque pagination cursors.

Ids are ``<prefix>_<26 chars>``: a ULID-like value (48-bit millisecond time + 80 random bits, Crockford base32), so
that they sort by creation time, which makes ``ORDER BY id`` a stable, index-friendly list order. Files on disk are
named by these ids only.
"""

from __future__ import annotations

import base64
import json
import os
import re
import secrets
import socket
import time
import uuid
from typing import Any

from calibbev.errors import BadInputError

_ALPHABET = "0123456789ABCDEFGHJKMNPQRSTVWXYZ"
ID_PATTERN = r"^[a-z]{2,6}_[0-9A-HJKMNP-TV-Z]{26}$"
_ID_RE = re.compile(ID_PATTERN)

#: The message of every refused cursor (one that does not decode, or lacks the key its list reads).
BAD_CURSOR = "cursor: not a cursor returned by this API"


def new_id(prefix: str) -> str:
    """A new time-ordered id, e.g. ``job_01JF3Q1M8T0ZC6Y2V4N7R9K5PB``."""
    value = (int(time.time() * 1000) << 80) | secrets.randbits(80)
    chars = []
    for _ in range(26):
        chars.append(_ALPHABET[value & 31])
        value >>= 5
    return f"{prefix}_{''.join(reversed(chars))}"


def is_id(value: str, prefix: str) -> bool:
    return bool(_ID_RE.match(value)) and value.startswith(prefix + "_")


def encode_cursor(data: dict[str, Any]) -> str:
    """An opaque cursor (base64url JSON); clients pass it back unchanged."""
    raw = json.dumps(data, separators=(",", ":"), sort_keys=True).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_cursor(cursor: str) -> dict[str, Any]:
    """The dict inside a cursor; :class:`BadInputError` if ``cursor`` is not base64url JSON of an object."""
    try:
        pad = "=" * (-len(cursor) % 4)
        data = json.loads(base64.urlsafe_b64decode(cursor + pad))
    except (ValueError, TypeError):
        raise BadInputError(BAD_CURSOR) from None
    if not isinstance(data, dict):
        raise BadInputError(BAD_CURSOR)
    return data


def new_instance_id(kind: str = "api") -> str:
    """The id of one server process: ``<kind>-<host>-<pid>-<random>`` (host and pid tell a sweeper on the same host
    whether the owner is still running)."""
    return f"{kind}-{socket.gethostname()[:80]}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def owner_is_dead_here(owner: str | None) -> bool:
    """True when ``owner`` (an instance id) ran on this host and its process is gone. Unknown forms, other hosts and
    live (or unprobeable) processes are False: those wait for their heartbeat to go stale."""
    if not owner:
        return False
    parts = owner.rsplit("-", 2)
    if len(parts) != 3 or not parts[1].isdigit():
        return False
    host = parts[0].split("-", 1)[1] if "-" in parts[0] else ""
    if host != socket.gethostname()[:80]:
        return False
    pid = int(parts[1])
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # EPERM: a process of another user has that pid now; treat as alive (the heartbeat decides)
        return False
    return False
