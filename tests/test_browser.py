"""The operator page in real headless Chromium (Playwright) and the viser GUI panel, on a real console."""

from __future__ import annotations

import io
import math
import os
import re
import shutil
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from mcap.reader import make_reader

from app.viz.panel import VIEW_MARGIN, arena_view
from tests.console_server import FAST, ConsoleServer, wait_for
from tests.map_server import map_server_load

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
# UAVEXP_SCREENSHOT=PATH keeps this test's screenshot of the console after a whole mission
SCREENSHOT_COPY = os.environ.get("UAVEXP_SCREENSHOT")


def test_gui_panel_offers_view_options_only_and_fits_the_arena():
    """One set of controls, on the page: viser's panel has view options and the error plot, and
    its cameras show the whole arena after every scenario change (an 8x6 m one too)."""
    with ConsoleServer(overrides=FAST, view=True) as c:
        live = c.app.state.live
        panel = live.panel
        for gone in ("survey", "explore", "abort", "estop", "reset", "speed", "scenario", "params"):
            assert not hasattr(panel, gone), gone
        live.step()
        for area in ((4.0, 3.0), (8.0, 6.0), (100.0, 100.0)):
            for aspect in (0.7, 1.3, 2.4):
                position, look_at = arena_view(area, fov_rad=math.radians(50), aspect=aspect)
                assert look_at == pytest.approx([area[0] / 2, area[1] / 2, 0.0])
                corners = np.array([(x, y, z) for x in (0, area[0]) for y in (0, area[1]) for z in (0.0, 0.5)])
                shown = _projected(position, look_at, corners, math.radians(50), aspect)
                assert np.abs(shown).max() == pytest.approx(VIEW_MARGIN, abs=1e-6)  # all in, and no wider than needed
        assert np.asarray(live.server.initial_camera.look_at) == pytest.approx([2.0, 1.5, 0.0])  # full_two_ugvs: 4x3 m
        c.console.load_scenario("rooms_three_ugvs")
        live.step()
        assert np.asarray(live.server.initial_camera.look_at) == pytest.approx([4.0, 3.0, 0.0])
        panel.top.value = True  # the "Top view" button: from above, the arena still whole
        position = np.asarray(live.server.initial_camera.position)
        assert position[2] > 10 * abs(position[1] - 3.0)


def _projected(position, look_at, points, fov, aspect):
    """Pinhole image coordinates / tan(half fov) of `points` for a camera at `position` aiming at
    `look_at` with +z up (as viser's orbit camera)."""
    forward = np.asarray(look_at) - np.asarray(position)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    q = points - np.asarray(position)
    z = q @ forward
    assert (z > 0).all()
    t = math.tan(fov / 2)
    return np.stack([(q @ right) / z / (t * aspect), (q @ up) / z / t], axis=1)


def drop_webgl_notice(page) -> None:
    """Headless Chromium renders WebGL in software and viser says so in a notice: removed for a picture.
    (Not clicked: a click waits on the software-rendered frame, which at high load takes longer than any timeout.)"""
    for frame in page.frames:
        frame.evaluate("document.querySelectorAll('.mantine-Notification-root').forEach((e) => e.remove())")


def keep_screenshot(page, shot: Path, copy_to: str | None) -> None:
    """The page as a PNG at `shot` (a picture, not a blank page: over 50 kB), copied to `copy_to` when given."""
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 50_000
    if copy_to:
        Path(copy_to).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, copy_to)


def confirm_on_page(page, containing: str) -> None:
    """The operator confirms the page's own question (static/app.js ask: in the page, not window.confirm)."""
    from playwright.sync_api import expect  # imported once the test found Playwright
    box = page.locator("#confirm")
    expect(box).to_be_visible(timeout=60_000)
    expect(box).to_contain_text(containing)
    page.click("#confirm-yes")


def _check_downloads(c: ConsoleServer, tmp_path: Path) -> None:
    """The page's download links after a whole mission, each read by the rules of the tool it is for."""
    for link in ("/api/report", "/api/map.pgm", "/api/map.yaml", "/api/obstacles.ply", "/api/record.mcap",
                 "/api/record.bag.zip"):
        assert c.http.get(link).status_code == 200, link
    grid, data = c.console.mission.snapshot().merged_map
    meta, loaded = map_server_load(c.http.get("/api/map.pgm").content, c.http.get("/api/map.yaml").text)
    assert meta["resolution"] == pytest.approx(grid.resolution)
    assert meta["origin"][:2] == pytest.approx(list(grid.origin))
    np.testing.assert_array_equal(loaded == 100, data >= 65)
    np.testing.assert_array_equal(loaded == 0, (data >= 0) & (data <= 25))

    (tmp_path / "obstacles.ply").write_bytes(c.http.get("/api/obstacles.ply").content)
    pts = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "obstacles.ply")).points)
    np.testing.assert_allclose(pts, c.console.mission.snapshot().obstacle_cloud_without_walls, atol=1e-6)  # walls apart

    reader = make_reader(io.BytesIO(c.http.get("/api/record.mcap").content))
    summary = reader.get_summary()
    assert {"foxglove.FrameTransform", "foxglove.PointCloud", "foxglove.Grid", "foxglove.Log"} <= {
        s.name for s in summary.schemas.values()}
    assert summary.statistics.message_count > 10

    report = c.http.get("/api/report").json()
    assert {"scenario", "seed", "config", "localization", "obstacles", "exploration", "timing", "success"} <= set(report)
    assert report["exploration"]["collisions"] == 0


