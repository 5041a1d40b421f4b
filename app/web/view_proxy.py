"""The 3D view through the API server, for a console exposed beyond loopback.

viser listens on loopback only and has no token check of its own, so an operator on another
machine reaches it here: GET /viser/... forwards its page, WS /viser its WebSocket, both behind the
console's Host/Origin guard (app/web/guard.py) and its token. Neither an iframe nor a browser
WebSocket can send `Authorization`, so POST /api/session (with the bearer token) sets an HttpOnly,
SameSite=Strict cookie holding a value derived from the token, never the token itself.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import logging
import secrets

import httpx
import websockets
from fastapi import APIRouter, HTTPException, Request, WebSocket
from fastapi.responses import Response
from starlette.websockets import WebSocketDisconnect

log = logging.getLogger(__name__)

COOKIE = "uavexp_view"
router = APIRouter(include_in_schema=False)


def view_cookie(token: str) -> str:
    """The cookie value that opens the 3D view: an HMAC of the token (the token never leaves the page)."""
    return hmac.new(token.encode(), b"uavexp 3D view", hashlib.sha256).hexdigest()


def _allowed(app, cookies: dict[str, str]) -> bool:
    token = app.state.token
    if token is None:  # loopback console: open, like its other routes
        return True
    got = cookies.get(COOKIE, "")
    return bool(token) and secrets.compare_digest(got.encode(), view_cookie(token).encode())


def _port(app) -> int:
    live = app.state.live
    if live is None:
        raise HTTPException(404, "the 3D view is off")
    return live.port


@router.get("/viser/{path:path}")
async def view_page(path: str, request: Request) -> Response:
    if not _allowed(request.app, request.cookies):
        raise HTTPException(401, "the 3D view needs the console's token: POST /api/session with it first")
    port = _port(request.app)
    async with httpx.AsyncClient(timeout=30.0) as client:
        r = await client.get(f"http://127.0.0.1:{port}/{path}", params=request.query_params)
    headers = {k: v for k, v in r.headers.items() if k.lower() in ("content-type", "cache-control")}
    return Response(r.content, status_code=r.status_code, headers=headers)


@router.websocket("/viser")
async def view_socket(ws: WebSocket) -> None:
    if not _allowed(ws.app, ws.cookies):
        await ws.close(code=1008, reason="the 3D view needs the console's token")
        return
    port = ws.app.state.live.port if ws.app.state.live is not None else None
    if port is None:
        await ws.close(code=1011, reason="the 3D view is off")
        return
    protocols = ws.scope.get("subprotocols") or []
    # loopback upstream, introduced with viser's own origin (which its handshake guard accepts)
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=protocols, origin=f"http://127.0.0.1:{port}",
                                  max_size=None, compression=None, open_timeout=30) as upstream:
        await ws.accept(subprotocol=upstream.subprotocol)
        await _pump(ws, upstream)


async def _pump(ws: WebSocket, upstream) -> None:
    """Both directions until either side closes."""

    async def down() -> None:
        async for msg in upstream:
            await (ws.send_bytes(msg) if isinstance(msg, bytes) else ws.send_text(msg))

    async def up() -> None:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            await upstream.send(msg["bytes"] if msg.get("bytes") is not None else msg["text"])

    tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    except (WebSocketDisconnect, websockets.ConnectionClosed):
        pass
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
