"""A stop that always works, in real headless Chromium on a real console (issue 22, points 1, 2, 4, 5,
7 and 12's first part).

Space engages the emergency stop whatever has the focus (the 3D view, framed from another origin,
forwards its keys: app/web/view_proxy.py KEYS_SCRIPT; a scenario just chosen in the select); the
EMERGENCY STOP, Panel and ? stay whole and uncovered from 1366x768 down to 800 px and at 150 % and
200 % zoom; confirmations are the page's own (not window.confirm), leave the page live and send one
request for a double-click; a stop that cannot be sent says so beside the button and is retried
until the server answers; the page knows a restarted server by its instance id.
"""

from __future__ import annotations

import os
import re
import secrets
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from tests import console_server
from tests.console_server import FAST, ConsoleServer, free_port, wait_for
from tests.test_browser import CHROMIUM, CHROMIUM_ARGS

ROOT = Path(__file__).resolve().parent.parent
READY_S = 120  # the page's first load on a loaded machine
# 1366x768 at 150 % and 200 % zoom: Chromium's device_scale_factor does not zoom the layout, a
# viewport of the zoomed size in CSS pixels is what the page then lays out in
SIZES = [(1366, 768), (1024, 600), (800, 600), (round(1366 / 1.5), round(768 / 1.5)), (1366 // 2, 768 // 2)]


@pytest.fixture(scope="module")
def browser():
    api = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian chromium is not installed (make test installs it)")
    with api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


def expect(locator):
    from playwright.sync_api import expect as playwright_expect  # imported once the fixture found Playwright
    return playwright_expect(locator)


def _open(browser, url: str, size=(1366, 768)):
    """A logged-in page of its own context; a native dialog (window.confirm) is an error here."""
    context = browser.new_context(viewport={"width": size[0], "height": size[1]})
    page = context.new_page()
    page.set_default_timeout(READY_S * 1000)
    page.errors = []
    page.on("pageerror", lambda exc: page.errors.append(str(exc)))
    page.on("dialog", lambda d: (page.errors.append(f"a native dialog opened: {d.message}"), d.dismiss()))
    page.goto(url)
    page.wait_for_selector("body[data-ready]", timeout=READY_S * 1000)
    return page


def _posts(page, path: str) -> list[str]:
    """The page's POSTs to `path` from now on (the list grows as they are sent)."""
    sent: list[str] = []
    page.on("request", lambda r: sent.append(r.url) if r.method == "POST" and r.url.endswith(path) else None)
    return sent


def _confirm(page, containing: str) -> None:
    box = page.locator("#confirm")
    expect(box).to_be_visible(timeout=60_000)
    expect(box).to_contain_text(containing)
    page.click("#confirm-yes")


def _fully_visible(page, selector: str, size) -> None:
    """Inside the viewport, and the element itself at its centre and near its corners (nothing over it)."""
    w, h = size
    box = page.locator(selector).bounding_box()
    assert box is not None, f"{selector} is not shown at {w}x{h}"
    assert box["x"] >= 0 and box["y"] >= 0 and box["x"] + box["width"] <= w and box["y"] + box["height"] <= h, \
        f"{selector} at {box} leaves the {w}x{h} viewport"
    inset = 4
    points = [(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2),
              (box["x"] + inset, box["y"] + inset), (box["x"] + box["width"] - inset, box["y"] + box["height"] - inset)]
    for x, y in points:
        hit = page.evaluate("([sel, x, y]) => { const e = document.elementFromPoint(x, y), t = document.querySelector(sel);"
                            " return !!e && (e === t || t.contains(e)); }", [selector, x, y])
        assert hit, f"{selector} is covered at ({x:.0f}, {y:.0f}) at {w}x{h}"


def test_space_after_a_click_in_the_3d_view_or_a_scenario_choice_engages_the_estop(browser):
    with ConsoleServer(overrides=FAST, view=True) as c:
        page = _open(browser, c.login_url)
        view = page.locator(".view")
        expect(view).to_have_attribute("data-link", "open", timeout=READY_S * 1000)  # the view's script talks
        estops = _posts(page, "/api/estop")
        # only the view's frame, from its origin, may press a key for the page: a message of the
        # page's own origin (any script or frame of this site) presses none
        page.evaluate("window.postMessage({uavexp: 1, type: 'key', key: ' ', code: 'Space'}, '*')")

        # a scenario chosen in the select: Space then is the stop, not a keystroke in the select
        page.select_option("#scenario", "holes")
        _confirm(page, "Load scenario holes")
        wait_for(lambda: c.console.mission.site.name == "holes", timeout_s=READY_S, what="the scenario change")
        assert page.evaluate("document.activeElement.id") != "scenario"
        assert not estops, estops  # the forged message sent none (the scenario change took long enough)
        page.keyboard.press("Space")
        wait_for(lambda: c.status()["estop"], timeout_s=60, what="the emergency stop (Space after the select)")
        # at least one request: a stop answered later than the page's 1.5 s is sent again, harmlessly
        wait_for(lambda: estops, timeout_s=30, what="the stop's request seen by the browser")

        # under the stop, what the console would refuse is not offered (point 12)
        for sel in ("#btn-reset", "#scenario", "#btn-survey"):
            expect(page.locator(sel)).to_be_disabled(timeout=30_000)
        page.click("#btn-release")
        _confirm(page, "Release the emergency stop")
        wait_for(lambda: not c.status()["estop"], timeout_s=60, what="the release")
        for sel in ("#btn-reset", "#scenario", "#btn-survey"):
            expect(page.locator(sel)).to_be_enabled(timeout=30_000)

        # a click in the 3D view takes the focus into its frame (another origin); Space still stops
        frame = page.locator("#viser").bounding_box()
        page.mouse.click(frame["x"] + frame["width"] * 0.4, frame["y"] + frame["height"] * 0.6)
        wait_for(lambda: page.evaluate("document.activeElement.tagName") == "IFRAME", timeout_s=60,
                 what="the focus in the 3D view")
        page.keyboard.press("Space")
        wait_for(lambda: c.status()["estop"], timeout_s=60, what="the emergency stop (Space in the 3D view)")
        # the page's own word that this press was sent and answered (a late try of the first press
        # engages nothing after the release: the console applies a press once); the key reaches the
        # page through the view's forwarding or, with the frame's focus, the page's own handler
        expect(page.locator("#message")).to_contain_text(re.compile(r"EMERGENCY STOP engaged \(Space"),
                                                         timeout=30_000)
        expect(page.locator("body")).to_have_class(re.compile("estopped"), timeout=30_000)
        # and the other shortcuts: a tab, the side panel
        page.keyboard.press("3")
        expect(page.locator("#tab-results")).to_be_visible(timeout=30_000)
        page.keyboard.press("p")
        expect(page.locator("#sidebar")).to_be_hidden(timeout=30_000)
        assert page.evaluate("document.activeElement.tagName") == "IFRAME"  # all of it with the focus in the view
        assert not page.errors, page.errors
        page.context.close()


@pytest.fixture(scope="module")
def console():
    with ConsoleServer(overrides=FAST) as c:
        yield c


@pytest.mark.parametrize("size", SIZES, ids=[f"{w}x{h}" for w, h in SIZES])
def test_the_estop_panel_and_help_stay_whole_and_uncovered(browser, console, size):
    page = _open(browser, console.login_url, size)
    w, h = size
    bar = page.locator("#statusbar").bounding_box()
    print(f"status bar at {w}x{h}: {bar['height']:.0f} px high")
    assert bar["height"] <= 0.25 * h, bar  # the readouts wrap, the 3D view keeps the screen
    assert page.evaluate("document.documentElement.scrollWidth") <= w
    for panel in ("shown", "hidden"):
        for sel in ("#btn-estop", "#btn-panel", "#btn-help"):
            _fully_visible(page, sel, size)
        page.click("#btn-panel")
    assert console.http.post("/api/estop", json={}).status_code == 200
    try:
        expect(page.locator("#btn-release")).to_be_visible(timeout=30_000)  # in the stop's place
        _fully_visible(page, "#btn-release", size)
    finally:
        assert console.http.post("/api/estop/release", json={}).status_code == 200
    expect(page.locator("#btn-estop")).to_be_visible(timeout=30_000)
    assert not page.errors, page.errors
    page.context.close()


def test_confirmations_leave_the_page_live_and_a_double_click_sends_one_request(browser):
    with ConsoleServer(overrides=FAST) as c:
        page = _open(browser, c.login_url)
        resets = _posts(page, "/api/reset")
        page.dblclick("#btn-reset")
        expect(page.locator("#confirm")).to_be_visible(timeout=30_000)
        expect(page.locator("#btn-reset")).to_be_disabled()  # from the click until the answer
        # the page is live behind the question: its telemetry moves on
        heartbeat = page.locator('#preflight li[data-check="link"] .detail')
        before = heartbeat.inner_text()
        expect(heartbeat).not_to_have_text(before, timeout=60_000)
        page.dblclick("#confirm-yes")
        expect(page.locator("#confirm")).to_be_hidden(timeout=60_000)  # up ("sending…") until the answer
        expect(page.locator("#btn-reset")).to_be_enabled(timeout=60_000)
        assert len(resets) == 1, resets

        # Space while a question is open: the stop, at once; the question (Reset, refused under
        # the stop) is withdrawn, not left to earn a 409
        page.click("#btn-reset")
        expect(page.locator("#confirm")).to_be_visible(timeout=30_000)
        assert page.evaluate("document.activeElement.id") == "confirm-yes"
        page.keyboard.press("Space")
        wait_for(lambda: c.status()["estop"], timeout_s=60, what="the emergency stop with a question open")
        expect(page.locator("#confirm")).to_be_hidden(timeout=30_000)
        expect(page.locator("#btn-reset")).to_be_disabled(timeout=30_000)
        assert len(resets) == 1, resets  # Space clicked no Confirm
        page.click("#btn-release")
        _confirm(page, "Release")
        wait_for(lambda: not c.status()["estop"], timeout_s=60, what="the release")

        # a refused launch marks the failed checks; the next success clears the mark, and messages expire
        refusals = []

        def first_refused(route):
            if not refusals:
                refusals.append(route.request.url)
                route.fulfill(status=409, json={"detail": "preflight failed: camera: no colour frame for 3.0 s"})
            else:
                route.continue_()
        page.route("**/api/survey", first_refused)
        c.wait_preflight()  # the new mission's checks (its first simulated second) pass: the real launch may go
        expect(page.locator("#btn-survey")).to_be_enabled(timeout=30_000)
        page.click("#btn-survey")
        _confirm(page, "Launch the survey")
        expect(page.locator("#message")).to_contain_text("launch refused: preflight failed: camera", timeout=60_000)
        expect(page.locator("#preflight")).to_have_class(re.compile("refused"))
        page.click("#btn-survey")
        _confirm(page, "Launch the survey")
        wait_for(lambda: c.status()["phase"] != "idle", timeout_s=READY_S, what="the survey")
        expect(page.locator("#preflight")).not_to_have_class(re.compile("refused"), timeout=30_000)
        expect(page.locator("#message")).not_to_have_class(re.compile("error"))
        expect(page.locator("#message")).to_have_text("", timeout=60_000)  # expired
        assert len(refusals) == 1
        assert not page.errors, page.errors
        page.context.close()


def _ports(monkeypatch, *ports: int) -> None:
    """The next ConsoleServer listens on these ports (its page port, then its viser port), not free ones."""
    it = iter(ports)
    monkeypatch.setattr(console_server, "free_port", lambda: next(it))


def test_a_restarted_server_is_known_by_its_instance_id(browser, monkeypatch):
    port, viser_port = free_port(), free_port()
    token = secrets.token_urlsafe(16)
    _ports(monkeypatch, port, viser_port)
    first = ConsoleServer(overrides=FAST, view=True, token=token)
    with first:
        page = _open(browser, first.login_url)
        navigations = []
        page.on("framenavigated", lambda f: navigations.append(f.url) if "/view/" in f.url else None)
        expect(page.locator(".view")).to_have_attribute("data-link", "open", timeout=READY_S * 1000)
        assert first.http.post("/api/scenario", json={"name": "holes"}).status_code == 200
        log = page.locator("#event-log")
        expect(log).to_contain_text("site holes loaded", timeout=60_000)
        old_id = first.http.get("/api/health").json()["instance_id"]
    expect(page.locator("#conn-banner")).to_be_visible(timeout=60_000)
    expect(page.locator("#view-stale")).to_be_visible(timeout=60_000)  # the old scene, said to be old

    # the same port and token: the page's cookie outlives the restart (app/web/auth.py) and opens
    # the new server, which is another instance with events of its own from seq 0
    _ports(monkeypatch, port, viser_port)
    with ConsoleServer(overrides=FAST, view=True, token=token) as second:
        assert second.http.get("/api/health").json()["instance_id"] != old_id
        expect(page.locator("#conn-banner")).to_be_hidden(timeout=READY_S * 1000)
        expect(log).to_contain_text("site full_two_ugvs loaded", timeout=60_000)
        expect(log).not_to_contain_text("holes", timeout=60_000)  # the old server's events are gone
        expect(page.locator("#scenario")).to_have_value("full_two_ugvs", timeout=30_000)
        expect(page.locator("#view-stale")).to_be_hidden(timeout=READY_S * 1000)  # reconnected
        expect(page.locator(".view")).to_have_attribute("data-link", "open")
        assert len(navigations) >= 2, navigations  # the 3D view loaded anew from the new server
        assert not page.errors, page.errors

        # a stop pressed while the console is down: said beside the button, retried
        page.click("#btn-panel")  # whatever the side panel shows
        expect(page.locator("#sidebar")).to_be_hidden()
    page.keyboard.press("Space")
    state = page.locator("#estop-state")
    expect(state).to_contain_text("E-STOP NOT CONFIRMED: the console does not answer", timeout=60_000)
    _fully_visible(page, "#estop-state", (1366, 768))
    assert page.evaluate("getComputedStyle(document.querySelector('#estop-state')).backgroundColor") == "rgb(208, 2, 27)"
    wait_for(lambda: int(state.get_attribute("data-tries") or 0) >= 3, timeout_s=60, what="the stop retried")

    # restarted on a new token, the session ends: the page goes to the login form, which says the
    # stop was not sent; logged in again, the page holds the new server's events
    _ports(monkeypatch, port, viser_port)
    token = secrets.token_urlsafe(16)
    with ConsoleServer(overrides=FAST, view=True, token=token) as third:
        page.wait_for_url(re.compile(r"/login"), timeout=READY_S * 1000)
        expect(page.locator("#estop-unsent")).to_contain_text("was NOT sent", timeout=30_000)
        page.fill("#token", token)
        page.click("button[type=submit]")
        page.wait_for_selector("body[data-ready]", timeout=READY_S * 1000)
        expect(page.locator("#estop-state")).to_contain_text("was NOT sent", timeout=30_000)
        expect(page.locator("#event-log")).to_contain_text("site full_two_ugvs loaded", timeout=60_000)
        assert not third.status()["estop"]  # nothing sent it behind the operator's back
        assert not page.errors, page.errors
    page.context.close()


def test_a_stop_the_server_does_not_answer_is_said_and_retried_until_engaged(browser, tmp_path):
    """The console process stopped (SIGSTOP: it holds its sockets and answers nothing), then resumed."""
    port, viser_port = free_port(), free_port()
    sets = [f"server.port={port}", f"server.viser_port={viser_port}", f'server.param_sets_dir="{tmp_path}"', *FAST]
    token = secrets.token_urlsafe(16)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", UAVEXP_TOKEN=token)
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve", *sum((["--set", s] for s in sets), [])],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    bearer = {"Authorization": f"Bearer {token}"}
    try:
        def up() -> bool:
            try:
                return httpx.get(url + "/api/health", timeout=2.0, headers=bearer).status_code == 200
            except httpx.HTTPError:
                return proc.poll() is not None
        wait_for(up, timeout_s=READY_S, what="the console subprocess")
        assert proc.poll() is None, "the console subprocess exited"
        page = _open(browser, f"{url}/?token={token}", (1024, 600))
        expect(page.locator("#link")).to_have_text("up", timeout=60_000)
        estops = _posts(page, "/api/estop")
        state = page.locator("#estop-state")
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            page.click("#btn-estop")
            expect(state).to_contain_text("E-STOP NOT CONFIRMED: no answer within 1.5 s", timeout=60_000)
            _fully_visible(page, "#estop-state", (1024, 600))
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        expect(state).to_contain_text("EMERGENCY STOP ENGAGED", timeout=60_000)
        tries = int(state.get_attribute("data-tries"))
        assert tries >= 2 and len(estops) >= tries, (tries, estops)  # each try a request of its own
        status = httpx.get(url + "/api/status", timeout=30.0, headers=bearer).json()
        assert status["estop"]
        expect(page.locator("#btn-release")).to_be_visible(timeout=30_000)
        assert not page.errors, page.errors
        page.context.close()
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGCONT)
            proc.kill()
            proc.wait(timeout=30)


def test_the_view_proxy_puts_the_keys_script_in_viser_s_page_only():
    """The script goes into the HTML document alone, posting to the page's origin (the other loopback name)."""
    with ConsoleServer(overrides=FAST, view=True) as c:
        path = c.http.get("/api/view").json()["path"]
        page = c.http.get(path)  # as the page at localhost would frame it from 127.0.0.1, and the reverse
        assert page.headers["content-type"].startswith("text/html")
        head = page.text[:page.text.index("</script>")]
        assert f'const consoleOrigin = "http://localhost:{c.port}";' in head  # Host 127.0.0.1: the page is at localhost
        assert page.text.count("uavexp: 1") == 1 and page.text.index("<script>") < page.text.index("<title>")
        other = c.http.get(path, headers={"Host": f"localhost:{c.port}"})
        assert f'const consoleOrigin = "http://127.0.0.1:{c.port}";' in other.text
        missing = c.http.get(path + "no-such-file.js")
        assert missing.status_code == 404 and "consoleOrigin" not in missing.text
