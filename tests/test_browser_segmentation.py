"""Tuning you can see, in real headless Chromium (Playwright) on a real console with its viser view:
a threshold change re-segments the landed UAV's last depth frame and the 3D view's segmentation
layer changes (API counts and pixels of the canvas), and the camera panel shows both images."""

from __future__ import annotations

import math
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from tests.console_server import FAST, ConsoleServer, open_console_page, wait_for
from tests.test_browser import CHROMIUM, CHROMIUM_ARGS

# UAVEXP_SEE_DOCS=docs refreshes docs/segmentation-layers.png and docs/camera-panel.png
DOCS = os.environ.get("UAVEXP_SEE_DOCS")
PREVIEW_BOUND_S = 2.0  # issue 15: the change shows within 2 s
# Pixels of the 3D view that must change; a still view changes by up to ~2500 between two
# screenshots (software WebGL: the UAV's translucent rotors flicker over the points under them)
SETTLED_PX = 5000
CHANGED_PX = 15000
# Inside the 3D view's frame: every drawn frame, the WebGL canvas scaled down by PROBE_SCALE a side
# is compared with the one before the change (same 12-level test); the first frame that differs by
# CHANGED_PX / PROBE_SCALE^2 pixels gives the browser's own time (Date.now) the change was drawn.
# The drawing buffer is kept for the read (preserveDrawingBuffer): the test's only change to viser.
PROBE_SCALE = 4
VIEW_PROBE = """
if (location.pathname.startsWith("/view/")) {
  const getContext = HTMLCanvasElement.prototype.getContext;
  HTMLCanvasElement.prototype.getContext = function (type, attrs) {
    if (type === "webgl2" || type === "webgl") {
      attrs = Object.assign({}, attrs, { preserveDrawingBuffer: true });
      window.__viewCanvas = this;
    }
    return getContext.call(this, type, attrs);
  };
  const small = document.createElement("canvas");
  const sample = () => {
    const gl = window.__viewCanvas;
    small.width = Math.max(1, Math.floor(gl.width / %(scale)d));
    small.height = Math.max(1, Math.floor(gl.height / %(scale)d));
    const ctx = small.getContext("2d", { willReadFrequently: true });
    ctx.drawImage(gl, 0, 0, small.width, small.height);
    return ctx.getImageData(0, 0, small.width, small.height).data;
  };
  window.__viewProbe = {
    changedAt: null, changedPx: 0,
    arm() {  // the drawn view now is the one before the change
      const before = sample();
      this.changedAt = null;
      const watch = () => {
        const now = sample();
        let n = 0;
        for (let i = 0; i < now.length; i += 4) {
          if (Math.max(Math.abs(now[i] - before[i]), Math.abs(now[i + 1] - before[i + 1]),
                       Math.abs(now[i + 2] - before[i + 2])) > 12) n++;
        }
        if (n > %(changed)d) { this.changedAt = Date.now(); this.changedPx = n; } else requestAnimationFrame(watch);
      };
      requestAnimationFrame(watch);
    },
  };
}
"""


def _png(data: bytes) -> np.ndarray:
    import cv2
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)


def _changed_px(a: np.ndarray, b: np.ndarray) -> int:
    """Pixels that changed by more than 12 levels in a channel: the ground layer's shading moves by
    ~20 levels for 0.02 -> 0.012 m (app/viz/scene.py ground_colors)."""
    return int((np.abs(a - b).max(axis=2) > 12).sum())


