"""The camera panel's images (app/web/camera.py) and the segmentation preview's API
(app/web/segmentation.py) on a real console: uvicorn, the simulated survey, real sockets."""

from __future__ import annotations

import asyncio
import json
import time

import cv2
import numpy as np
import pytest
import websockets

from tests.console_server import FAST, ConsoleServer, wait_for

SURVEY = ("localization_single", FAST)


def _decode(r) -> np.ndarray:
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg", (r.status_code, r.text[:200])
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.ndim == 3
    return img


def _green_px(img: np.ndarray) -> int:
    """Pixels of the used-marker outline's green (the simulated colour camera is grey, so only
    the drawing is saturated green; JPEG blurs it a little)."""
    b, g, r = (img[..., i].astype(int) for i in range(3))
    return int(((g > 170) & (r < 110) & (b < 110)).sum())


@pytest.mark.slow
def test_color_and_depth_images_with_the_markers_the_localization_used():
    with ConsoleServer(scenario=SURVEY[0], overrides=SURVEY[1]) as c:
        http = c.http
        for path in ("/api/camera/color.jpg", "/api/camera/depth.jpg", "/api/segmentation"):
            assert http.get(path).status_code == 404, path  # before the first frame
        assert http.get("/api/camera").json()["color"] is None
        assert http.post("/api/survey", json={}).status_code == 200

        def marked():  # a frame in which the localization used a marker, drawn on its image
            info = http.get("/api/camera").json()
            if info["color"] is None or not info["color"]["markers"]:
                return None
            r = http.get("/api/camera/color.jpg")
            img = _decode(r)
            return (img,) if _green_px(img) > 40 else None

        (img,) = wait_for(marked, timeout_s=240, what="a colour frame with a used marker drawn on it", period_s=0.05)
        cam = c.config.camera
        assert img.shape[1] == min(cam.preview_width_px, cam.color_width)
        wait_for(lambda: c.status()["phase"] in ("map_initialised", "failed", "aborted"), timeout_s=300,
                 what="the survey's end")
        assert c.status()["phase"] == "map_initialised", c.status()["last_error"]

        # after the survey: the last processed frames, as they were; outline iff markers were used
        info = http.get("/api/camera").json()
        r = http.get("/api/camera/color.jpg")
        assert int(r.headers["x-frame-seq"]) == info["color"]["seq"]
        assert (_green_px(_decode(r)) > 40) == bool(info["color"]["markers"])
        depth = _decode(http.get("/api/camera/depth.jpg"))
        # colourised: the floor 1.25 m down in one hue over most of the image, not grey
        hsv = cv2.cvtColor(depth, cv2.COLOR_BGR2HSV)
        assert np.median(hsv[..., 1]) > 100
        assert depth.shape[1] == min(cam.preview_width_px, cam.depth_width)
        # encoded once per frame: asking again sends the same bytes
        assert http.get("/api/camera/depth.jpg").content == http.get("/api/camera/depth.jpg").content

        # the stream: one frame per request of the client, the newest
        async def two_frames() -> list[bytes]:
            async with websockets.connect(c.url.replace("http", "ws") + "/api/camera/depth.ws", origin=c.url,
                                          additional_headers={"Authorization": f"Bearer {c.token}"}) as ws:
                await ws.send("next")
                meta = json.loads(await asyncio.wait_for(ws.recv(), 30))  # what the image shows, then the image
                assert meta["seq"] == http.get("/api/camera").json()["depth"]["seq"]
                first = await asyncio.wait_for(ws.recv(), 30)
                await ws.send("next")  # nothing new while landed: no second frame
                try:
                    second = await asyncio.wait_for(ws.recv(), 1.5)
                except asyncio.TimeoutError:
                    second = None
                return [first, second]

        first, second = asyncio.run(two_frames())
        assert first == http.get("/api/camera/depth.jpg").content and second is None


@pytest.mark.slow
def test_threshold_change_previews_on_the_landed_uavs_last_frame():
    """After the survey no depth frame comes: a threshold change still re-segments the last one."""
    with ConsoleServer(scenario=SURVEY[0], overrides=SURVEY[1]) as c:
        http = c.http
        assert http.post("/api/survey", json={}).status_code == 200
        wait_for(lambda: c.status()["phase"] in ("map_initialised", "failed", "aborted"), timeout_s=300,
                 what="the survey's end")
        before = http.get("/api/segmentation").json()
        assert not before["preview"] and before["params"]["plane_threshold_m"] == 0.02
        assert before["layers"]["ground"] > 1000
        t0 = time.monotonic()
        r = http.patch("/api/params", json={"obstacles": {"plane_threshold_m": 0.012}})
        assert r.status_code == 200, r.text
        after = wait_for(lambda: (s := http.get("/api/segmentation").json())["params"]["plane_threshold_m"] == 0.012
                         and s, timeout_s=30, what="the preview", period_s=0.02)
        delay = time.monotonic() - t0
        print(f"preview after {1000 * delay:.0f} ms (re-segmentation {after['compute_ms']} ms)")
        assert after["preview"] and after["frame_seq"] == before["frame_seq"]
        assert after["version"] > before["version"]
        assert after["layers"]["ground"] < before["layers"]["ground"]  # a tighter band around the floor
        # the delay is a figure (printed above), not a bound: within a second on an idle machine (issue 26)
        # back to the value the frame was processed with: the mission's own result again
        http.patch("/api/params", json={"obstacles": {"plane_threshold_m": 0.02}})
        back = http.get("/api/segmentation").json()
        assert not back["preview"] and back["layers"] == before["layers"]
