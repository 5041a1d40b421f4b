"""The 3D view through the API server: GET /view/<ticket>/... forwards viser's page, WS
/view/<ticket> its WebSocket; GET /api/view gives this session's ticket.

viser listens on loopback only and has no token check of its own, and any local user can reach a
loopback port, so viser answers only requests that carry this server's per-process proxy secret
(app/viz/panel.py guarded_handshake), and the page reaches the 3D view here, behind the console's
guard (Host, Origin, and the view ticket in the path: app/web/auth.py says why a ticket).
"""

from __future__ import annotations

import asyncio
import logging

import httpx
import websockets
from fastapi import APIRouter, HTTPException, Request, WebSocket
from fastapi.responses import Response
from pydantic import BaseModel, Field
from starlette.websockets import WebSocketDisconnect

from app.viz.panel import PROXY_HEADER

log = logging.getLogger(__name__)

router = APIRouter(include_in_schema=False)
api = APIRouter(prefix="/api", tags=["status"])


class ViewPath(BaseModel):
    path: str = Field(description="the 3D view's path on this server, valid while this session is")


@api.get("/view", response_model=ViewPath, summary="Where this session opens the 3D view (404 when it is off)")
async def get_view(request: Request) -> ViewPath:
    _port(request.app)
    return ViewPath(path=f"/view/{request.app.state.sessions.view_ticket(request.headers)}/")


def _port(app) -> int:
    live = app.state.live
    if live is None:
        raise HTTPException(404, "the 3D view is off")
    return live.port


@router.get("/view/{ticket}/{path:path}")
async def view_page(ticket: str, path: str, request: Request) -> Response:
    port = _port(request.app)
    async with httpx.AsyncClient(timeout=30.0) as client:
        r = await client.get(f"http://127.0.0.1:{port}/{path}", params=request.query_params,
                             headers={PROXY_HEADER: request.app.state.view_secret})
    headers = {k: v for k, v in r.headers.items() if k.lower() in ("content-type", "cache-control")}
    return Response(r.content, status_code=r.status_code, headers=headers)


@router.websocket("/view/{ticket}")
@router.websocket("/view/{ticket}/")
async def view_socket(ws: WebSocket, ticket: str) -> None:
    port = ws.app.state.live.port if ws.app.state.live is not None else None
    if port is None:
        await ws.close(code=1011, reason="the 3D view is off")
        return
    protocols = ws.scope.get("subprotocols") or []
    # loopback upstream, introduced with viser's own origin (which its handshake guard accepts)
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=protocols, origin=f"http://127.0.0.1:{port}",
                                  additional_headers={PROXY_HEADER: ws.app.state.view_secret}, max_size=None, compression=None, open_timeout=30) as upstream:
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
