"""The side panel an operator can read, in real headless Chromium on a real console (issue 22, points
9, 11 and 12's second half): the survey bar never runs back across a Hold; the Log tab's filters and
search narrow the list; a refused tuning field stays red across the 5 s parameter reload; the
Downloads list every map and a past recording, which downloads.

Every wait is a condition with a generous timeout, never a wall-clock duration."""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import pytest

from tests.console_server import FAST, ConsoleServer, open_console_page, wait_for
from tests import test_browser_stop
from tests.test_browser_stop import expect

browser = test_browser_stop.browser  # the module's Chromium (a fixture of the same name)

READY_S = 120
# UAVEXP_PANELS_SHOTS=DIR keeps the screenshots at 1366x768 (Mission, Tuning, Results, Log)
SHOTS = os.environ.get("UAVEXP_PANELS_SHOTS")
MAPS = ["/api/map.pgm", "/api/map.yaml", "/api/combined_map.pgm", "/api/combined_map.yaml",
        "/api/costmap.pgm", "/api/costmap.yaml"]

# every value the page's survey bar showed, as it showed it (a MutationObserver on its text)
WATCH_SURVEY = """
window.__survey = [];
new MutationObserver(() => {
  const m = document.querySelector("#survey-text").textContent.match(/survey (\\d+) %/);
  if (m) window.__survey.push(Number(m[1]));
}).observe(document.querySelector("#survey-text"), { childList: true, characterData: true, subtree: true });
"""


@pytest.fixture(scope="module")
def console():
    with ConsoleServer(scenario="full_two_ugvs", overrides=FAST) as c:
        yield c


def _page(browser, c, tab: str | None = None):
    page = open_console_page(browser, c.login_url, width=1366, height=768)
    page.set_default_timeout(READY_S * 1000)
    if tab:
        page.click(f'.tabs [data-tab="{tab}"]')
    return page


def _done(page, shot: str) -> None:
    """The screenshot kept (UAVEXP_PANELS_SHOTS), no JavaScript error on the page, the page closed."""
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SHOTS) / f"{shot}.png"))
    assert not page.errors, page.errors
    page.close()


def test_survey_progress_never_decreases_across_a_hold(browser, console):
    c = console
    page = _page(browser, c)
    page.evaluate(WATCH_SURVEY)
    expect(page.locator("#survey-text")).to_contain_text("not started")
    assert c.status()["survey_progress"] is None and c.status()["exploration_progress"] is None
    assert c.http.post("/api/survey", json={}).status_code == 200
    seen: list[float] = []

    def progress(at_least: float):
        s = c.status()
        if s["survey_progress"] is not None:
            seen.append(s["survey_progress"])
        return s["phase"] == "survey" and (s["survey_progress"] or 0) >= at_least and s

    s = wait_for(lambda: progress(0.15), timeout_s=240, what="the survey to fly 15 % of its path")
    assert s["survey_lanes"] >= 1 and s["progress"] == s["survey_progress"]  # progress: of the current phase
    r = c.http.post("/api/uav/hold", json={})
    assert r.status_code == 200, r.text
    held_at = c.status()["mission_time_s"]
    wait_for(lambda: progress(0) and c.status()["uav"]["mode"] == "AUTO.LOITER", timeout_s=60, what="the UAV to hold")
    # held for 3 simulated seconds: the vehicle drifts about its hold point, the bar must not run back
    wait_for(lambda: progress(0) and c.status()["mission_time_s"] > held_at + 3, timeout_s=120, what="3 s of hold")
    held = max(seen)
    if c.status()["resume_available"]:  # a hold interrupts the offboard survey: flown on by Resume
        assert c.http.post("/api/survey/resume", json={}).status_code == 200
    wait_for(lambda: progress(held + 0.05), timeout_s=240, what="the survey to fly on past the hold")
    assert seen == sorted(seen), "the status's survey_progress ran back"
    shown = page.evaluate("window.__survey")
    assert len(shown) >= 3 and shown == sorted(shown), f"the page's survey bar ran back: {shown}"
    expect(page.locator("#survey-text")).to_contain_text(re.compile(r"lane \d+ of \d+|% of the path flown"))
    _done(page, "panels-mission")


