"""The review page, ``/ui/``: a static HTML shell, a style sheet and one dependency-free script (``static/``).

Everything the page shows comes from the ``/v1`` API, fetched by the script with the same API key as any other
client: entered once, kept in the tab's ``sessionStorage`` and sent as ``X-API-Key`` (a loopback client of a server
without keys sends none, as today). The files themselves carry no data and are served without a key; every page path
(``/ui/``, ``/ui/jobs/{job_id}``, ``/ui/rigs``, ``/ui/rigs/{rig_id}``, ``/ui/upload``) answers the same shell, and the
script renders the page its path names, so any of them can be pasted.

The routes are left out of the OpenAPI document (they are not part of the API). Responses carry a strict
Content-Security-Policy: scripts, styles and connections from this origin only, images from it or from ``blob:``
(overlays are fetched with the key and shown as blobs), no framing. The files are read once at import and answered
with an ETag (``If-None-Match`` gives 304) and ``Cache-Control: no-cache``, so a new version of the service is seen
at the next load.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from fastapi import APIRouter, Request, Response
from fastapi.responses import RedirectResponse

from calibbev.errors import NotFoundError

STATIC_DIR = Path(__file__).resolve().parent / "static"
SHELL = "index.html"

#: What the page may load: its own script, style and API; images also as blobs (the fetched overlays).
CONTENT_SECURITY_POLICY = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
                           "connect-src 'self'; form-action 'none'; base-uri 'none'; frame-ancestors 'none'")
SECURITY_HEADERS = {"Content-Security-Policy": CONTENT_SECURITY_POLICY, "X-Content-Type-Options": "nosniff",
                    "Referrer-Policy": "no-referrer", "X-Frame-Options": "DENY", "Cache-Control": "no-cache"}
_MEDIA = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml"}


@dataclass(frozen=True)
class Asset:
    body: bytes
    media_type: str
    etag: str


def load_assets(folder: Path = STATIC_DIR) -> dict[str, Asset]:
    """Every file of ``folder`` with a known type, by name (the page's files are few and small)."""
    out = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix in _MEDIA:
            body = p.read_bytes()
            out[p.name] = Asset(body, _MEDIA[p.suffix], '"' + hashlib.sha256(body).hexdigest()[:32] + '"')
    return out


ASSETS = load_assets()
router = APIRouter(include_in_schema=False)


def _answer(request: Request, asset: Asset) -> Response:
    headers = {**SECURITY_HEADERS, "ETag": asset.etag}
    if asset.etag in [t.strip() for t in request.headers.get("if-none-match", "").split(",")]:
        return Response(status_code=304, headers=headers)
    return Response(asset.body, media_type=asset.media_type, headers=headers)


@router.get("/ui")
async def ui_root() -> RedirectResponse:
    return RedirectResponse("/ui/", status_code=308)


async def page(request: Request) -> Response:
    """The shell; the script renders the page the path names."""
    return _answer(request, ASSETS[SHELL])


for _path in ("/ui/", "/ui/upload", "/ui/rigs", "/ui/jobs/{job_id}", "/ui/rigs/{rig_id}"):
    router.add_api_route(_path, page, methods=["GET"])


@router.get("/ui/static/{name}")
async def static_file(name: str, request: Request) -> Response:
    asset = ASSETS.get(name)
    if asset is None or name == SHELL:
        raise NotFoundError(f"the review page has no file {name!r}")
    return _answer(request, asset)
