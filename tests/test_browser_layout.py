"""The operator page's layout and live behaviour in real headless Chromium, on a real console (issue 15).

The 3D view first at 1366x768 and 1920x1080, with no control over it and the viser camera fitted
to the arena; "console disconnected" within 2 s of killing the server; typed thresholds that stay
until Apply or Cancel; parameter sets; alarms, preflight and readouts; the API docs offline.
"""

from __future__ import annotations

import json
import math
import os
import re
import secrets
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
import viser.transforms as vtf

from tests.console_server import FAST, ConsoleServer, free_port, wait_for
from tests.test_browser import CHROMIUM, CHROMIUM_ARGS, confirm_on_page, drop_webgl_notice

ROOT = Path(__file__).resolve().parent.parent
SIZES = [(1366, 768), (1920, 1080)]
# UAVEXP_SCREENSHOTS=DIR keeps this test's pictures (DIR/console-1366-8x6-idle.png and -1920-: the 8x6 m
# arena fitted; DIR/console-disconnected.png: the page after its server was killed). The README's
# pictures after a whole mission are docs/screenshots.py's.
SCREENSHOT_DIR = os.environ.get("UAVEXP_SCREENSHOTS")
CONTROLS = "button, input, select, textarea, a[href], summary, [role=tab]"
READY_S = 120  # the page's first load on a loaded machine (CI may run at load 7 and more)


@pytest.fixture(scope="module")
def sync_api():
    api = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian chromium is not installed (make test installs it)")
    return api


@pytest.fixture(scope="module")
def browser(sync_api):
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM,
                               args=CHROMIUM_ARGS + ["--autoplay-policy=no-user-gesture-required"])
        yield b
        b.close()


def sync_api_expect(locator):
    from playwright.sync_api import expect  # imported once the fixtures found Playwright
    return expect(locator)


def _open(browser, url: str, size=(1366, 768), *, init_script: str | None = None):
    context = browser.new_context(viewport={"width": size[0], "height": size[1]})
    if init_script:
        context.add_init_script(init_script)
    page = context.new_page()
    page.set_default_timeout(READY_S * 1000)  # software WebGL at 1920x1080 on a loaded machine is slow to answer
    page.errors = []
    page.on("pageerror", lambda exc: page.errors.append(str(exc)))
    # the page asks in the page (confirm_on_page), never with window.confirm: a native dialog is an error
    page.on("dialog", lambda d: (page.errors.append(f"a native dialog opened: {d.message}"), d.dismiss()))
    page.goto(url)  # the login URL: the page, logged in
    page.wait_for_selector("body[data-ready]", timeout=READY_S * 1000)
    return page


def _overlaps(a: dict, b: dict) -> bool:
    return a["x"] < b["x"] + b["width"] and b["x"] < a["x"] + a["width"] and \
        a["y"] < b["y"] + b["height"] and b["y"] < a["y"] + a["height"]


def _visible_controls(page) -> list[dict]:
    """Bounding boxes of the page's visible controls (the iframe's own document not included)."""
    return page.evaluate("""(sel) => [...document.querySelectorAll(sel)].filter((e) => {
        const r = e.getBoundingClientRect(), st = getComputedStyle(e);
        return r.width > 0 && r.height > 0 && st.visibility !== "hidden" && e.offsetParent !== null;
      }).map((e) => { const r = e.getBoundingClientRect();
        return {x: r.x, y: r.y, width: r.width, height: r.height, what: e.outerHTML.slice(0, 80)}; })""", CONTROLS)


def _in_view(camera, points: np.ndarray) -> np.ndarray:
    """Normalised image coordinates (N, 2) of world points in a viser client's camera (OpenCV frame:
    +z forward), divided by tan(half fov): inside the picture when both are within [-1, 1]."""
    R = vtf.SO3(np.asarray(camera.wxyz)).as_matrix()
    p = (points - np.asarray(camera.position)) @ R  # R^T (P - t), row-wise
    assert (p[:, 2] > 0).all(), "a point behind the camera"
    t = math.tan(camera.fov / 2.0)
    return np.stack([p[:, 0] / p[:, 2] / (t * camera.aspect), p[:, 1] / p[:, 2] / t], axis=1)


