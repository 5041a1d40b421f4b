"""Who may use the console: the operator's token, on loopback too (the Jupyter Server model).

Another local user is not the operator, and a browser page of another site is not either, so every
route and WebSocket needs the token: `Authorization: Bearer <token>` from a script, or the session
cookie a browser gets from the printed `/?token=...` URL (or the login page). The cookie holds no
token: it is `<expiry>.<nonce>.<HMAC>`, HttpOnly and SameSite=Strict, under a key drawn from the
token and a cookie secret kept beside the token file (0600, as Jupyter keeps its cookie secret), so
it outlives a restart of the console (an operator mid-mission is not sent to the login form), it
expires (`server.session_hours`), ends with `POST /api/session/logout` (remembered across restarts
too), and ends for every browser when the token changes.

The 3D view is framed from the machine's other loopback name (another site, so Chromium renders it
in a process of its own and its WebGL never holds up the page's stop button); no cookie of this
site goes there, so its URL carries a view ticket instead: `/view/<ticket>/`, bound to the session
that asked for it (it ends with it) and good for nothing but the 3D view.

The token is `server.token`, else `UAVEXP_TOKEN`, else the one in `$XDG_RUNTIME_DIR/uavexp/token`
(0600, this user's), generated there on first use, so a restarted console keeps its URL and a
user's scripts read the token where `make run` said it is.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import json
import logging
import os
import secrets
import stat
import time
from pathlib import Path

from starlette.datastructures import Headers
from starlette.requests import cookie_parser

from app.config import ServerConfig

log = logging.getLogger(__name__)

COOKIE = "uavexp_session"
TOKEN_ENV = "UAVEXP_TOKEN"
MAX_REVOKED = 4096  # logged-out sessions remembered until they expire; past that the cookie secret rotates


def is_loopback(host: str) -> bool:
    """A listen address only this machine reaches."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def token_path() -> Path:
    base = Path(os.environ.get("XDG_RUNTIME_DIR") or Path.home() / ".cache")
    return base / "uavexp" / "token"


def _read_own(path: Path) -> str | None:
    """The token in `path` if it is a regular file of this user's that no one else can read."""
    try:
        st = path.stat()
    except OSError:
        return None
    if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        log.warning("ignoring %s: it must be a file of this user's with mode 0600", path)
        return None
    text = path.read_text().strip()
    return text or None


