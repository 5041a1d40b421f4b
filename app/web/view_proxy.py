"""The 3D view through the API server: GET /view/<ticket>/... forwards viser's page, WS
/view/<ticket> its WebSocket; GET /api/view gives this session's ticket.

viser listens on loopback only and has no token check of its own, and any local user can reach a
loopback port, so viser answers only requests that carry this server's per-process proxy secret
(app/viz/panel.py guarded_handshake), and the page reaches the 3D view here, behind the console's
guard (Host, Origin, and the view ticket in the path: app/web/auth.py says why a ticket).

The page frames the view from another origin, so a click in the view takes the keyboard focus
where the page's keydown handler never hears it: the viser page this proxy forwards carries a small
script (KEYS_SCRIPT) that posts the console's shortcut keys (Space is the emergency stop) and the
state of viser's WebSocket to the page, and to the page's origin only (the sibling loopback name,
same port: app/web/guard.py sibling). static/app.js takes them only from the view frame's origin.
"""

from __future__ import annotations

import asyncio
import json
import logging

import httpx
import websockets
from fastapi import APIRouter, HTTPException, Request, WebSocket
from fastapi.responses import Response
from pydantic import BaseModel, Field
from starlette.websockets import WebSocketDisconnect

from app.viz.panel import PROXY_HEADER
from app.web.guard import sibling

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


# Runs first in the viser page (a classic script at the top of <head>, before viser's module). Keys
# typed in viser's own fields stay there; Space never clicks a focused viser button (the stop's key).
KEYS_SCRIPT = """(() => {
  "use strict";
  const consoleOrigin = %s;
  const keys = new Set(["h", "H", "p", "P", "1", "2", "3", "4", "5", "?"]);
  const typing = (t) => t instanceof HTMLElement
    && (t.isContentEditable || ["INPUT", "SELECT", "TEXTAREA"].includes(t.tagName));
  const post = (msg) => { try { window.parent.postMessage({ uavexp: 1, ...msg }, consoleOrigin); } catch (_) {} };
  const isSpace = (ev) => ev.key === " " || ev.code === "Space";
  addEventListener("keydown", (ev) => {
    if (ev.ctrlKey || ev.metaKey || ev.altKey || typing(ev.target)) return;
    if (isSpace(ev)) { ev.preventDefault(); ev.stopImmediatePropagation(); }
    else if (!keys.has(ev.key)) return;
    post({ type: "key", key: isSpace(ev) ? " " : ev.key, code: ev.code, repeat: ev.repeat });
  }, true);
  addEventListener("keyup", (ev) => {
    if (isSpace(ev) && !typing(ev.target)) { ev.preventDefault(); ev.stopImmediatePropagation(); }
  }, true);
  // viser's link to its server, which the page shows (the view is stale while it is down): viser
  // keeps its WebSocket in a worker that says {type: "connected"} and {type: "closed"}; a viser
  // without the worker opens it here
  const link = (state) => post({ type: "view", state });
  const NativeWorker = window.Worker;
  if (NativeWorker) {
    window.Worker = class extends NativeWorker {
      constructor(...args) {
        super(...args);
        this.addEventListener("message", (ev) => {
          const type = ev.data && ev.data.type;
          if (type === "connected") link("open");
          else if (type === "closed") link("closed");
        });
      }
    };
  }
  const NativeSocket = window.WebSocket;
  window.WebSocket = class extends NativeSocket {
    constructor(...args) {
      super(...args);
      this.addEventListener("open", () => link("open"));
      this.addEventListener("close", () => link("closed"));
    }
  };
})();"""


def with_keys_script(html: bytes, console_origin: str) -> bytes:
    """viser's HTML page with KEYS_SCRIPT first in its <head> (posting to `console_origin` only)."""
    # json.dumps: a quoted JS string; "</" escaped so that no Host header can close the script early
    script = KEYS_SCRIPT % json.dumps(console_origin).replace("</", "<\\/")
    tag = f"<script>{script}</script>".encode()
    head = html.find(b"<head>")
    at = head + len(b"<head>") if head >= 0 else 0
    return html[:at] + tag + html[at:]


@router.get("/view/{ticket}/{path:path}")
async def view_page(ticket: str, path: str, request: Request) -> Response:
    port = _port(request.app)
    async with httpx.AsyncClient(timeout=30.0) as client:
        r = await client.get(f"http://127.0.0.1:{port}/{path}", params=request.query_params,
                             headers={PROXY_HEADER: request.app.state.view_secret})
    headers = {k: v for k, v in r.headers.items() if k.lower() in ("content-type", "cache-control")}
    body = r.content
    if r.status_code == 200 and r.headers.get("content-type", "").lower().startswith("text/html"):
        body = with_keys_script(body, f"{request.url.scheme}://{sibling(request.headers.get('host', ''))}")
    return Response(body, status_code=r.status_code, headers=headers)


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