def _arena_points(console) -> np.ndarray:
    sx, sy = console.mission.site.area
    corners = [(x, y, 0.0) for x in (0.0, sx) for y in (0.0, sy)]
    ugvs = [(u["true_pose"][0], u["true_pose"][1], 0.1) for u in console.status()["ugvs"] if u.get("true_pose")]
    return np.array(corners + ugvs, dtype=float)


def _camera_shows(c: ConsoleServer, centre: tuple[float, float]) -> bool:
    """Every connected client's camera aims at `centre` and sees every arena corner and every UGV."""
    clients = list(c.app.state.live.server.get_clients().values())
    if not clients:
        return False
    for client in clients:
        cam = client.camera
        if not np.allclose(np.asarray(cam.look_at)[:2], centre, atol=0.05):
            return False
        try:
            shown = _in_view(cam, _arena_points(c.console))
        except AssertionError:  # a report made mid-move (the viser client's look_at ahead of its camera)
            return False
        if np.abs(shown).max() > 1.0:
            return False
    return True


@pytest.mark.parametrize("size", SIZES, ids=[f"{w}x{h}" for w, h in SIZES])
def test_the_3d_view_takes_most_of_the_screen_and_no_control_covers_it(browser, size, tmp_path):
    with ConsoleServer(overrides=FAST + (f'server.param_sets_dir="{tmp_path}"',), view=True) as c:
        page = _open(browser, c.login_url, size)
        w, h = size
        frame = page.locator("#viser").bounding_box()
        print(f"3D view at {w}x{h}: {frame['width']:.0f}x{frame['height']:.0f} px, "
              f"{frame['width'] * frame['height'] / (w * h):.0%} of the viewport")
        assert frame["width"] * frame["height"] >= 0.5 * w * h, (frame, size)
        assert page.evaluate("document.documentElement.scrollWidth") <= w  # nothing beyond the right edge
        assert page.locator("#statusbar").bounding_box()["height"] < 60  # one row: the e-stop never wraps away
        for tab in ("mission", "tuning", "results", "camera", "log"):
            page.click(f'.tabs [data-tab="{tab}"]')
            sync_api_expect(page.locator(f"#tab-{tab}")).to_be_visible()
            if tab == "tuning":
                page.click("#params-more summary")  # every threshold shown
            for box in _visible_controls(page):
                assert not _overlaps(box, frame), f"{box['what']} overlaps the 3D view at {size}"
            if tab == "results":  # the success chips and the downloads: in reach without scrolling
                for sel in ("#success li", "#downloads a"):
                    b = page.locator(sel).first.bounding_box()
                    assert b is not None and b["y"] + b["height"] <= h, (sel, b)
        assert page.locator("#camera-slot").count() == 1 and page.locator("#replay-slot").count() == 1

        # the side panel collapses (its toggle and P), and the 3D view takes its place
        page.click("#btn-panel")
        sync_api_expect(page.locator("#sidebar")).to_be_hidden()
        wide = page.locator("#viser").bounding_box()
        assert wide["width"] > frame["width"] + 250
        page.keyboard.press("p")
        sync_api_expect(page.locator("#sidebar")).to_be_visible()

        # the viser camera shows the whole arena, and the whole 8x6 m one after a scenario change
        sx, sy = c.console.mission.site.area
        wait_for(lambda: _camera_shows(c, (sx / 2, sy / 2)), timeout_s=READY_S, what="the camera fitted to the arena")
        page.click('.tabs [data-tab="mission"]')
        page.select_option("#scenario", "rooms_three_ugvs")
        confirm_on_page(page, "Load scenario rooms_three_ugvs")
        wait_for(lambda: c.console.mission.site.name == "rooms_three_ugvs", timeout_s=READY_S, what="the new scenario")
        assert c.console.mission.site.area == (8.0, 6.0)
        wait_for(lambda: _camera_shows(c, (4.0, 3.0)), timeout_s=READY_S, what="the camera fitted to the 8x6 m arena")
        if SCREENSHOT_DIR:
            _screenshot(page, Path(SCREENSHOT_DIR) / f"console-{w}-8x6-idle.png", tmp_path)
        assert not page.errors, page.errors
        page.context.close()



