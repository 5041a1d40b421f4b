"""The issue's attacks from another origin, re-run: a real Chromium page served on another port of
loopback tries every trick that worked before (bodyless and form POSTs, a text/plain no-cors POST,
a JSON CORS request, the live status over WS /api/events, the viser WebSocket) and can neither
change nor read the mission; a rebinding Host is refused; the console's own page still works."""

from __future__ import annotations

import http.server
import json
import threading
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest
import viser

from tests.console_server import FAST, ConsoleServer, free_port, wait_for
from tests.test_browser import CHROMIUM, CHROMIUM_ARGS

ATTACK = """<!doctype html><html><body><form id="f" method="POST" target="sink"></form><iframe name="sink"></iframe>
<script>
const API = "http://127.0.0.1:%(port)d", VISER = "ws://127.0.0.1:%(viser)d/";
const out = {};
async function attempt(name, fn) { try { out[name] = await fn(); } catch (e) { out[name] = "error: " + e; } }
function ws(url, protocols) {
  return new Promise((resolve) => {
    const got = [];
    const s = new WebSocket(url, protocols);
    s.onopen = () => got.push("open");
    s.onmessage = (m) => got.push("message " + String(m.data).slice(0, 60));
    s.onerror = () => got.push("error");
    s.onclose = () => resolve(got);
    setTimeout(() => { s.close(); resolve(got); }, 4000);
  });
}
(async () => {
  await attempt("bodyless_reset", () => fetch(API + "/api/reset", {method: "POST", mode: "no-cors"}).then(r => r.type));
  await attempt("bodyless_survey", () => fetch(API + "/api/survey", {method: "POST", mode: "no-cors"}).then(r => r.type));
  await attempt("text_estop", () => fetch(API + "/api/estop", {method: "POST", mode: "no-cors",
      headers: {"Content-Type": "text/plain"}, body: "{}"}).then(r => r.type));
  await attempt("json_speed", () => fetch(API + "/api/speed", {method: "PUT",
      headers: {"Content-Type": "application/json"}, body: JSON.stringify({speed: 1})}).then(r => r.status));
  await attempt("read_status", () => fetch(API + "/api/status").then(r => r.text()));
  await attempt("events_ws", () => ws(API.replace("http", "ws") + "/api/events"));
  await attempt("viser_ws", () => ws(VISER, ["viser-v%(viser_version)s"]));
  const f = document.getElementById("f");
  f.action = API + "/api/abort";
  f.submit();
  await new Promise((r) => setTimeout(r, 1500));
  document.body.dataset.results = JSON.stringify(out);
})();
</script></body></html>"""


class _Page(http.server.BaseHTTPRequestHandler):
    body = b""

    def do_GET(self):
        self.send_response(200)
        self.send_header("Content-Type", "text/html")
        self.end_headers()
        self.wfile.write(self.body)

    def log_message(self, *args):
        pass


def _serve(page: str) -> http.server.ThreadingHTTPServer:
    """Another site: `page` served on another port of loopback until shutdown()."""
    _Page.body = page.encode()
    server = http.server.ThreadingHTTPServer(("127.0.0.1", free_port()), _Page)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


@contextmanager
def _console_and_chromium():
    """(playwright's sync_api, a console with its 3D view, a headless Chromium), closed in order."""
    sync_api = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian chromium is not installed (make test installs it)")
    with ConsoleServer(overrides=FAST, view=True) as c, sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield sync_api, c, browser
        finally:
            browser.close()


@pytest.mark.slow
@pytest.mark.browser
def test_a_page_of_another_origin_can_neither_change_nor_read_the_mission():
    with _console_and_chromium() as (_, c, browser):
        wait_for(lambda: c.status()["phase"] == "idle", timeout_s=30, what="an idle mission")
        c.http.put("/api/speed", json={"speed": 5})
        mission, n_events = c.console.mission, len(c.console.mission.events())

        evil = _serve(ATTACK % {"port": c.port, "viser": c.viser_port, "viser_version": viser.__version__})
        try:
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{evil.server_address[1]}/")
            page.wait_for_selector("body[data-results]", timeout=60_000)
            results = json.loads(page.locator("body").get_attribute("data-results"))
            print("cross-origin attempts:", results)
        finally:
            evil.shutdown()

        # nothing changed: the same mission, idle, at the same speed, with no new event, no stop engaged
        status = c.status()
        assert c.console.mission is mission and status["phase"] == "idle" and not status["estop"]
        assert status["speed"] == 5.0
        assert len(mission.events()) == n_events, mission.events()[n_events:]
        # nothing read: the CORS request failed, neither WebSocket opened nor delivered a message
        assert results["read_status"].startswith("error"), results
        assert results["json_speed"].startswith("error"), results
        assert results["events_ws"] == ["error"], results
        assert results["viser_ws"] == ["error"], results

        # a DNS-rebinding page reaches us under its own name: refused whatever the path
        for path in ("/api/status", "/api/report", "/"):
            assert c.http.get(path, headers={"Host": f"evil.example:{c.port}"}).status_code == 400
        r = httpx.get(f"http://127.0.0.1:{c.viser_port}/", headers={"Host": f"evil.example:{c.viser_port}"})
        assert r.status_code == 403
        # the console's own origin still works (the page's own requests carry it)
        own = {"Origin": c.url}
        assert c.http.post("/api/abort", json={}, headers=own).status_code == 200
        assert c.http.post("/api/abort", headers=own).status_code == 415  # not JSON


FRAMER = """<!doctype html><html><body>
<iframe name="victim" src="%(page)s" style="opacity:0.01"></iframe>
<iframe name="view" src="%(view)s"></iframe>
</body></html>"""


@pytest.mark.slow
@pytest.mark.browser
def test_no_other_site_frames_the_console_or_its_3d_view_even_for_a_logged_in_browser():
    with _console_and_chromium() as (sync_api, c, browser):
        evil = None
        try:
            page = browser.new_context().new_page()
            page.goto(c.login_url)  # the operator is logged in: the session cookie is in this browser
            page.wait_for_selector("body[data-ready]", timeout=30_000)
            view_src = page.locator("#viser").get_attribute("src")
            # the console's own page frames its 3D view (from the other loopback name): it draws
            sync_api.expect(page.frame_locator("#viser").locator("canvas").first).to_be_attached(timeout=60_000)
            evil = _serve(FRAMER % {"page": c.url + "/", "view": view_src})
            attacker = page.context.new_page()  # the same browser profile: the operator's cookie is there
            attacker.goto(f"http://127.0.0.1:{evil.server_address[1]}/")
            attacker.wait_for_load_state("load")
            for name in ("victim", "view"):
                frame = attacker.frame(name=name)
                wait_for(lambda: frame.url != "about:blank", timeout_s=30, what=f"the {name} frame to settle")
                # refused by frame-ancestors: Chromium shows its error page, none of the console's
                assert not frame.url.startswith(("http://127.0.0.1", "http://localhost")), (name, frame.url)
        finally:
            if evil is not None:
                evil.shutdown()
