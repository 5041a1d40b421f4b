"""One guard in front of every control: the Host header (against DNS rebinding), the Origin header
(against cross-site requests) and JSON-only writes, for the REST API, both WebSockets and viser's.

A browser always sends Origin on a cross-origin request, on every POST and on every WebSocket
handshake; a request without one comes from a program (curl, a script), which a cross-site page
cannot make the browser send. A rebinding attack needs a host *name* in Host (an attacker's domain
resolving to us), so IP literals, localhost and the configured names are the only hosts accepted.
Writes must be `application/json`: a form or a bodyless no-cors POST from another site is neither,
and a cross-origin JSON request needs a CORS preflight that this server never grants. A write
states its length, at most MAX_BODY_BYTES (a chunked upload of unknown size is refused).
"""

from __future__ import annotations

import ipaddress
import logging
from dataclasses import dataclass

from starlette.datastructures import Headers
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

from app.config import ServerConfig
from pipeline.params import short

log = logging.getLogger(__name__)

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
MAX_BODY_BYTES = 65536  # the largest write (a PATCH of every live parameter) is a few kB


def _names(csv: str) -> frozenset[str]:
    return frozenset(p.strip().lower().rstrip("/") for p in csv.split(",") if p.strip())


def host_name(host_header: str) -> str:
    """The name part of a Host header: `[::1]:8000` -> `::1`, `example.org:80` -> `example.org`."""
    h = host_header.strip().lower()
    if h.startswith("["):
        return h[1:h.find("]")] if "]" in h else h
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


@dataclass(frozen=True)
class OriginPolicy:
    """Which Host and Origin headers the console accepts (`server.allowed_hosts`, `server.allowed_origins`)."""

    hosts: frozenset[str] = frozenset()  # host names accepted besides IP literals and localhost
    origins: frozenset[str] = frozenset()  # origins accepted besides the console's own

    @classmethod
    def from_config(cls, server: ServerConfig) -> "OriginPolicy":
        return cls(_names(server.allowed_hosts), _names(server.allowed_origins))

    def host_ok(self, host_header: str | None) -> bool:
        if not host_header:
            return False
        name = host_name(host_header)
        if name == "localhost" or name in self.hosts:
            return True
        try:
            ipaddress.ip_address(name)
            return True
        except ValueError:
            return False

    def origin_ok(self, origin: str | None, host_header: str) -> bool:
        if origin is None:
            return True  # not a browser (see the module docstring)
        origin = origin.lower().rstrip("/")
        return origin in self.origins or origin in (f"http://{host_header.lower()}", f"https://{host_header.lower()}")

    def refusal(self, host_header: str | None, origin: str | None) -> tuple[str, int] | None:
        """(why, HTTP status) a request with these headers is refused for, or None when it may pass."""
        if not self.host_ok(host_header):
            return f"Host {short(host_header)!r} is not accepted here (set server.allowed_hosts to add a name)", 400
        if not self.origin_ok(origin, host_header):
            return f"Origin {short(origin)!r} may not use this console (set server.allowed_origins to add one)", 403
        return None


def is_json(content_type: str | None) -> bool:
    return (content_type or "").split(";", 1)[0].strip().lower() == "application/json"


def _write_refusal(headers: Headers) -> tuple[str, int] | None:
    if not is_json(headers.get("content-type")):
        return "write requests must be application/json (send {} when there is nothing to say)", 415
    length = headers.get("content-length")
    if length is None or not length.isdigit():
        return "write requests must state their Content-Length", 411
    if int(length) > MAX_BODY_BYTES:
        return f"request body of {length} bytes: at most {MAX_BODY_BYTES} allowed", 413
    return None


class GuardMiddleware:
    """ASGI middleware applying an OriginPolicy to every HTTP request and WebSocket handshake, and
    refusing writes that are not JSON (415)."""

    def __init__(self, app: ASGIApp, policy: OriginPolicy):
        self.app = app
        self.policy = policy

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        refused = self.policy.refusal(headers.get("host"), headers.get("origin"))
        if refused is None and scope["type"] == "http" and scope["method"] not in SAFE_METHODS:
            refused = _write_refusal(headers)
        if refused is None:
            await self.app(scope, receive, send)
            return
        why, status = refused
        log.warning("refused %s %s: %s", scope.get("method", "WEBSOCKET"), scope.get("path"), why)
        if scope["type"] == "websocket":
            await receive()  # websocket.connect; closing before accept answers the handshake with 403
            await send({"type": "websocket.close", "code": 1008, "reason": why[:120]})
            return
        await JSONResponse({"detail": why}, status_code=status)(scope, receive, send)