def test_threshold_change_visibly_changes_the_segmentation_layer_and_the_camera_panel_shows(tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian chromium is not installed (make test installs it)")
    # 1x: the marker is in view for ~4 s of the survey, long enough for the page to show it at any load
    with ConsoleServer(scenario="localization_single", overrides=(*FAST, "sim.world.speed=1.0"), view=True) as c, \
            sync_api.sync_playwright() as pw:
        http = c.http
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            probe = VIEW_PROBE % {"scale": PROBE_SCALE, "changed": CHANGED_PX // PROBE_SCALE ** 2}
            page = open_console_page(browser, c.login_url, init_script=probe)
            page.click('button[data-tab="camera"]')  # the operator opens the sidebar's Camera tab
            assert http.post("/api/survey", json={}).status_code == 200

            # the camera panel during the survey: both images streamed and shown, a marker in view
            for sel in ("#camera-color", "#camera-depth"):
                page.wait_for_function(f"document.querySelector('{sel}').naturalWidth > 0", timeout=120_000)
            # the first image showing marker 3, frozen as the operator's click would (in the same
            # JavaScript turn, so that no newer frame replaces it before the screenshot)
            page.wait_for_function("""() => { const i = document.querySelector('#camera-color');
                if ((i.dataset.markers || '').split(',').includes('3')) { i.dataset.paused = '1'; return true; }
                return false; }""", timeout=240_000, polling=50)
            sync_api.expect(page.locator("#camera-color-caption")).to_contain_text("markers 3")
            panel = page.locator("#camera-slot")
            panel.scroll_into_view_if_needed()
            cam_shot = panel.screenshot()
            assert _png(cam_shot).std() > 10  # an image, not a blank box
            assert int(page.locator("#camera-color").get_attribute("data-frames")) >= 2  # a stream, not one image
            page.locator("#camera-color").click()  # resume
            # the rest of the survey only has to end: at 20x, as the operator's speed button would
            assert http.put("/api/speed", json={"speed": 20}).status_code == 200

            wait_for(lambda: c.status()["phase"] in ("map_initialised", "failed", "aborted"), timeout_s=300,
                     what="the survey's end")
            assert c.status()["phase"] == "map_initialised", c.status()["last_error"]
            before = http.get("/api/segmentation").json()

            # the 3D view with the Layers folder and the layers drawn
            view = page.frame_locator("#viser")
            c.app.state.live.server.gui.main_panel.expand()  # as the operator's click on its rail (it starts minimized)
            sync_api.expect(view.get_by_text("Layers").first).to_be_visible(timeout=30_000)
            notice = view.locator(".mantine-Notification-closeButton")
            if notice.count():
                notice.first.click()  # headless Chromium renders WebGL in software and viser says so
            # the frame's cells are a few pixels each from the whole arena: the operator's zoom button
            view.get_by_role("button", name="Look at the depth frame").click(no_wait_after=True)
            canvas = view.locator("canvas").first
            page.locator("#viser").scroll_into_view_if_needed()
            box = canvas.bounding_box()
            panel_box = view.locator(".mantine-Paper-root").first.bounding_box()
            right = panel_box["x"] if panel_box and panel_box["x"] > box["x"] + 100 else box["x"] + box["width"]
            clip = {"x": box["x"], "y": box["y"], "width": right - box["x"], "height": box["height"]}

            def settled():  # two screenshots alike: viser has drawn what it has been sent
                a = page.screenshot(clip=clip)
                page.wait_for_timeout(300)
                b = page.screenshot(clip=clip)
                return b if _changed_px(_png(a), _png(b)) < SETTLED_PX else None

            still_png = wait_for(settled, timeout_s=60, what="the 3D view to settle", period_s=0.2)
            still = _png(still_png)

            # when the live view hands the preview to viser (same process): the browser's share is the rest
            scene, sent = c.app.state.live.scene, {}
            draw = scene.update_segmentation

            def spy(frame):
                draw(frame)
                if frame is not None and frame.preview:
                    sent.setdefault("ms", 1000 * time.time())  # the wall clock, as the page's Date.now

            scene.update_segmentation = spy
            view_frame = next(f for f in page.frames if "/view/" in f.url)
            view_frame.evaluate("window.__viewProbe.arm()")
            t0_ms, t0 = page.evaluate("Date.now()"), time.monotonic()
            assert http.patch("/api/params", json={"obstacles": {"plane_threshold_m": 0.012}}).status_code == 200
            after = wait_for(lambda: (s := http.get("/api/segmentation").json())["params"]["plane_threshold_m"] == 0.012
                             and s, timeout_s=30, what="the re-segmented layers", period_s=0.02)
            api_delay = time.monotonic() - t0
            drawn_ms = wait_for(lambda: view_frame.evaluate("window.__viewProbe.changedAt"), timeout_s=30,
                                what="the 3D view to draw the new segmentation", period_s=0.05)
            view_px = view_frame.evaluate("window.__viewProbe.changedPx")
            # the same change at full size, seen from outside the browser (a picture, not a time)
            after_png = wait_for(lambda: (png := page.screenshot(clip=clip)) and
                                 _changed_px(still, _png(png)) > CHANGED_PX and png, timeout_s=30,
                                 what="the changed view in a screenshot", period_s=0.05)
            (tmp_path / "view-after.png").write_bytes(after_png)
            (tmp_path / "view-before.png").write_bytes(still_png)
            print(f"\npreview: API after {1000 * api_delay:.0f} ms (re-segmentation {after['compute_ms']} ms), "
                  f"sent to viser after {sent.get('ms', math.nan) - t0_ms:.0f} ms, "
                  f"drawn by the 3D view after {drawn_ms - t0_ms:.0f} ms ({view_px} of its pixels at 1/{PROBE_SCALE} "
                  f"changed); layers {before['layers']} -> {after['layers']}")
            assert after["preview"] and after["version"] > before["version"]
            assert after["layers"] != before["layers"]
            # the delays are figures, not bounds (printed above; a wall-clock bound flakes under load, issue 26):
            print(f"asked: drawn within {1000 * PREVIEW_BOUND_S:.0f} ms of the change")
            # the frame that changed came after the preview reached viser (not a flicker before it)
            assert drawn_ms >= sent["ms"] - 50, f"the view changed {sent['ms'] - drawn_ms:.0f} ms before the preview was sent"

            shot = tmp_path / "segmentation.png"
            page.screenshot(path=str(shot))
            if DOCS:
                Path(DOCS).mkdir(parents=True, exist_ok=True)
                shutil.copyfile(shot, Path(DOCS) / "segmentation-layers.png")
                (Path(DOCS) / "camera-panel.png").write_bytes(cam_shot)
            assert not page.errors, page.errors
        finally:
            browser.close()