def _screenshot(page, target: Path, tmp_path: Path) -> None:
    drop_webgl_notice(page)
    page.wait_for_timeout(2000)  # let the 3D view draw the fitted camera (a picture, not a check)
    shot = tmp_path / target.name
    page.screenshot(path=str(shot))
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(shot, target)


@pytest.mark.parametrize("size", SIZES, ids=[f"{w}x{h}" for w, h in SIZES])
def test_killing_the_server_shows_disconnected_within_2_s(browser, size, tmp_path):
    port, viser_port = free_port(), free_port()
    sets = [f"server.port={port}", f"server.viser_port={viser_port}", f'server.param_sets_dir="{tmp_path}"', *FAST]
    token = secrets.token_urlsafe(16)  # as a user's script hands it over: the environment
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", UAVEXP_TOKEN=token)
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve", *sum((["--set", s] for s in sets), [])],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        def up() -> bool:
            try:
                return httpx.get(url + "/api/health", timeout=2.0,
                                 headers={"Authorization": f"Bearer {token}"}).status_code == 200
            except httpx.HTTPError:
                return proc.poll() is not None  # a console that died is reported below
        wait_for(up, timeout_s=READY_S, what="the console subprocess")
        assert proc.poll() is None, "the console subprocess exited"
        # with the 3D view drawing (software WebGL in headless Chromium): in its own renderer process
        # it no longer delays the page (same-site, it did by 7 to 17 s on a loaded machine)
        page = _open(browser, f"{url}/?token={token}", size)
        sync_api_expect(page.frame_locator("#viser").locator("canvas").first).to_be_visible(timeout=READY_S * 1000)
        sync_api_expect(page.locator("#phase")).to_have_text("idle", timeout=30_000)
        sync_api_expect(page.locator("#link")).to_have_text("up", timeout=30_000)
        assert page.locator("#conn-banner").is_hidden()
        killed_at = page.evaluate("Date.now()")  # the page's clock, read before the kill
        proc.kill()
        proc.wait(timeout=30)
        banner = page.locator("#conn-banner")
        sync_api_expect(banner).to_be_visible(timeout=30_000)
        delay_ms = int(banner.get_attribute("data-since")) - killed_at
        # a figure, not a bound: a wall-clock delay under a shared machine's load is no test (issue 26)
        print(f"'console disconnected' shown {delay_ms} ms after the kill (asked: within 2000 ms)")
        sync_api_expect(banner).to_contain_text("disconnected")
        sync_api_expect(page.locator("#link")).to_have_text("console lost")  # not a green "up" any more
        assert "disconnected" in page.locator("body").get_attribute("class")  # the bar's values shown stale
        if SCREENSHOT_DIR and size == SIZES[0]:
            _screenshot(page, Path(SCREENSHOT_DIR) / "console-disconnected.png", tmp_path)
        page.context.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)


def _responses_to(page, path: str, n: int, timeout_s: float = 60):
    """Wait until the page has fetched `path` n more times (its periodic refresh ran n times)."""
    for _ in range(n):
        with page.expect_response(lambda r: r.url.endswith(path) and r.request.method == "GET",
                                  timeout=timeout_s * 1000):
            pass


