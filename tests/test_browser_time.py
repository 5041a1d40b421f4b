"""One time base on the page (issue 22, point 8), in real headless Chromium on a real console:
mission time from the launch (T+) in the status bar, the log, the Mission tab's recent events and
the camera captions, the wall clock (UTC) beside each logged time; and a guided command whose
answer comes after its request returned is said when the vehicle's answer event arrives.

Every wait is a condition with a generous timeout, never a wall-clock duration."""

from __future__ import annotations

import datetime
import re

import pytest

from tests.console_server import FAST, ConsoleServer, open_console_page, wait_for
from tests import test_browser_stop
from tests.test_browser_stop import expect

browser = test_browser_stop.browser  # the module's Chromium (a fixture of the same name)

READY_S = 120
LATE = "UAV hold sent; the vehicle's answer is said when it comes"


@pytest.fixture(scope="module")
def console():
    with ConsoleServer(scenario="full_two_ugvs", overrides=FAST) as c:
        yield c


def _utc_s(hms: str) -> float:
    """Seconds from the wall clock now to `hms` (HH:MM:SS, UTC), across midnight too."""
    now = datetime.datetime.now(datetime.timezone.utc)
    h, m, s = (int(v) for v in hms.split(":"))
    d = (h * 3600 + m * 60 + s) - (now.hour * 3600 + now.minute * 60 + now.second)
    return (d + 43200) % 86400 - 43200


def test_every_time_on_the_page_counts_from_the_launch(browser, console):
    c = console
    page = open_console_page(browser, c.login_url, width=1366, height=768)
    page.set_default_timeout(READY_S * 1000)
    page.click('.tabs [data-tab="log"]')
    times = page.locator("#event-log li .t")
    expect(page.locator("#event-log")).to_contain_text("loaded")
    expect(page.locator("#mission-time")).to_have_text("—")
    assert set(times.all_inner_texts()) == {"pre-launch"}

    assert c.http.post("/api/survey", json={}).status_code == 200
    s = wait_for(lambda: (st := c.status())["launch_t_s"] is not None and st["mission_time_s"] > 2 and st,
                 timeout_s=240, what="two mission seconds after the launch")
    assert s["sim_time_s"] - s["launch_t_s"] == pytest.approx(s["mission_time_s"], abs=0.5)
    expect(page.locator("#mission-time")).to_have_text(re.compile(r"^T\+\d+\.\d s$"))
    # what happened before the launch is T−, after it T+; each time's title has the wall clock
    expect(times.first).to_have_text(re.compile(r"^T−\d+\.\d s$"))
    expect(times.last).to_have_text(re.compile(r"^T\+\d+\.\d s$"))
    expect(page.locator("#recent-events li .t").last).to_have_text(re.compile(r"^T\+\d+\.\d s$"))
    title = times.last.get_attribute("title")
    hms = re.match(r"^(\d\d:\d\d:\d\d) UTC · clock \d+\.\d s$", title)
    assert hms, title
    assert abs(_utc_s(hms[1])) < 120, title

    page.click('.tabs [data-tab="camera"]')
    expect(page.locator("#camera-color-caption")).to_contain_text(re.compile(r"at T\+\d+\.\d s"), timeout=120_000)
    assert not page.errors, page.errors
    page.close()


def test_a_guided_answer_that_comes_later_is_said_when_it_comes(browser, console):
    c = console
    page = open_console_page(browser, c.login_url, width=1366, height=768)
    page.set_default_timeout(READY_S * 1000)
    wait_for(lambda: (c.status()["uav"]["altitude_m"] or 0) > 0.5, timeout_s=240, what="the UAV in the air")

    # the request's answer first, "no answer yet", as on a slow simulated clock; then the command
    # reaches the vehicle, whose answer comes to the page only as the link's guided_answer event
    page.route("**/api/uav/hold", lambda route: route.fulfill(
        json={"phase": "survey", "message": LATE, "ticket": 1, "answer": None}))
    page.click("#btn-hold")
    expect(page.locator("#message")).to_have_text(LATE)
    r = c.http.post("/api/uav/hold", json={})
    assert r.status_code == 200 and r.json()["ticket"] == 1, r.text  # the ticket the page waits for
    expect(page.locator("#message")).to_have_text(re.compile(r"^UAV hold accepted by the vehicle \(T\+\d+\.\d s\)$"))

    # and the other order: the answer event at the page before the request's own answer
    page.unroute("**/api/uav/hold")

    def late(route):
        body = route.fetch().json()
        assert body["answer"] == "ACCEPTED" and body["ticket"] == 2, body
        wait_for(lambda: page.evaluate("guidedAnswers.has(2)"), timeout_s=60, what="the answer event at the page")
        route.fulfill(json={**body, "message": LATE, "answer": None})

    page.route("**/api/uav/hold", late)
    page.click("#btn-hold")
    expect(page.locator("#message")).to_have_text(re.compile(r"^UAV hold accepted by the vehicle \(T\+"))
    assert not page.errors, page.errors
    # a handler still running when the page closes (the page's own retry, late on a loaded machine)
    # finds its response disposed: that is the teardown's, not the page's, error
    page.unroute_all(behavior="ignoreErrors")
    page.close()