@pytest.mark.slow
def test_operator_page_flies_the_survey_and_builds_the_map(tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian chromium is not installed (make test installs it)")
    with ConsoleServer(overrides=FAST, view=True) as c, sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 950})
            errors = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            dialogs = []  # none: the page asks in the page (confirm_on_page)
            page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
            page.goto(c.login_url)
            page.wait_for_selector("body[data-ready]", timeout=30_000)
            assert "token" not in page.url  # the token left the address bar for the session cookie
            sync_api.expect(page.locator("#phase")).to_have_text("idle", timeout=15_000)
            sync_api.expect(page.locator("#link")).to_have_text(re.compile("up|down"))
            assert page.locator("#scenario").input_value() == "full_two_ugvs"
            # another site than the page (its own renderer process: static/app.js siblingHost)
            src = page.locator("#viser").get_attribute("src")
            assert re.fullmatch(rf"http://localhost:{c.port}/view/[^/]+/", src), src
            assert page.locator("#btn-explore").is_disabled()

            page.click("#btn-survey")  # the phases pass quickly: the event log keeps what happened
            confirm_on_page(page, "Launch the survey")
            sync_api.expect(page.locator("#event-log")).to_contain_text("survey launched", timeout=30_000)
            sync_api.expect(page.locator("#phase")).to_have_text(re.compile("map initialised|failed|aborted"),
                                                                 timeout=240_000)
            assert page.locator("#phase").inner_text() == "map initialised", c.status()["last_error"]

            # UGV poses: the page's table against the simulator's truth, through the API
            status = c.status()
            assert all(u["estimated_pose"] is not None for u in status["ugvs"])
            for u in status["ugvs"]:
                row = page.locator(f'#ugv-table tr[data-ugv="{u["name"]}"]')
                sync_api.expect(row.locator("td.pos-err")).not_to_have_text("—", timeout=10_000)
                assert float(row.locator("td.pos-err").inner_text()) < 10.0  # cm
            assert int(page.locator("#obstacle-count").inner_text()) == status["obstacle_count"] > 0
            sync_api.expect(page.locator("#obstacle-table tbody")).to_contain_text("yes", timeout=10_000)

            page.click("#btn-explore")
            confirm_on_page(page, "Start the exploration")
            sync_api.expect(page.locator("#event-log")).to_contain_text("exploration started", timeout=30_000)
            sync_api.expect(page.locator("#phase")).to_have_text(re.compile("done|failed|aborted"), timeout=300_000)
            assert page.locator("#phase").inner_text() == "done"
            grid, data = c.console.mission.snapshot().merged_map
            sx, sy = c.console.mission.site.area
            free = (data >= 0) & (data <= 25)  # map_saver's free
            assert free.sum() * grid.resolution ** 2 > 0.6 * sx * sy  # the UGVs mapped most of the arena
            sync_api.expect(page.locator("#exploration")).to_contain_text("coverage", timeout=10_000)
            _check_downloads(c, tmp_path)

            drop_webgl_notice(page)
            page.wait_for_timeout(2500)  # let the 3D view draw the final map
            keep_screenshot(page, tmp_path / "console.png", SCREENSHOT_COPY)
            assert not errors and not dialogs, (errors, dialogs)
        finally:
            browser.close()


@pytest.mark.parametrize("host", ["127.0.0.1", "0.0.0.0"])
def test_the_page_logs_in_with_the_token_and_nothing_opens_without_it(host):
    sync_api = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian chromium is not installed (make test installs it)")
    with ConsoleServer(overrides=FAST, config_host=host, view=True) as c, sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            page.goto(c.url + "/")  # no token, no cookie: the login form, and nothing of the console
            sync_api.expect(page.locator("#login")).to_be_visible(timeout=15_000)
            assert page.evaluate("fetch('/api/status').then(r => r.status)") == 401
            page.fill("#token", "not-the-token")
            page.click("button[type=submit]")
            sync_api.expect(page.locator("#why")).to_contain_text("not this console's", timeout=10_000)
            page.fill("#token", c.token)
            page.click("button[type=submit]")
            page.wait_for_selector("body[data-ready]", timeout=30_000)
            warning = page.locator(".banner.warning", has_text="without TLS")  # exposed in clear: said
            sync_api.expect(warning).to_have_count(1 if host == "0.0.0.0" else 0, timeout=10_000)
            page.click('#speed button[data-speed="5"]')
            wait_for(lambda: c.status()["speed"] == 5.0, timeout_s=30, what="the speed change")
            cookie = next(k for k in page.context.cookies() if k["name"] == "uavexp_session")
            assert cookie["httpOnly"] and cookie["sameSite"] == "Strict" and c.token not in cookie["value"]
            # the 3D view: framed from the other loopback name, through this server, with its ticket
            sync_api.expect(page.frame_locator("#viser").locator("canvas").first).to_be_attached(timeout=60_000)
            assert page.evaluate("document.documentElement.innerHTML").find(c.token) < 0
            # logged out: the cookie opens nothing any more, and the 3D view's ticket neither
            ticket_path = page.locator("#viser").get_attribute("src").split(f":{c.port}", 1)[1]
            assert page.evaluate("fetch('/api/session/logout', {method: 'POST', headers: "
                                 "{'Content-Type': 'application/json'}, body: '{}'}).then(r => r.status)") == 200
            assert page.evaluate("fetch('/api/status').then(r => r.status)") == 401
            assert c.anon.get(ticket_path).status_code == 401
        finally:
            browser.close()
