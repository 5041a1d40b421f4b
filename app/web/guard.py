"""One guard in front of every route: the Host header (against DNS rebinding), the Origin header
(against cross-site requests), the operator's token (app/web/auth.py) and JSON-only writes of a
bounded size, for the REST API, its WebSockets and the 3D view; and the headers that keep the
console's pages out of another site's frames.

A browser always sends Origin on a cross-origin request, on every POST and on every WebSocket
handshake; a request without one comes from a program (curl, a script), which a cross-site page
cannot make the browser send. A rebinding attack needs a host *name* in Host (an attacker's domain
resolving to us), so IP literals, localhost and the configured names are the only hosts accepted.
Writes must be `application/json`: a form or a bodyless no-cors POST from another site is neither,
and a cross-origin JSON request needs a CORS preflight that this server never grants. A write
states its length, at most MAX_BODY_BYTES (a chunked upload of unknown size is refused), and the
bytes received are counted as well. The token is checked on the headers alone, before any body
is read: a stranger's upload costs nothing but the headers.
"""

from __future__ import annotations

import ipaddress
import logging
from dataclasses import dataclass

from starlette.datastructures import Headers
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

from app.config import ServerConfig
from app.web.auth import Sessions
from pipeline.params import short

log = logging.getLogger(__name__)

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
MAX_BODY_BYTES = 65536  # the largest write (a PATCH of every live parameter) is a few kB
# what a visitor without the token may reach: the page (which logs in from /?token= or sends the
# visitor to the login form), the form, and the login itself
PUBLIC = frozenset({("GET", "/"), ("HEAD", "/"), ("GET", "/login"), ("POST", "/api/session")})
VIEW_PREFIX = "/view/"  # the 3D view, proxied here (app/web/view_proxy.py): its ticket is in its path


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
    if "transfer-encoding" in headers:
        return "write requests must state their Content-Length (Transfer-Encoding is refused)", 411
    length = headers.get("content-length")
    if length is None or not length.isdigit():
        return "write requests must state their Content-Length", 411
    if int(length) > MAX_BODY_BYTES:
        return f"request body of {length} bytes: at most {MAX_BODY_BYTES} allowed", 413
    return None


def view_ticket(path: str) -> str | None:
    """The ticket of a 3D view path `/view/<ticket>[/...]`, or None for any other path."""
    if not path.startswith(VIEW_PREFIX):
        return None
    return path[len(VIEW_PREFIX):].split("/", 1)[0]


def sibling(host_header: str) -> str:
    """The console's other loopback name, where the page frames the 3D view from (127.0.0.1 <-> localhost)."""
    name, port = host_name(host_header), host_header.rsplit(":", 1)[1] if ":" in host_header else ""
    other = {"127.0.0.1": "localhost", "localhost": "127.0.0.1"}.get(name, name)
    return f"{other}:{port}" if port else other


def frame_headers(path: str, host_header: str, scheme: str) -> list[tuple[bytes, bytes]]:
    """No site frames the console (clickjacking a Stop or an Abort); the 3D view only the console's page."""
    if view_ticket(path) is not None:
        ancestors = f"frame-ancestors 'self' {scheme}://{sibling(host_header)}".encode()
        return [(b"content-security-policy", ancestors)]  # X-Frame-Options cannot name another origin
    return [(b"x-frame-options", b"DENY"), (b"content-security-policy", b"frame-ancestors 'none'")]


# the /?token= URL must not leave in a Referer; no response is sniffed into another type
COMMON_HEADERS = [(b"referrer-policy", b"no-referrer"), (b"x-content-type-options", b"nosniff")]


def _with_headers(send: Send, extra: list[tuple[bytes, bytes]]) -> Send:
    async def sending(message) -> None:
        if message["type"] == "http.response.start":
            have = {k.lower() for k, _ in message.get("headers", [])}
            message = {**message, "headers": [*message.get("headers", []), *(h for h in extra if h[0] not in have)]}
        await send(message)
    return sending


def _counted(receive: Receive, limit: int) -> Receive:
    """`receive` that ends the request as a disconnect once more than `limit` body bytes came."""
    seen = 0

    async def receiving():
        nonlocal seen
        message = await receive()
        if message["type"] == "http.request":
            seen += len(message.get("body", b""))
            if seen > limit:
                log.warning("a request body passed %d bytes: dropped", limit)
                return {"type": "http.disconnect"}
        return message
    return receiving


class GuardMiddleware:
    """ASGI middleware in front of every HTTP request and WebSocket handshake: the OriginPolicy
    (400/403), the token (401, from the headers alone), then writes that are not JSON or not of a
    stated, bounded length (415/411/413)."""

    def __init__(self, app: ASGIApp, policy: OriginPolicy, sessions: Sessions):
        self.app = app
        self.policy = policy
        self.sessions = sessions

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        refused = self.policy.refusal(headers.get("host"), headers.get("origin"))
        method = scope.get("method", "GET")
        if refused is None and not self._authorized(method, scope["path"], headers):
            refused = "this console needs its token: open the URL it printed, or send Authorization: Bearer <token>", 401
        if refused is None and scope["type"] == "http" and method not in SAFE_METHODS:
            refused = _write_refusal(headers)
        if scope["type"] == "http":
            frames = frame_headers(scope["path"], headers.get("host", ""), scope.get("scheme", "http"))
            send = _with_headers(send, frames + COMMON_HEADERS)
        if refused is None:
            if scope["type"] == "http":
                receive = _counted(receive, MAX_BODY_BYTES)
            await self.app(scope, receive, send)
            return
        why, status = refused
        if status != 401:  # a stranger's knocking is not worth a log line each time (a flood fills logs)
            log.warning("refused %s %s: %s", scope.get("method", "WEBSOCKET"), scope.get("path"), why)
        if scope["type"] == "websocket":
            await receive()  # websocket.connect; closing before accept answers the handshake with 403
            await send({"type": "websocket.close", "code": 1008, "reason": why[:120]})
            return
        extra = {"WWW-Authenticate": "Bearer"} if status == 401 else {}
        if "content-length" in headers or "transfer-encoding" in headers:
            extra["Connection"] = "close"  # a refused upload's body is never read, not even to be thrown away
        await JSONResponse({"detail": why}, status_code=status, headers=extra)(scope, receive, send)

    def _authorized(self, method: str, path: str, headers: Headers) -> bool:
        ticket = view_ticket(path)
        if ticket is not None:
            return self.sessions.ticket_ok(ticket)
        return (method, path) in PUBLIC or self.sessions.allows(headers)
