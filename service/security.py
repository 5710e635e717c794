"""API keys and scopes.

Keys come from ``CALIBBEV_API_KEYS`` (``[{"name", "key" | "sha256", "scopes"}]``) and are kept only as SHA-256 digests.
A request's ``X-API-Key`` is hashed and compared with every configured digest by :func:`hmac.compare_digest` (no early
exit, so the time does not say which key nearly matched). Scopes: ``read`` < ``submit`` < ``admin`` (each includes
the ones before it).

With no keys configured the service runs without authentication: it logs so at start, ``calibbev serve`` refuses to
bind beyond loopback, and requests from non-loopback peers are refused (401) in case the app was bound by other
means.

Routes declare what they need once, with the ``Annotated`` aliases at the bottom: ``principal: SubmitAccess``.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader

from service.errors import ForbiddenError, UnauthorizedError
from service.settings import IMPLIED_SCOPES, Settings, is_loopback

log = logging.getLogger("calibbev.service.security")

API_KEY_HEADER = "X-API-Key"
_api_key_header = APIKeyHeader(name=API_KEY_HEADER, auto_error=False, description="an API key from CALIBBEV_API_KEYS")


@dataclass(frozen=True)
class Principal:
    """Who is calling: the key's name (``anonymous`` without auth) and the scopes it grants."""

    name: str
    scopes: frozenset[str]
    authenticated: bool

    def has(self, scope: str) -> bool:
        return scope in self.scopes


ANONYMOUS = Principal("anonymous", IMPLIED_SCOPES["admin"], authenticated=False)


class ApiKeyAuth:
    """Checks ``X-API-Key`` against the configured digests."""

    def __init__(self, settings: Settings) -> None:
        self._keys = [(k.name, bytes.fromhex(k.sha256 or ""), k.granted) for k in settings.api_keys]
        if not self._keys:
            log.warning("no API keys configured (CALIBBEV_API_KEYS): running WITHOUT authentication, loopback "
                        "clients only")

    @property
    def enabled(self) -> bool:
        return bool(self._keys)

    def authenticate(self, api_key: str | None, client_host: str | None) -> Principal:
        if not self._keys:
            if client_host is not None and not is_loopback(client_host):
                raise UnauthorizedError("this server has no API keys configured and serves loopback clients only")
            return ANONYMOUS
        if not api_key:
            raise UnauthorizedError(f"missing API key: send it in the {API_KEY_HEADER} header")
        digest = hashlib.sha256(api_key.encode("utf-8", "surrogateescape")).digest()
        found: tuple[str, frozenset[str]] | None = None
        for name, key_digest, scopes in self._keys:
            if hmac.compare_digest(digest, key_digest) and found is None:
                found = (name, scopes)
        if found is None:
            raise UnauthorizedError("unknown API key")
        return Principal(found[0], found[1], authenticated=True)


def require(scope: str):  # -> FastAPI dependency
    """A dependency that authenticates the request and checks ``scope``."""

    async def dependency(request: Request, api_key: Annotated[str | None, Security(_api_key_header)] = None
                         ) -> Principal:  # async: no thread-pool hop (it does not block)
        auth: ApiKeyAuth = request.app.state.auth
        principal = auth.authenticate(api_key, request.client.host if request.client else None)
        if not principal.has(scope):
            raise ForbiddenError(f"the API key {principal.name!r} lacks the {scope!r} scope "
                                 f"(it has: {', '.join(sorted(principal.scopes))})")
        return principal

    dependency.__name__ = f"require_{scope}"
    return dependency


ReadAccess = Annotated[Principal, Depends(require("read"))]
SubmitAccess = Annotated[Principal, Depends(require("submit"))]
AdminAccess = Annotated[Principal, Depends(require("admin"))]
