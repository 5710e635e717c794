"""API keys and scopes.

Keys come from ``CALIBBEV_API_KEYS`` (``[{"name", "key" | "sha256", "scopes"}]``) and are kept only as SHA-256 digests.
A request's ``X-API-Key`` is hashed and compared with every configured digest by :func:`hmac.compare_digest` (no early
exit, so the time does not say which key nearly matched). Scopes: ``read`` < ``submit`` < ``admin`` (each includes
the ones before it).

With no keys configured the service runs without authentication: it logs so at start, ``calibbev serve`` refuses to
bind beyond loopback, the app refuses a non-loopback ``CALIBBEV_HOST``, :class:`BindGuard` refuses to serve anyone
when the socket the server really listens on (whatever bound it: ``uvicorn --host 0.0.0.0``, ``--fd``, a process
manager) is not a loopback address, and requests from non-loopback clients are refused (401). A request that came
through a reverse proxy (it carries ``X-Forwarded-For``, ``Forwarded`` or ``X-Real-IP``) is judged by the client the
proxy names when the proxy is in ``CALIBBEV_TRUSTED_PROXIES``, and refused otherwise: a proxy on the same host would
make every client look like a loopback one.

Routes declare what they need once, with the ``Annotated`` aliases at the bottom: ``principal: SubmitAccess``.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import logging
import os
import socket
import stat
import threading
from dataclasses import dataclass
from typing import Annotated, Any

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

    def authenticate(self, api_key: str | None, client_host: str | None, proxied_by_untrusted: bool = False
                     ) -> Principal:
        if not self._keys:
            if proxied_by_untrusted:
                raise UnauthorizedError("this request came through a proxy (it carries forwarding headers) that is "
                                        "not in CALIBBEV_TRUSTED_PROXIES, and this server has no API keys: it "
                                        "serves loopback clients only")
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


_FORWARD_HEADERS = ("x-forwarded-for", "forwarded", "x-real-ip")


def _networks(items: list[str]) -> list[Any]:
    return [ipaddress.ip_network(p, strict=False) for p in items]


def _in(host: str | None, networks: list[Any]) -> bool:
    if not host or not networks:
        return False
    try:
        addr = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        return False
    return any(addr in n for n in networks)


def _forwarded_for(headers: Any) -> list[str]:
    """The hops a proxy chain recorded, nearest last (``X-Forwarded-For``, else RFC 7239 ``Forwarded: for=``)."""
    xff = headers.get("x-forwarded-for")
    if xff:
        return [h.strip() for h in xff.split(",") if h.strip()]
    fwd = headers.get("forwarded")
    hops = []
    for part in (fwd or "").split(","):
        for kv in part.split(";"):
            k, _, v = kv.strip().partition("=")
            if k.lower() == "for" and v:
                v = v.strip('"')
                if v.startswith("["):  # [v6]:port
                    v = v[1:v.find("]")] if "]" in v else v[1:]
                elif v.count(":") == 1:  # v4:port
                    v = v.split(":")[0]
                hops.append(v)
    if not hops and headers.get("x-real-ip"):
        hops = [headers["x-real-ip"].strip()]
    return hops


def client_of(request: Request, trusted: list[Any]) -> tuple[str | None, bool]:
    """``(client address, proxied by an untrusted peer)``. From a trusted proxy, the client is the nearest hop of
    its forwarding header that is not itself a trusted proxy; from any other peer the headers are not believed, and
    their presence is reported (a keyless server refuses such requests)."""
    peer = request.client.host if request.client else None
    has_forward = any(h in request.headers for h in _FORWARD_HEADERS)
    if has_forward and _in(peer, trusted):
        hops = _forwarded_for(request.headers)
        for hop in reversed(hops):
            if not _in(hop, trusted):
                return hop, False
        return (hops[0] if hops else peer), False
    return peer, has_forward


def listening_addresses() -> list[tuple[str, int]]:
    """The TCP sockets this process listens on, as ``(host, port)`` (Linux/macOS: every open socket descriptor is
    looked at through a duplicate; nothing is changed, and no other kind of descriptor is touched)."""
    fd_dir = "/proc/self/fd" if os.path.isdir("/proc/self/fd") else "/dev/fd"
    out = []
    try:
        fds = [int(x) for x in os.listdir(fd_dir) if x.isdigit()]
    except OSError:
        return out
    for fd in fds:
        # Only sockets are duplicated: closing a duplicate of a *file* descriptor would drop every POSIX lock this
        # process holds on that file, SQLite's included (another process could then take the database for its own
        # and corrupt the WAL index under this one's feet).
        try:
            if not stat.S_ISSOCK(os.fstat(fd).st_mode):
                continue
            dup = os.dup(fd)
        except OSError:
            continue
        try:
            s = socket.socket(fileno=dup)
        except OSError:
            os.close(dup)
            continue
        try:
            if s.family in (socket.AF_INET, socket.AF_INET6) and s.type == socket.SOCK_STREAM and \
                    s.getsockopt(socket.SOL_SOCKET, getattr(socket, "SO_ACCEPTCONN", 30)):
                host, port = s.getsockname()[:2]
                out.append((host, port))
        except OSError:
            pass
        finally:
            s.close()
    return out


class BindGuard:
    """Without API keys, the server must listen on loopback only. The configured host is checked at start; this
    checks the sockets the process really listens on once they exist (the first request, or the maintenance
    thread a moment after start): uvicorn binds after the app's start-up, and may have been told another host."""

    def __init__(self, auth: ApiKeyAuth) -> None:
        self.auth = auth
        self.refusal: str | None = None
        self.checked = False
        self._lock = threading.Lock()

    def check(self, final: bool = False) -> str | None:
        """Look at the listening sockets (cached once one was found, or when ``final``); the refusal text, or
        None."""
        if self.checked or self.auth.enabled:
            return self.refusal
        with self._lock:
            if self.checked:
                return self.refusal
            addrs = listening_addresses()
            wide = sorted({f"{h}:{p}" if ":" not in h else f"[{h}]:{p}" for h, p in addrs if not is_loopback(h)})
            if wide:
                self.refusal = (f"this server listens on {', '.join(wide)} without API keys; it serves no one until "
                                "it is bound to loopback or CALIBBEV_API_KEYS is set")
                log.error("%s", self.refusal)
            if addrs or final:
                self.checked = True
        return self.refusal


def require(scope: str):  # -> FastAPI dependency
    """A dependency that authenticates the request and checks ``scope``."""

    async def dependency(request: Request, api_key: Annotated[str | None, Security(_api_key_header)] = None
                         ) -> Principal:  # async: no thread-pool hop (it does not block)
        auth: ApiKeyAuth = request.app.state.auth
        client, untrusted_proxy = client_of(request, request.app.state.trusted_proxies)
        principal = auth.authenticate(api_key, client, untrusted_proxy)
        if not principal.has(scope):
            raise ForbiddenError(f"the API key {principal.name!r} lacks the {scope!r} scope "
                                 f"(it has: {', '.join(sorted(principal.scopes))})")
        return principal

    dependency.__name__ = f"require_{scope}"
    return dependency


ReadAccess = Annotated[Principal, Depends(require("read"))]
SubmitAccess = Annotated[Principal, Depends(require("submit"))]
AdminAccess = Annotated[Principal, Depends(require("admin"))]
