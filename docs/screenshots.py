"""The README's pictures of the console after a whole mission, at 1366x768 and 1920x1080.

    .venv/bin/python docs/screenshots.py [--out docs]

Flies `full_two_ugvs` on a real console (uvicorn, viser, the simulator; the tests' quick settings),
survey then exploration to the end, and takes each size in headless Chromium with the Results tab
open: docs/console-1366.png, docs/console-1920.png.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from playwright.sync_api import sync_playwright  # noqa: E402

from tests.console_server import FAST, ConsoleServer, open_console_page, wait_for  # noqa: E402
from tests.test_browser import CHROMIUM, CHROMIUM_ARGS, drop_webgl_notice  # noqa: E402

SIZES = [(1366, 768), (1920, 1080)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=str(ROOT / "docs"))
    out = Path(p.parse_args().out)
    with ConsoleServer(overrides=FAST, view=True) as c, sync_playwright() as pw:
        c.http.post("/api/survey", json={}).raise_for_status()
        wait_for(lambda: c.status()["phase"] != "survey", timeout_s=900, what="the survey's end")
        c.http.post("/api/explore", json={}).raise_for_status()
        wait_for(lambda: c.status()["phase"] in ("done", "aborted", "failed"), timeout_s=900, what="the mission's end")
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        for w, h in SIZES:
            page = open_console_page(browser, c.login_url, width=w, height=h)
            page.click('button[data-tab="results"]')
            page.wait_for_selector("#success li", timeout=60_000)
            page.frame_locator("#viser").locator("canvas").first.wait_for(timeout=120_000)
            page.wait_for_timeout(10_000)  # the 3D view fades in, then draws the fitted camera and the map
            drop_webgl_notice(page)
            page.screenshot(path=str(out / f"console-{w}.png"))
            print(out / f"console-{w}.png")
            page.close()
        browser.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