def write_token(token: str, path: Path) -> Path:
    """Keep a generated token (or the cookie secret) where only this user can read it (never in a
    log line); written aside and renamed, so a reader never sees half of it."""
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    aside = path.with_name(f".{path.name}.{secrets.token_hex(4)}")
    fd = os.open(aside, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    os.replace(aside, path)
    return path


def resolve_token(server: ServerConfig) -> tuple[str, str]:
    """(token, where it came from): the configured one, the environment's, or the token file's."""
    if server.token:
        return server.token, "server.token"
    if os.environ.get(TOKEN_ENV):
        return os.environ[TOKEN_ENV], TOKEN_ENV
    path = token_path()
    token = _read_own(path)
    if token is None:
        token = secrets.token_urlsafe(24)
        write_token(token, path)
    return token, str(path)


class Sessions:
    """The token check and the browsers' session cookies."""

    def __init__(self, token: str, *, hours: float, secure: bool, keep: Path | None = None):
        """`keep`: the folder of the cookie secret and of the logged-out sessions (None: this
        process alone, sessions end with it)."""
        if not token:
            raise ValueError("server.token: an empty token would open the console to anyone")
        self._token = token.encode()
        self.max_age_s = int(hours * 3600)
        self.secure = secure  # served over TLS: the cookie never travels in clear
        self._keep = keep
        self._key = self._session_key(rotate=False)
        self._revoked: dict[str, float] = self._read_revoked()  # nonce -> expiry [unix s]

    def _session_key(self, *, rotate: bool) -> bytes:
        # bound to the token: another console of this user, on another token, takes none of these cookies
        if self._keep is None:
            return secrets.token_bytes(32)
        path = self._keep / "cookie_secret"
        secret = None if rotate else _read_own(path)
        if secret is None:
            secret = secrets.token_hex(32)
            write_token(secret, path)
        return hmac.new(secret.encode(), self._token, hashlib.sha256).digest()

    def _revoked_path(self) -> Path | None:
        tag = hashlib.sha256(self._key).hexdigest()[:16]  # one file per key: no other console's nonces
        return None if self._keep is None else self._keep / f"revoked-{tag}.json"

    def _read_revoked(self) -> dict[str, float]:
        path = self._revoked_path()
        text = None if path is None else _read_own(path)
        try:
            kept = json.loads(text) if text else {}
        except ValueError:
            log.warning("ignoring %s: not the logged-out sessions' JSON", path)
            return {}
        now = time.time()
        return {str(n): float(e) for n, e in kept.items() if isinstance(e, (int, float)) and e >= now}

    def token_ok(self, given: str | None) -> bool:
        return given is not None and secrets.compare_digest(given.encode(), self._token)

    def _mac(self, purpose: str, expiry: int, nonce: str) -> str:
        return hmac.new(self._key, f"{purpose}.{expiry}.{nonce}".encode(), hashlib.sha256).hexdigest()

    def _credential(self, purpose: str, expiry: int, nonce: str) -> str:
        return f"{expiry}.{nonce}.{self._mac(purpose, expiry, nonce)}"

    def issue(self) -> str:
        return self._credential("session", int(time.time()) + self.max_age_s, secrets.token_urlsafe(12))

    def view_ticket(self, headers: Headers) -> str:
        """A ticket for the 3D view, bound to the caller's session (a bearer caller gets one of its own)."""
        session = self._parse(cookie_parser(headers.get("cookie", "")).get(COOKIE))
        expiry, nonce = session or (int(time.time()) + self.max_age_s, secrets.token_urlsafe(12))
        return self._credential("view", expiry, nonce)

    def ticket_ok(self, ticket: str | None) -> bool:
        return self._parse(ticket, "view") is not None

    def _parse(self, value: str | None, purpose: str = "session") -> tuple[int, str] | None:
        """(expiry, nonce) of a credential this process issued and has not seen logged out, else None."""
        parts = (value or "").split(".")
        if len(parts) != 3 or not parts[0].isdigit():
            return None
        expiry, nonce, mac = int(parts[0]), parts[1], parts[2]
        if not secrets.compare_digest(mac.encode(), self._mac(purpose, expiry, nonce).encode()):
            return None
        if expiry < time.time() or nonce in self._revoked:
            return None
        return expiry, nonce

    def cookie_ok(self, value: str | None) -> bool:
        return self._parse(value) is not None

    def revoke(self, value: str | None) -> None:
        parsed = self._parse(value)
        if parsed is None:
            return
        now = time.time()
        self._revoked = {n: e for n, e in self._revoked.items() if e >= now}
        if len(self._revoked) >= MAX_REVOKED:  # bounded: every browser logs in again, none stays open
            self._key, self._revoked = self._session_key(rotate=True), {}
            return
        self._revoked[parsed[1]] = float(parsed[0])
        path = self._revoked_path()
        if path is not None:
            write_token(json.dumps(self._revoked), path)

    def allows(self, headers: Headers) -> bool:
        """A request (or WebSocket handshake) from the operator: the bearer token or a live cookie."""
        scheme, _, credentials = headers.get("authorization", "").partition(" ")
        if scheme.lower() == "bearer" and self.token_ok(credentials.strip()):
            return True
        return self.cookie_ok(cookie_parser(headers.get("cookie", "")).get(COOKIE))

    def set_cookie(self, response) -> None:
        response.set_cookie(COOKIE, self.issue(), max_age=self.max_age_s, httponly=True, samesite="strict",
                            secure=self.secure, path="/")

