"""A bare ASGI app for ``bench/service.py --floor-ms``: answers every request with a small JSON body after spinning
the CPU for ``FLOOR_COST_MS`` milliseconds, to show what latency the host gives a server doing that much work per
request, with no framework, database or model in the way."""

from __future__ import annotations

import os
import time
from typing import Any

_COST_S = float(os.environ.get("FLOOR_COST_MS", "0")) / 1e3
_BODY = b'{"id":"job_floor","state":"succeeded","stage":"done","progress":1.0}'
_HEADERS = [(b"content-type", b"application/json"), (b"content-length", str(len(_BODY)).encode())]


async def app(scope: dict[str, Any], receive: Any, send: Any) -> None:
    if scope["type"] != "http":
        return
    t = time.perf_counter()
    while time.perf_counter() - t < _COST_S:  # the work a real handler would do, without its variance
        pass
    await send({"type": "http.response.start", "status": 200, "headers": _HEADERS})
    await send({"type": "http.response.body", "body": _BODY})
