"""The watch as the operator sees it (issue 24), in real headless Chromium on a real console: the
Mission tab says what the watching UAV does and for whom, and the 3D view holds each UGV's 2-sigma
position ellipse (its size the belief's covariance in /api/status) and the line from the UAV down
to its target. The 3D view is read from what the page received: viser's WebSocket frames to the
page's frame, decoded as its client decodes them (tests/viser_frames.py).

Every wait is a condition with a generous timeout, never a wall-clock duration."""

from __future__ import annotations

import math
import os
import re

import numpy as np
import pytest

from app.viz.scene import LIVE_Z_M, UNCERTAINTY_RGB, WATCH_RGB
from tests import test_browser_stop
from tests.console_server import FAST, ConsoleServer, open_console_page, wait_for
from tests.test_browser import drop_webgl_notice, keep_screenshot
from tests.test_browser_stop import expect
from tests.viser_frames import SceneState

browser = test_browser_stop.browser  # the module's Chromium (a fixture of the same name)
# UAVEXP_WATCH_SCREENSHOT=PATH keeps the screenshot taken during the watch
SCREENSHOT_COPY = os.environ.get("UAVEXP_WATCH_SCREENSHOT")

# the watch at once (no minimum uncertainty to wait for), a quick survey and transit; the UGVs at a
# third of their speed so that the exploration outlasts a few looks
WATCH = ("uav.watch=true", "uav.watch_min_sigma_m=0.0", "uav.transit_speed_mps=0.4", "planning.max_linear_mps=0.08")
UGVS = ("robot_1", "robot_2")
MM = 1e-3


@pytest.fixture(scope="module")
def console():
    with ConsoleServer(scenario="full_two_ugvs", overrides=FAST + WATCH, view=True) as c:
        yield c


def _ellipse_of(status: dict, name: str) -> tuple[float, float, float, float]:
    """(x, y, semi-major, semi-minor) of a UGV's 2-sigma ellipse from /api/status's belief."""
    (u,) = [u for u in status["ugvs"] if u["name"] == name]
    w = np.linalg.eigvalsh(np.asarray(u["belief_covariance"], float)[:2, :2])
    return u["belief"][0], u["belief"][1], 2 * math.sqrt(max(w[1], 0.0)), 2 * math.sqrt(max(w[0], 0.0))


def _drawn_ellipse(scene: SceneState, name: str) -> tuple[float, float, float, float]:
    """(x, y, semi-major, semi-minor) of a UGV's ring of segments, closed, at the robots' top."""
    node = f"/uncertainty/{name}"
    segments = scene.in_map(node, scene.segments(node).reshape(-1, 3)).reshape(-1, 2, 3)
    assert np.allclose(segments[:, :, 2], LIVE_Z_M, atol=1e-6), segments[:, :, 2]
    assert np.allclose(segments[1:, 0], segments[:-1, 1]) and np.allclose(segments[0, 0], segments[-1, 1], atol=1e-6)
    ring = segments[:, 0, :2]
    centre = ring.mean(axis=0)
    r = np.linalg.norm(ring - centre, axis=1)
    return centre[0], centre[1], r.max(), r.min()


