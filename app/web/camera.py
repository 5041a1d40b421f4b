"""What the UAV sees, for the console's camera panel (issue 15, section 5): the latest colour frame
with the markers the localization detected in it (outlines and ids drawn on the very detections
it used, no second detection), and the latest depth frame, colourised.

The mission only keeps references to its last processed frames (its snapshot's `latest_color`,
`latest_depth`); the JPEG is made here, on request, at most once per frame and kind,
scaled to `[camera] preview_width_px`: frames nobody watches cost the mission nothing.

    GET /api/camera            what is there (sequence numbers, stamps, marker ids), and the stream rate
    GET /api/camera/color.jpg  latest colour frame, markers drawn (404 before the first frame)
    GET /api/camera/depth.jpg  latest depth frame, colour map over [preview_depth_min_m, preview_depth_max_m]
    WS  /api/camera/color.ws, /api/camera/depth.ws
        the client sends any text message when it has shown the previous image ("next"); the
        server answers with the newest frame as soon as there is one it has not sent, at most
        `[camera] preview_hz` per second: a JSON text message (seq, stamp_s, for colour the
        marker ids used and rejected), then the binary JPEG. A slow browser is sent fewer
        frames, never a queue of stale ones.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np
from fastapi import APIRouter, HTTPException, Request, Response, WebSocket, WebSocketDisconnect

from app.config import CameraConfig
from app.interfaces import ColorImage

if TYPE_CHECKING:  # the console's type alone: the routes reach it through app.state
    from app.console import Console
from pipeline.images import colorize_depth, fit_width
from pipeline.markers import FrameDetections
from pipeline.segmentation import LatestDepth

log = logging.getLogger(__name__)

router = APIRouter(prefix="/api/camera", tags=["camera"])

Kind = Literal["color", "depth"]
Frame = tuple[ColorImage, FrameDetections] | LatestDepth  # the snapshot's latest_color or latest_depth
ACCEPTED_BGR = (0, 255, 0)  # outline of a marker the localization used (OpenCV's default green)
REJECTED_BGR = (0, 0, 255)  # decoded but not used (border, oblique, ambiguous...): red
ID_BGR = (255, 0, 0)
JPEG_QUALITY = 80


class CameraPreview:
    """JPEGs of a mission's latest frames, encoded at most once per frame (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cache: dict[str, tuple[object, int, bytes]] = {}  # kind -> (source, seq, jpeg)

    @staticmethod
    def source(console: Console, kind: Kind) -> Frame | None:
        """The mission's latest frame of `kind` (an object whose identity changes per frame), or
        None, from its published snapshot (it waits for nothing)."""
        snapshot = console.view()
        return snapshot.latest_color if kind == "color" else snapshot.latest_depth

    def jpeg(self, src: Frame, kind: Kind, cam: CameraConfig) -> tuple[int, bytes]:
        """(frame seq, JPEG bytes) of the frame `src` of `kind` (from `source`)."""
        with self._lock:
            hit = self._cache.get(kind)
            if hit is not None and hit[0] is src:
                return hit[1], hit[2]
        if kind == "color":
            frame, dets = src
            seq, img = frame.seq, draw_markers(frame.image, dets, width_px=cam.preview_width_px)
        else:
            seq, img = src.seq, colorize_depth(src.frame.depth, min_m=cam.preview_depth_min_m,
                                               max_m=cam.preview_depth_max_m, width_px=cam.preview_width_px)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise RuntimeError(f"JPEG encoding of the {kind} frame failed")
        with self._lock:
            self._cache[kind] = (src, seq, buf.tobytes())
        return seq, buf.tobytes()


def draw_markers(image: np.ndarray, dets, *, width_px: int) -> np.ndarray:
    """BGR (h, w, 3) of a grey or BGR frame scaled to `width_px`, with `dets` (a FrameDetections:
    what the localization was given) drawn: used markers green with their ids, rejected red.
    Scaled first and the corners with it, so the outlines stay one crisp pixel wide."""
    img, s = fit_width(image, width_px)
    img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()
    for items, colour in ((dets.detections, ACCEPTED_BGR), (dets.rejected, REJECTED_BGR)):
        if items:
            corners = [np.asarray(d.corners, np.float32).reshape(1, 4, 2) * s for d in items]
            ids = np.array([[d.marker_id] for d in items], np.int32)
            cv2.aruco.drawDetectedMarkers(img, corners, ids, borderColor=colour)
    return img