def test_log_filters_and_search_narrow_the_list(browser, console):
    c = console
    page = _page(browser, c, "log")
    items = page.locator("#event-log li")
    expect(page.locator("#event-log")).to_contain_text("survey launched")
    total = items.count()
    assert total >= 5
    # messages are readable: no dict syntax, no raw key=value lists of the link's events
    texts = page.locator("#event-log li .msg").all_inner_texts()
    assert not [t for t in texts if re.search(r"\{'|\w=\w", t)], texts

    page.select_option("#log-source", "uav_link")
    expect(items.first.locator(".src")).to_have_text("uav_link")
    srcs = page.locator("#event-log li .src").all_inner_texts()
    assert srcs and set(srcs) == {"uav_link"} and len(srcs) < total
    page.select_option("#log-source", "")

    page.fill("#log-search", "survey launched")
    expect(items).to_have_count(1)
    expect(items.first).to_contain_text("survey launched")
    page.fill("#log-search", "")
    wait_for(lambda: items.count() >= total, timeout_s=30, what="the whole list back")

    page.select_option("#log-level", "warning")
    classes = page.eval_on_selector_all("#event-log li", "els => els.map(e => e.className)")
    assert all(k in ("warning", "error") for k in classes) and len(classes) < total, classes
    page.select_option("#log-level", "debug")

    page.check("#log-newest")
    seqs = [int(s) for s in page.eval_on_selector_all("#event-log li", "els => els.map(e => e.dataset.seq)")]
    assert len(seqs) >= 5 and seqs == sorted(seqs, reverse=True)
    page.uncheck("#log-newest")
    _done(page, "panels-log")


def test_a_refused_tuning_field_stays_red_across_the_reload(browser, console):
    c = console
    page = _page(browser, c, "tuning")
    plane = page.locator('#params-form [name="plane_threshold_m"]')
    before = c.console.mission.config.obstacles.plane_threshold_m
    plane.fill("0.5")  # beyond its range: refused, nothing changes
    page.click("#btn-apply")
    expect(page.locator("#message")).to_contain_text("obstacles.plane_threshold_m", timeout=30_000)
    expect(plane).to_have_class(re.compile("invalid"))
    for _ in range(2):  # two of the page's 5 s parameter reloads answered
        with page.expect_response(lambda r: r.request.method == "GET" and r.url.endswith("/api/params"),
                                  timeout=60_000):
            pass
    page.evaluate("() => new Promise((done) => setTimeout(done, 0))")  # the answer's handler has run
    expect(plane).to_have_class(re.compile("invalid"))
    assert plane.input_value() == "0.5" and c.console.mission.config.obstacles.plane_threshold_m == before
    # the layers of the last depth frame (the survey flew) are counted on the tab
    expect(page.locator('#seg-layers dd[data-layer="ground"]')).to_contain_text("pts", timeout=60_000)
    plane.fill("0.03")  # edited: the mark goes
    expect(plane).not_to_have_class(re.compile("invalid"))
    page.click("#btn-cancel")
    _done(page, "panels-tuning")


def test_downloads_list_every_map_and_a_past_recording(browser, console):
    c = console
    wait_for(lambda: c.status()["phase"] != "survey" or c.status()["resume_available"], timeout_s=600,
             what="the survey to end")
    if c.status()["phase"] == "map_initialised":
        assert c.http.post("/api/explore", json={}).status_code == 200
        wait_for(lambda: c.http.get("/api/costmap.pgm").status_code == 200, timeout_s=240, what="the merged map")
    # a past recording: an earlier mission's file in recording.dir (a copy of this one's, as a restart leaves it)
    rec = c.console.recording()
    assert rec is not None
    past = Path(c.config.recording.dir) / "2020-01-01T000000Z-earlier-mission.mcap"
    shutil.copyfile(rec.path, past)
    page = _page(browser, c, "results")
    hrefs = page.eval_on_selector_all("#downloads a", "els => els.map(e => e.getAttribute('href'))")
    assert set(MAPS) <= set(hrefs), hrefs
    for path in MAPS:  # each opens from the page (the session cookie), as the operator's click does
        status = page.evaluate("async (p) => (await fetch(p)).status", path)
        assert status in ((200,) if c.status()["phase"] == "exploration" or path.startswith("/api/map") else (200, 404)), (path, status)
    link = page.locator("#past-recordings a", has_text="earlier")
    expect(link).to_have_count(1, timeout=30_000)
    with page.expect_download() as dl:
        link.click()
    got = Path(dl.value.path()).read_bytes()
    assert dl.value.suggested_filename == past.name and got == past.read_bytes() and len(got) > 0
    # nothing outside the recordings directory, nor a name that is no listed file
    assert c.http.get("/api/replay/recordings/..%2Fetc%2Fpasswd").status_code == 404
    assert c.http.get("/api/replay/recordings/current").status_code == 404
    assert c.http.get("/api/replay/recordings/nothing.mcap").status_code == 404
    assert c.anon.get(f"/api/replay/recordings/{past.name}").status_code == 401
    _done(page, "panels-results")