def test_the_watch_shows_its_target_and_each_ugvs_ellipse_as_the_belief_says(browser, console, tmp_path):
    c = console
    scene = SceneState()

    def on_socket(ws):
        if "/view/" in ws.url:  # the 3D view's viser socket, through the console's proxy
            ws.on("framereceived", scene.add)

    page = open_console_page(browser, c.login_url, width=1600, height=950, on_websocket=on_socket)
    page.set_default_timeout(240_000)
    expect(page.frame_locator("#viser").locator("canvas").first).to_be_attached()
    assert page.locator("#watch").is_visible()  # the mission has a watch: said before it flies
    expect(page.locator("#watch")).to_contain_text("watch: off")

    assert c.http.post("/api/survey", json={}).status_code == 200
    s = wait_for(lambda: (st := c.status())["phase"] != "survey" and st, timeout_s=300, what="the survey's end")
    assert s["phase"] == "map_initialised", s["last_error"]
    expect(page.locator("#watch")).to_contain_text("watch: waiting in the air")  # the survey ended in a hover
    assert c.http.post("/api/explore", json={}).status_code == 200
    wait_for(lambda: c.status()["watch"]["target"], timeout_s=120, what="the watch's first look")
    # at the operator's 1x the looks last long enough to be read and drawn
    assert c.http.put("/api/speed", json={"speed": 1.0}).status_code == 200

    def looking():
        """The page says the look /api/status has (phase and target), and the 3D view holds both
        ellipses and the line: (status, page text) then."""
        st = c.status()
        w = st["watch"]
        text = page.locator("#watch").text_content()  # a Playwright call: the frames' events arrive meanwhile
        drawn = all(scene.segments(f"/uncertainty/{n}") is not None for n in UGVS)
        return (w["phase"] == "looking" and f"looking at {w['target']}" in text and drawn
                and scene.segments("/uav/watch_target") is not None and (st, text))

    s, text = wait_for(looking, timeout_s=120, what="the page and the 3D view to show a look")
    assert s["phase"] == "exploration" and re.search(r"leg \d+ · fixes \d+ accepted, \d+ rejected", text), text
    target = s["watch"]["target"]
    assert target in UGVS and page.locator("#watch").get_attribute("title")  # why this look: in the tooltip

    # the target's ellipse in the watch's colour, the other's in the uncertainty colour
    for n in UGVS:
        want = WATCH_RGB if n == target else UNCERTAINTY_RGB
        assert (scene.colors(f"/uncertainty/{n}") == want).all(), (n, target)

    # the line: from the UAV (its child: its top is where the client draws the UAV) down to the
    # target's believed position, at the robot's top where its ellipse is
    def line_ok():
        st = c.status()
        seg = scene.segments("/uav/watch_target")
        page.evaluate("0")
        if st["watch"]["phase"] != "looking" or st["watch"]["target"] != target or seg is None or len(seg) != 1:
            return False
        x, y, _, _ = _ellipse_of(st, target)
        top, bottom = scene.in_map("/uav", seg[0])
        uav = np.array(st["uav"]["position"], float)
        return (np.allclose(seg[0, 0], 0.0) and np.linalg.norm(top - uav) < 0.05
                and np.hypot(bottom[0] - x, bottom[1] - y) < 0.01 and bottom[2] == pytest.approx(LIVE_Z_M, abs=1e-3)
                and (top, bottom, st))

    top, bottom, st = wait_for(line_ok, timeout_s=60, what="the line from the UAV to its target as the status has them")
    assert top[2] == pytest.approx(st["uav"]["altitude_m"], abs=0.05)
    expect(page.locator(".view[data-link=open]")).to_be_attached()  # the 3D view is live, not an old picture

    drop_webgl_notice(page)
    keep_screenshot(page, tmp_path / "watch.png", SCREENSHOT_COPY)

    # each ellipse's size and centre follow the belief: the drawn one lies between the status read
    # just before and just after it (the belief moves while the UGVs drive and fixes land), within
    # the millimetre the scene redraws at
    def sized(n: str):
        page.evaluate("0")  # the frames that arrived meanwhile are in the scene state
        before = _ellipse_of(c.status(), n)
        drawn = _drawn_ellipse(scene, n)
        after = _ellipse_of(c.status(), n)
        lo, hi = np.minimum(before, after) - 2 * MM, np.maximum(before, after) + 2 * MM
        return bool(((lo <= drawn) & (drawn <= hi)).all()) and (drawn, before, after)

    for n in UGVS:
        drawn, before, _ = wait_for(lambda n=n: sized(n), timeout_s=60, what=f"{n}'s ellipse to match its belief")
        assert drawn[2] >= drawn[3] > 0 and drawn[2] < 0.5  # 2 sigma of a localized UGV: centimetres
    assert scene.frames > 0 and not page.errors, page.errors
    page.close()