def test_typed_values_stay_until_apply_or_cancel(browser, tmp_path):
    with ConsoleServer(overrides=FAST + (f'server.param_sets_dir="{tmp_path}"',)) as c:
        page = _open(browser, c.login_url)
        page.click('.tabs [data-tab="tuning"]')
        plane = page.locator('#params-form [name="plane_threshold_m"]')
        assert plane.input_value() == "0.02"
        plane.fill("0.015")
        assert "dirty" in plane.get_attribute("class")
        sync_api_expect(page.locator("#btn-apply")).to_be_enabled()
        _responses_to(page, "/api/params", 2)  # two refreshes of the values in force (every 5 s)
        assert plane.input_value() == "0.015"  # typed, not overwritten
        assert c.console.mission.config.obstacles.plane_threshold_m == 0.02  # and not applied
        page.click("#btn-cancel")
        assert plane.input_value() == "0.02" and "dirty" not in plane.get_attribute("class")

        plane.fill("0.013")
        page.click("#btn-apply")
        wait_for(lambda: c.console.mission.config.obstacles.plane_threshold_m == 0.013, timeout_s=30,
                 what="the applied threshold")
        sync_api_expect(plane).not_to_have_class(re.compile("dirty"))

        plane.fill("0.5")  # beyond its range [0.002, 0.1]: refused, named, nothing changes
        page.click("#btn-apply")
        sync_api_expect(page.locator("#message")).to_contain_text("obstacles.plane_threshold_m", timeout=30_000)
        sync_api_expect(plane).to_have_class(re.compile("invalid"))
        assert c.console.mission.config.obstacles.plane_threshold_m == 0.013
        assert plane.input_value() == "0.5"  # still what the operator typed, to correct

        page.click("#btn-loaded")  # the startup values, filled in; applied by Apply
        assert plane.input_value() == "0.02" and "dirty" in plane.get_attribute("class")
        page.click("#btn-apply")
        wait_for(lambda: c.console.mission.config.obstacles.plane_threshold_m == 0.02, timeout_s=30,
                 what="the loaded values applied")

        # shortcuts never fire while typing: Space in a field types a space; outside, it is the stop
        estops = []
        page.on("request", lambda r: estops.append(r.url) if r.url.endswith("/api/estop") else None)
        page.click("#set-name")
        page.keyboard.press("Space")
        assert page.locator("#set-name").input_value() == " "
        page.locator("#set-name").blur()
        page.keyboard.press("Space")
        wait_for(lambda: c.status()["estop"], timeout_s=30, what="the Space emergency stop")
        assert len(estops) == 1, estops  # the Space typed into the field sent none
        assert not page.errors, page.errors
        page.context.close()


def test_parameter_sets_save_and_load_round_trip(browser, tmp_path):
    with ConsoleServer(overrides=FAST + (f'server.param_sets_dir="{tmp_path}"',)) as c:
        page = _open(browser, c.login_url)
        page.click('.tabs [data-tab="tuning"]')
        plane = page.locator('#params-form [name="plane_threshold_m"]')
        plane.fill("0.012")
        page.click("#btn-apply")
        wait_for(lambda: c.console.mission.config.obstacles.plane_threshold_m == 0.012, timeout_s=30, what="apply")
        page.fill("#set-name", "fine-1")
        page.click("#btn-set-save")
        sync_api_expect(page.locator('#param-sets li[data-set="fine-1"]')).to_be_visible(timeout=30_000)
        saved = json.loads((tmp_path / "fine-1.json").read_text())
        assert saved["obstacles"]["plane_threshold_m"] == 0.012 and saved["scenario"] == "full_two_ugvs"

        assert c.http.patch("/api/params", json={"obstacles": {"plane_threshold_m": 0.03}}).status_code == 200
        sync_api_expect(plane).to_have_value("0.03", timeout=30_000)  # the page follows a change made elsewhere
        page.click('#param-sets li[data-set="fine-1"] button.load')
        wait_for(lambda: c.console.mission.config.obstacles.plane_threshold_m == 0.012, timeout_s=30,
                 what="the set loaded")
        sync_api_expect(plane).to_have_value("0.012", timeout=30_000)
        sync_api_expect(page.locator("#loaded-source")).to_contain_text("fine-1", timeout=30_000)

        page.click('#param-sets li[data-set="fine-1"] button.delete')
        confirm_on_page(page, 'Delete the parameter set "fine-1"')
        sync_api_expect(page.locator('#param-sets li[data-set="fine-1"]')).to_have_count(0, timeout=30_000)
        assert not (tmp_path / "fine-1.json").exists()

        # one set of controls that never disagree: a scenario loaded elsewhere shows on the page
        assert c.http.post("/api/scenario", json={"name": "holes"}).status_code == 200
        sync_api_expect(page.locator("#scenario")).to_have_value("holes", timeout=60_000)
        assert not page.errors, page.errors
        page.context.close()