def _preview(app) -> CameraPreview:
    """The app's CameraPreview (made on first use: nothing heavy happens at import)."""
    p = getattr(app.state, "camera_preview", None)
    if p is None:
        p = app.state.camera_preview = CameraPreview()
    return p


def _jpeg_response(request: Request, kind: Kind) -> Response:
    console = request.app.state.console
    mission = console.mission
    preview = _preview(request.app)
    src = preview.source(console, kind)
    if src is None:
        raise HTTPException(404, f"no {kind} frame yet: frames are processed from half the survey height up")
    seq, jpeg = preview.jpeg(src, kind, mission.config.camera)
    return Response(jpeg, media_type="image/jpeg", headers={"Cache-Control": "no-store", "X-Frame-Seq": str(seq)})


def _meta(src, kind: Kind) -> dict:
    """The frame's sequence number and stamp, and for colour the marker ids used and rejected."""
    if kind == "depth":
        return {"seq": src.seq, "stamp_s": round(src.frame.stamp_s, 3)}
    frame, dets = src
    return {"seq": frame.seq, "stamp_s": round(frame.stamp_s, 3),
            "markers": sorted(d.marker_id for d in dets.detections),
            "rejected": sorted(r.marker_id for r in dets.rejected)}


@router.get("", summary="The latest camera frames the mission processed: sequence numbers, stamps, marker ids")
def camera_info(request: Request) -> dict:
    console = request.app.state.console
    cam = console.mission.config.camera
    snapshot = console.view()
    color, depth = snapshot.latest_color, snapshot.latest_depth
    return {"preview_hz": cam.preview_hz, "preview_width_px": cam.preview_width_px,
            "depth_range_m": [cam.preview_depth_min_m, cam.preview_depth_max_m],
            "color": None if color is None else _meta(color, "color"),
            "depth": None if depth is None else _meta(depth, "depth")}


@router.get("/color.jpg", response_class=Response, responses={200: {"content": {"image/jpeg": {}}}, 404: {}},
            summary="Latest colour frame, JPEG, with the detected markers and their ids drawn")
def color_jpg(request: Request) -> Response:
    return _jpeg_response(request, "color")


@router.get("/depth.jpg", response_class=Response, responses={200: {"content": {"image/jpeg": {}}}, 404: {}},
            summary="Latest depth frame, JPEG, colourised over [camera.preview_depth_min_m, preview_depth_max_m]")
def depth_jpg(request: Request) -> Response:
    return _jpeg_response(request, "depth")


async def _wait_or_close(ws: WebSocket, seconds: float) -> None:
    """Wait `seconds`, reading the socket meanwhile, so that a close by the client or by the server's
    shutdown ends the stream at once: a landed UAV brings no new frame, and a handler that never reads
    again kept uvicorn's shutdown (and its console's mission thread) waiting for ever."""
    with contextlib.suppress(asyncio.TimeoutError):
        await asyncio.wait_for(ws.receive_text(), timeout=seconds)


async def _stream(ws: WebSocket, kind: Kind) -> None:
    await ws.accept()
    preview = _preview(ws.app)
    sent_src, sent_at = None, -float("inf")
    try:
        while True:
            await ws.receive_text()  # the client has shown the previous image: backpressure
            while True:
                console = ws.app.state.console
                mission = console.mission
                period = 1.0 / mission.config.camera.preview_hz
                wait = sent_at + period - time.monotonic()
                if wait > 0:
                    await _wait_or_close(ws, wait)
                src = preview.source(console, kind)  # the published one: no wait
                if src is not None and src is not sent_src:
                    _, jpeg = await asyncio.to_thread(preview.jpeg, src, kind, mission.config.camera)
                    await ws.send_json(_meta(src, kind))  # what the image that follows shows
                    await ws.send_bytes(jpeg)
                    sent_src, sent_at = src, time.monotonic()
                    break
                await _wait_or_close(ws, period)  # nothing new yet (idle, landed, before the survey)
    except (WebSocketDisconnect, RuntimeError):
        pass


@router.websocket("/color.ws")
async def color_ws(ws: WebSocket) -> None:
    """Colour frames as binary JPEG messages, one per text message the client sends (see module doc)."""
    await _stream(ws, "color")


@router.websocket("/depth.ws")
async def depth_ws(ws: WebSocket) -> None:
    """Depth frames as binary JPEG messages, one per text message the client sends (see module doc)."""
    await _stream(ws, "depth")
