"""The Mission tab shows a re-look as it shows the survey (issue 27 point 2): its own bar while the
UAV flies it, for whom, then what it gave; in real headless Chromium on a real console whose
simulated camera loses three colour frames in four, so that the survey ends short of readings.

Every wait is a condition with a generous timeout, never a wall-clock duration."""

from __future__ import annotations

import re

import pytest

from tests.console_server import FAST, ConsoleServer, open_console_page, wait_for
from tests import test_browser_stop
from tests.test_browser_stop import expect

browser = test_browser_stop.browser  # the module's Chromium (a fixture of the same name)

# every text the page's re-look bar showed (a MutationObserver on it)
WATCH_RELOOK = """
window.__relook = [];
new MutationObserver(() => window.__relook.push(document.querySelector("#relook-text").textContent))
  .observe(document.querySelector("#relook-text"), { childList: true, characterData: true, subtree: true });
"""


@pytest.fixture(scope="module")
def console():
    with ConsoleServer(scenario="localization_single", overrides=FAST + ("sim.camera.drop_color_frames=0.75",)) as c:
        yield c


def test_the_mission_tab_shows_a_relook_like_the_survey(browser, console):
    c = console
    page = open_console_page(browser, c.login_url, width=1366, height=768)
    page.set_default_timeout(240_000)
    page.evaluate(WATCH_RELOOK)
    assert page.locator("#relook-progress").is_hidden()  # nothing to show before a re-look is wanted
    # the camera loses frames in idle too: the preflight's 2 s camera check may refuse a launch now
    # and then, as it would on a lossy link; launched once a try passes it
    wait_for(lambda: c.http.post("/api/survey", json={}).status_code == 200, timeout_s=120, what="a launch the preflight passes")
    s = wait_for(lambda: (st := c.status())["relook"] and st["relook"]["active"] and st, timeout_s=300,
                 what="a re-look to fly")
    assert s["relook"]["ugvs"] == ["robot_1"] and "last seen at" in s["relook"]["why"]
    expect(page.locator("#relook-progress")).to_be_visible()
    expect(page.locator("#relook-text")).to_contain_text(re.compile(r"re-look 1 of 2 for robot_1 \(marker 3\): \d+ %"))
    s = wait_for(lambda: (st := c.status())["phase"] != "survey" and st, timeout_s=300, what="the survey's end")
    assert s["phase"] == "map_initialised" and s["ugvs"][0]["localization"] == "localized"
    expect(page.locator("#relook-text")).to_contain_text(re.compile(r"re-look \d of 2 done \(robot_1\)"))
    shown = [t for t in page.evaluate("window.__relook") if " %" in t]
    percents = [int(re.search(r"(\d+) %", t).group(1)) for t in shown if t.startswith("re-look 1 ")]
    assert percents and percents == sorted(percents), f"the re-look bar ran back: {shown}"
    assert page.locator("#survey-text").text_content().startswith("survey 100 %")
    assert not page.errors, page.errors
    page.close()