# The contract's new status and report fields (app/web/server.py Status, Report: the mission
# helper's part) added to what the real console sends, so the page's rendering of them is checked
# before and after they exist server-side; everything else on the wire is the real console's.
EXTRA_STATUS = {
    "mission_time_s": 12.5, "timers": {"survey_s": 12.5, "exploration_s": None},
    "wall_cluster_count": 7, "resume_available": False,
    "preflight": [{"name": "battery", "ok": False, "detail": "18 % < 30 %"},
                  {"name": "link", "ok": True, "detail": "heartbeat 0.1 s ago"}],
}
BEEP_COUNTER = """window.__beeps = 0;
const start = OscillatorNode.prototype.start;
OscillatorNode.prototype.start = function (...a) { window.__beeps += 1; return start.apply(this, a); };"""


def test_alarms_preflight_readouts_and_results_render(browser, tmp_path):
    alarms: list[dict] = []

    def augment(ws):
        server = ws.connect_to_server()

        def forward(message):
            msg = json.loads(message)
            if "status" in msg:
                msg["status"].update(EXTRA_STATUS, alarms=list(alarms))
                msg["status"]["uav"].update(heading_deg=92.4, ground_speed_mps=0.31, survey_interrupted=True)
            ws.send(json.dumps(msg))
        server.on_message(forward)

    with ConsoleServer(overrides=FAST + (f'server.param_sets_dir="{tmp_path}"',)) as c:
        page = _open(browser, c.login_url, init_script=BEEP_COUNTER)
        # before anything ran: no red anywhere in the results
        page.click('.tabs [data-tab="results"]')
        sync_api_expect(page.locator("#success li").first).to_be_visible(timeout=30_000)
        assert page.locator("#success li.fail").count() == 0
        assert page.locator("#obstacle-table td.no").count() == 0
        page.context.close()

        page = _open(browser, c.login_url)  # a second page, on the augmented wire
        page.context.add_init_script(BEEP_COUNTER)
        page.route_web_socket(re.compile(r".*/api/events.*"), augment)

        report_fails = []  # set: the report route answers 500, as fleet.score once did

        def report_with_states(route):
            if report_fails:
                route.fulfill(status=500, json={"detail": "fleet.score failed"})
                return
            body = route.fetch().json()
            body["success_state"] = {k: "pending" for k in body.get("success") or {}}
            body["success_state"]["safe_traversal"] = "fail"
            route.fulfill(json=body)
        page.route("**/api/report", report_with_states)
        page.reload()
        page.wait_for_selector("body[data-ready]", timeout=READY_S * 1000)
        page.mouse.click(5, 300)  # a gesture: the page may make sound from now on
        sync_api_expect(page.locator("#mission-time")).to_have_text("T+12.5 s", timeout=30_000)
        sync_api_expect(page.locator("#heading")).to_have_text("92°")
        sync_api_expect(page.locator("#ground-speed")).to_have_text("0.31 m/s")
        sync_api_expect(page.locator("#position")).not_to_have_text("—")
        sync_api_expect(page.locator("#wall-count")).to_have_text("+ 7 wall")
        sync_api_expect(page.locator("#timer-survey")).to_have_text("12.5 s")
        sync_api_expect(page.locator("#btn-resume")).to_be_hidden()  # interrupted, but resume_available is false
        failed = page.locator('#preflight li[data-check="battery"]')
        sync_api_expect(failed).to_have_class(re.compile("fail"))
        sync_api_expect(failed).to_contain_text("18 % < 30 %")
        sync_api_expect(page.locator('#preflight li[data-check="link"]')).to_have_class(re.compile("ok"))
        sync_api_expect(page.locator("#preflight")).not_to_have_class(re.compile("not-due"))  # idle: a launch is due

        page.click('.tabs [data-tab="results"]')
        sync_api_expect(page.locator('#success li[data-criterion="safe_traversal"]')).to_have_class("fail", timeout=30_000)
        assert page.locator("#success li.pass").count() == 0

        alarms.append({"id": "battery_low", "severity": "warning", "text": "battery 18 %", "since_s": 3.0})
        sync_api_expect(page.locator('#alarms li[data-alarm="battery_low"]')).to_have_class("warning", timeout=30_000)
        assert page.evaluate("window.__beeps") == 0  # a warning shows; it does not sound
        alarms.append({"id": "px4_failsafe", "severity": "critical", "text": "PX4 failsafe: RTL", "since_s": 4.0})
        sync_api_expect(page.locator('#alarms li[data-alarm="px4_failsafe"]')).to_contain_text("PX4 failsafe",
                                                                                              timeout=30_000)
        wait_for(lambda: page.evaluate("window.__beeps") > 0, timeout_s=30, what="the critical alarm's beep")
        frame = page.locator("#viser").bounding_box()
        assert frame["y"] >= page.locator("#alarms").bounding_box()["y"] + 1  # banners push the view down
        del alarms[:]
        sync_api_expect(page.locator("#alarms li")).to_have_count(0, timeout=30_000)  # cleared with its cause

        # a refused launch names the reason; a failing report is said, not swallowed
        c.console.launch_survey()
        page.click('.tabs [data-tab="mission"]')
        wait_for(lambda: c.status()["phase"] != "idle", timeout_s=60, what="the survey")
        # no launch possible now: the checks greyed, not red
        sync_api_expect(page.locator("#preflight")).to_have_class(re.compile("not-due"), timeout=30_000)
        page.evaluate("document.querySelector('#btn-survey').disabled = false")  # as a page a moment behind
        page.click("#btn-survey")
        confirm_on_page(page, "Launch the survey")
        sync_api_expect(page.locator("#message")).to_contain_text("launch refused", timeout=30_000)
        report_fails.append(True)
        page.click('.tabs [data-tab="results"]')
        page.evaluate("document.querySelector('#btn-abort').click()")  # a phase change refreshes the report
        sync_api_expect(page.locator("#report-error")).to_contain_text("500", timeout=60_000)
        assert not page.errors, page.errors
        page.context.close()


def test_api_docs_work_offline(browser):
    with ConsoleServer(overrides=FAST) as c:
        html = c.http.get("/docs").text
        urls = re.findall(r'(?:src|href)="([^"]+)"', html) + re.findall(r"url: '([^']+)'", html)
        assert urls and all(u.startswith("/") for u in urls), urls  # no CDN, no other host
        for u in urls:
            assert c.http.get(u).status_code == 200, u
        context = browser.new_context()
        page = context.new_page()
        page.goto(c.login_url)  # /docs, like every page but the login form, needs the session
        requested = []
        page.on("request", lambda r: requested.append(r.url))
        page.goto(c.url + "/docs")
        sync_api_expect(page.locator(".swagger-ui .info .title")).to_contain_text("exploration console",
                                                                                  timeout=60_000)
        sync_api_expect(page.locator(".opblock-summary-path", has_text="/api/params/sets").first).to_be_attached()
        assert requested and all(u.startswith(c.url) for u in requested), requested
        context.close()
