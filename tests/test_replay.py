"""Replay of a recording (issue 15, section 6): the console's topics in the MCAP, the index and the
state at t against the mcap library's own reading, the routes on a real console, and the seek bar
in real Chromium moving the tables, the plot and the 3D view."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from app.backends.compose import SimProvider
from app.config import load_config
from app.export.console_topics import REPORT_TOPIC, STATUS_TOPIC, ConsoleTopics
from app.replay.reader import RecordingError, RecordingIndex, cloud_points, grid_of
from app.session import open_session, run_headless
from app.sim.scenario import load_scenario
from app.export.records import MissionRecords
from tests.console_server import FAST, ConsoleServer, open_console_page, wait_for
from tests.foxglove_decode import decode
from tests.test_browser import CHROMIUM, CHROMIUM_ARGS

SCENARIO = "holes"  # three obstacles found during the survey, then a short exploration: ~15 s headless
# written by the console before its recordings were foxglove-sdk protobuf (JSON messages, JSON schemas):
# operators have such files on disk, and the replay still reads them
OLD_JSON_RECORDING = Path(__file__).parent / "data" / "recording-json-v1.mcap"
HEADLESS = tuple(o for o in FAST if not o.startswith("sim.world.speed"))
# UAVEXP_REPLAY_SCREENSHOT=docs/replay.png keeps the browser test's screenshot for the README
SCREENSHOT_COPY = os.environ.get("UAVEXP_REPLAY_SCREENSHOT")


# --- a recording of a real headless mission ----------------------------------------------------

@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One headless mission recorded twice: as the console does, and with a 10 s duration cap."""
    scenario = load_scenario(SCENARIO)
    out = tmp_path_factory.mktemp("rec")
    config = load_config(None, scenario.site().config_overrides() + list(HEADLESS) + [f'recording.dir="{out / "full"}"'])
    capped_config = config.with_changes({"recording": {"dir": str(out / "capped"), "max_duration_s": 10.0}})
    session = open_session(SimProvider(scenario), config, SCENARIO)
    calls = {"status": 0}

    def status() -> dict:
        calls["status"] += 1
        return session.mission.status().as_dict()

    def snapshot(view) -> dict:  # what Console.snapshot adds to the step's view: the simulator's true poses
        snap = view.as_dict()
        snap["ugv_truth"] = dict(session.display.ghosts().ugv_poses)
        return snap

    records = {}
    for name, c in (("full", config), ("capped", capped_config)):
        records[name] = MissionRecords(c.recording)
        records[name].extra.append(ConsoleTopics(status, session.report))
    for r in records.values():  # an idle mission records nothing, and asks nothing of the console
        r.observe(session.mission, snapshot)
    idle_calls = calls["status"]
    session.outputs = lambda m: [r.observe(m, snapshot) for r in records.values()]
    launched_wall_s = time.time()
    report = run_headless(session, max_sim_s=600)  # as fast as the machine goes: many times real time
    streams = {k: r.current(session.mission) for k, r in records.items()}
    yield {"path": streams["full"].path, "capped": streams["capped"].path, "report": report,
           "idle_calls": idle_calls, "finished": all(s.finished for s in streams.values()),
           "launched_wall_s": launched_wall_s}
    session.close()


def _by_key(path: Path) -> dict[str, list[tuple[int, dict]]]:
    """Every message of the file read by the mcap library (protobuf ones decoded by
    mcap-protobuf-support, JSON ones parsed), per topic (and per child frame on /tf)."""
    out: dict[str, list[tuple[int, dict]]] = {}
    with open(path, "rb") as f:
        for schema, channel, m in make_reader(f).iter_messages(log_time_order=False):
            msg = decode(channel.message_encoding, schema, m.data)
            key = channel.topic + (":" + msg["child_frame_id"] if channel.topic == "/tf" else "")
            out.setdefault(key, []).append((m.log_time, msg))
    return out


@pytest.mark.slow
def test_the_recording_gains_the_console_status_and_report_at_their_rates_only_on_change(recorded):
    assert recorded["idle_calls"] == 0 and recorded["finished"] and recorded["report"]["phase"] == "done"
    msgs = _by_key(recorded["path"])
    with open(recorded["path"], "rb") as f:
        schemas = {s.name for s in make_reader(f).get_summary().schemas.values()}
    assert {"uavexplore.ConsoleStatus", "uavexplore.ConsoleReport", "foxglove.FrameTransform"} <= schemas
    status, report = msgs[STATUS_TOPIC], msgs[REPORT_TOPIC]
    ts = np.array([m["sim_time_s"] for _, m in status])  # mission time, whatever the file's time base
    assert len(status) > 10 and np.diff(ts[:-1]).min() >= 1.0 - 1e-6  # at most 1 Hz of mission time, then the final
    assert all(a != b for (_, a), (_, b) in zip(status, status[1:]))  # only when it changed
    tr = np.array([t for t, _ in report]) * 1e-9
    assert len(report) >= 3 and np.diff(tr[:-1]).min() >= 5.0 - 1e-6  # every 5 s at most, then the final one
    assert all(a != b for (_, a), (_, b) in zip(report, report[1:]))
    # the final state is in: the last status and report are the mission's end, as the API gave them
    assert status[-1][1]["phase"] == "done" and report[-1][1]["phase"] == "done"
    assert report[-1][1]["exploration"]["coverage"] == pytest.approx(recorded["report"]["exploration"]["coverage"])
    assert report[0][1]["localization"]["ugvs"][0]["position_error_m"] is None  # before the UAV saw the marker


@pytest.mark.slow
def test_the_log_times_are_the_wall_clock_from_the_launch_and_mission_time_is_kept(recorded):
    """Issue 22 point 8: Foxglove shows the date the mission flew; a mission run many times faster
    than real time still has monotone log times, and mission time = log time - the recorded epoch."""
    with open(recorded["path"], "rb") as f:
        reader = make_reader(f)
        time_base = {m.name: dict(m.metadata) for m in reader.iter_metadata()}["time_base"]
        rows = [(channel.topic, m.log_time) for _, channel, m in reader.iter_messages(log_time_order=False)]
    assert time_base["clock"] == "wall" and time_base["format"] == "foxglove-protobuf"
    epoch = int(time_base["epoch_ns"])
    first = min(t for _, t in rows)
    assert abs(first * 1e-9 - recorded["launched_wall_s"]) < 60.0  # UTC, not seconds since 1970
    per_topic: dict[str, list[int]] = {}
    for topic, t in rows:
        per_topic.setdefault(topic, []).append(t)
    for topic, times in per_topic.items():  # in the order written
        assert times == sorted(times), topic
    msgs = _by_key(recorded["path"])
    for t_ns, status in msgs[STATUS_TOPIC]:  # the console's status carries mission time itself
        assert (t_ns - epoch) * 1e-9 == pytest.approx(status["sim_time_s"], abs=0.06)


@pytest.mark.slow
def test_the_console_topics_go_through_the_recording_caps(recorded):
    capped = _by_key(recorded["capped"])
    # the cap counts from the first sample; the events before it (logged while idle, or between the
    # launch and that sample) are recorded at their own times
    times = [t for key, rows in capped.items() if key != "/events" for t, _ in rows]
    assert (max(times) - min(times)) * 1e-9 <= 10.0
    assert max(t for t, _ in capped["/events"]) <= max(times)
    assert 5 <= len(capped[STATUS_TOPIC]) <= 11
    assert len(capped[STATUS_TOPIC]) < len(_by_key(recorded["path"])[STATUS_TOPIC])


def test_console_topics_write_the_final_state_at_once_and_refuse_bad_periods():
    M = object()  # a mission: a new one starts the rates anew
    values = {"status": {"phase": "survey", "x": np.float32(1.5), "nan": float("nan")}, "report": {"a": 1}}
    topics = ConsoleTopics(lambda: values["status"], lambda: values["report"])
    first = topics(M, 0.0)
    assert [s.topic for s in first] == [STATUS_TOPIC, REPORT_TOPIC]
    assert first[0].message == {"phase": "survey", "x": 1.5, "nan": None}  # numpy and NaN as the API sends them
    values["status"] = {"phase": "done"}
    assert topics(M, 0.5) == []  # within the second: not yet
    values["report"] = {"a": 2}
    assert [s.message for s in topics(M, 0.5, final=True)] == [{"phase": "done"}, {"a": 2}]  # the end: at once
    assert topics(M, 0.5, final=True) == []  # unchanged: not again
    with pytest.raises(ValueError, match="periods"):
        ConsoleTopics(dict, dict, status_period_s=0.0)


@pytest.mark.slow
def test_state_at_t_is_the_latest_message_of_each_topic_as_the_mcap_library_reads_it(recorded):
    index = RecordingIndex(recorded["path"])
    truth = _by_key(recorded["path"])
    start = min(t for t, _ in truth[STATUS_TOPIC])  # the launch: idle events come before it
    end = max(t for rows in truth.values() for t, _ in rows)
    assert index.start_ns == start and index.end_ns == end
    assert index.topics == {k: len(v) for k, v in sorted(truth.items())}
    assert [p for _, p in index.phases][:1] == ["survey"] and index.phases[-1][1] == "done"
    for t in np.linspace(0.0, index.duration_s, 9):
        state = index.state(t)
        t_ns = start + int(round(t * 1e9))
        latest = {k: max((r for r in rows if r[0] <= t_ns), key=lambda r: r[0], default=None)
                  for k, rows in truth.items()}
        latest = {k: v[1] for k, v in latest.items() if v is not None}
        assert state.status == latest.get(STATUS_TOPIC) and state.report == latest.get(REPORT_TOPIC)
        assert set(state.transforms) == {k[4:] for k in latest if k.startswith("/tf:")}
        for child, T in state.transforms.items():
            tr = latest["/tf:" + child]["translation"]
            np.testing.assert_allclose(T[:3, 3], [tr["x"], tr["y"], tr["z"]])
        if "/obstacles" in latest:
            np.testing.assert_array_equal(state.obstacles, cloud_points(latest["/obstacles"]))
        else:
            assert len(state.obstacles) == 0
        if "/map" in latest:
            np.testing.assert_array_equal(state.grid[1], grid_of(latest["/map"])[1])
        else:
            assert state.grid is None
        assert len(state.events) == sum(1 for r in truth["/events"] if r[0] <= t_ns)
        assert len(state.uav_path) == sum(1 for r in truth["/tf:uav/base_link"] if r[0] <= t_ns)
    early, late = index.state(1.0), index.state(index.duration_s)
    assert early.status["phase"] == "survey" and late.status["phase"] == "done"
    assert early.grid is None and late.grid is not None and len(late.obstacles) > len(early.obstacles)
    assert index.state(-5.0).t == 0.0 and index.state(1e6).t == pytest.approx(index.duration_s)  # clamped
    assert index.series[-1]["coverage"] > 0.9 and index.series[-1]["obstacles_detected"] == 3
    index.close()


@pytest.mark.slow
def test_the_index_is_bounded_and_reads_a_file_still_being_written(recorded, tmp_path):
    full = RecordingIndex(recorded["path"])
    small = RecordingIndex(recorded["path"], max_messages=100)
    assert small.truncated and small.messages == 100 and not full.truncated
    data = recorded["path"].read_bytes()
    part = tmp_path / "part.mcap"
    part.write_bytes(data[: len(data) // 2])  # cut mid-record, as a recording in progress is on disk
    half = RecordingIndex(part)
    assert 0 < half.messages < full.messages and half.duration_s < full.duration_s
    assert half.state(half.duration_s).status is not None
    for idx in (full, small, half):
        idx.close()
    with pytest.raises(RecordingError, match="closed"):  # a state asked for after a close says so
        full.state(1.0)


def test_a_recording_of_the_json_format_still_replays():
    index = RecordingIndex(OLD_JSON_RECORDING)
    assert index.metadata["scenario"] == "holes" and index.duration_s == pytest.approx(4.0)
    assert index.topics["/tf:uav/base_link"] == 5 and index.arena is not None
    early, late = index.state(1.0), index.state(4.0)
    assert early.status["phase"] == "survey" and late.status["phase"] == "explore"
    np.testing.assert_allclose(late.transforms["uav/base_link"][:3, 3], [2.0, 1.0, 1.2])
    assert set(late.transforms) == {"uav/base_link", "robot_1/ground_truth", "robot_1/base_link"}
    np.testing.assert_allclose(late.obstacles, [[1, 1, 0.1], [1.1, 1, 0.2], [2, 2, 0.3]], atol=1e-6)
    assert early.grid is None and late.grid[1].shape == (6, 8) and late.grid[0].resolution == 0.5
    assert [(e["level"], e["message"]) for e in late.events] == [("info", "survey launched"),
                                                                  ("warning", "robot_1 replans")]
    assert "/robot_1/initial_pose" in late.poses and index.series[-1]["coverage"] == 0.5
    index.close()


def test_a_file_that_is_no_recording_is_refused(tmp_path):
    (tmp_path / "text.mcap").write_text("not an mcap file")
    with pytest.raises(RecordingError, match="bad magic"):
        RecordingIndex(tmp_path / "text.mcap")
    with open(tmp_path / "empty.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    with pytest.raises(RecordingError, match="no messages"):
        RecordingIndex(tmp_path / "empty.mcap")


# --- a real console --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A real console (with its 3D view) whose mission on SCENARIO flew, explored and ended."""
    rec_dir = tmp_path_factory.mktemp("console-rec")
    with ConsoleServer(scenario=SCENARIO, overrides=FAST + (f'recording.dir="{rec_dir}"',), view=True) as c:
        assert c.http.get("/api/replay/recordings").json() == {"recordings": [], "open": None}  # idle: nothing
        assert c.http.post("/api/survey", json={}).status_code == 200
        wait_for(lambda: c.status()["phase"] in ("map_initialised", "failed", "aborted"), timeout_s=300,
                 what="the survey to end")
        assert c.http.post("/api/explore", json={}).status_code == 200
        wait_for(lambda: c.status()["phase"] in ("done", "failed", "aborted"), timeout_s=300, what="the mission to end")
        assert c.status()["phase"] == "done", c.status()["last_error"]
        wait_for(lambda: c.console.recording().finished, timeout_s=60, what="the recording to close")
        c.rec_dir = rec_dir
        yield c


@pytest.mark.slow
def test_replay_routes_open_scrub_and_close_while_the_mission_stays_live(finished, tmp_path):
    c, http = finished, finished.http
    listed = http.get("/api/replay/recordings").json()
    assert [r["name"] for r in listed["recordings"]] == ["current"] and listed["recordings"][0]["finished"]
    assert http.get("/api/replay/state", params={"t": 1}).status_code == 404  # nothing open yet
    (c.rec_dir / "outside.txt").write_text("x")
    for bad in ("../outside.mcap", "/etc/passwd", "sub/x.mcap", "outside.txt", "missing.mcap", "", "..", "CURRENT"):
        r = http.post("/api/replay/open", json={"name": bad})
        assert r.status_code == 422, (bad, r.text)
        assert r.json()["detail"]["key"] == "name" and "current" in r.json()["detail"]["allowed"]

    info = http.post("/api/replay/open", json={"name": "current"}).json()
    assert info["scenario"] == SCENARIO and info["duration_s"] > 10 and not info["truncated"]
    assert {"/console/status", "/console/report", "/obstacles", "/map", "/tf:uav/base_link"} <= set(info["topics"])
    assert [p for _, p in info["phases"]][0] == "survey" and info["phases"][-1][1] == "done"
    assert http.get("/api/replay/recordings").json()["open"]["name"] == "current"

    early = http.get("/api/replay/state", params={"t": 1.0}).json()
    assert early["status"]["phase"] == "survey" and early["report"]["obstacles"]["detected_count"] == 0
    # the 3D view draws what was asked for last
    early_view = wait_for(lambda: (v := http.get("/api/replay/state", params={"t": 1.0}).json()["view"]) and
                          v["t"] == 1.0 and v, timeout_s=30, what="the 3D view at t = 1 s")
    assert early_view["map"] is None and early_view["site"] == SCENARIO
    end = info["duration_s"]
    late = http.get("/api/replay/state", params={"t": end}).json()
    assert late["status"]["phase"] == "done" and late["report"]["obstacles"]["detected_count"] == 3
    assert late["event_count"] > early["event_count"] and late["events"][-1]["t"] <= end
    late_view = wait_for(lambda: (v := http.get("/api/replay/state", params={"t": end}).json()["view"]) and
                         v["t"] == end and v, timeout_s=30, what="the 3D view at the end")
    assert late_view["map"]["known_cells"] > 0 and late_view["obstacle_points"] > early_view["obstacle_points"]
    assert late_view["frames_shown"] == ["/replay/ugv_estimate/robot_1", "/replay/ugv_live/robot_1"]
    # scrubbed back: what did not exist yet is gone from the view again
    back = wait_for(lambda: (v := http.get("/api/replay/state", params={"t": 1.0}).json()["view"]) and
                    v["t"] == 1.0 and v, timeout_s=30, what="the 3D view back at t = 1 s")
    assert back["map"] is None and back["frames_shown"] == [] and back["obstacle_points"] == early_view["obstacle_points"]
    assert back["uav_path_points"] == early_view["uav_path_points"] < late_view["uav_path_points"]
    assert http.get("/api/replay/state", params={"t": -1}).status_code == 422

    # the live mission is still commanded as before: the emergency stop engages and releases
    assert http.post("/api/estop", json={}).status_code == 200
    assert c.status()["estop"]
    assert http.post("/api/estop/release", json={}).status_code == 200
    assert not c.status()["estop"]

    assert http.post("/api/replay/close", json={}).json() == {"detail": "replay closed"}
    assert http.get("/api/replay/state", params={"t": 1}).status_code == 404
    assert c.app.state.live.replay is None
    assert http.post("/api/replay/close", json={}).json() == {"detail": "no replay was open"}


def test_the_replay_routes_need_the_token(monkeypatch):
    monkeypatch.delenv("UAVEXP_TOKEN", raising=False)
    with ConsoleServer(overrides=FAST, config_host="0.0.0.0", token="replay-token") as c:
        assert c.anon.post("/api/replay/open", json={"name": "current"}).status_code == 401
        assert c.anon.post("/api/replay/close", json={}).status_code == 401
        assert c.anon.get("/api/replay/recordings").status_code == 401
        assert c.http.get("/api/replay/recordings").status_code == 200
        r = c.http.post("/api/replay/open", json={"name": "current"})
        assert r.status_code == 422  # past the token: nothing recorded on this idle console


def _png(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)


@pytest.mark.slow
@pytest.mark.browser
def test_the_seek_bar_moves_the_tables_the_plot_and_the_3d_view(finished, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian chromium is not installed (make test installs it)")
    c, expect = finished, sync_api.expect
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = open_console_page(browser, c.login_url)
            expect(page.frame_locator("#viser").locator("canvas").first).to_be_attached(timeout=60_000)
            expect(page.locator("#replay-pick option[value=current]")).to_be_attached(timeout=15_000)
            expect(page.locator("#replay-banner")).to_be_hidden()
            page.select_option("#replay-pick", "current")
            page.click("#replay-open")
            expect(page.locator("#replay-banner")).to_be_visible(timeout=15_000)
            expect(page.locator("#replay-banner")).to_contain_text("REPLAY")
            expect(page.locator("#replay-banner")).to_contain_text("emergency stop")
            end = float(page.locator("#replay-seek").get_attribute("max"))
            assert end > 10

            view = page.locator("#viser")
            page.locator("#replay-seek").fill("1")  # early: the survey has just begun
            expect(page.locator("#replay-phase")).to_have_text("survey", timeout=15_000)
            expect(page.locator("body")).to_have_attribute("data-replay-t", "1", timeout=15_000)
            row = page.locator("#ugv-table tbody tr").first
            expect(row.locator("td.pos-err")).to_have_text("—")  # no estimate yet at 1 s
            expect(page.locator("#obstacle-table tbody")).not_to_contain_text("yes")
            wait_for(lambda: (c.http.get("/api/replay/state", params={"t": 1}).json()["view"] or {}).get("t") == 1.0,
                     timeout_s=30, what="the 3D view at t = 1 s")
            early = view.screenshot()

            page.locator("#replay-seek").fill(str(end))  # late: the mission has ended
            expect(page.locator("#replay-phase")).to_have_text("done", timeout=15_000)
            expect(row.locator("td.pos-err")).not_to_have_text("—", timeout=15_000)
            assert float(row.locator("td.pos-err").inner_text()) < 10.0  # cm, as the recorded report says
            expect(page.locator("#obstacle-table tbody")).to_contain_text("yes")
            expect(page.locator("#exploration")).to_contain_text("coverage")
            wait_for(lambda: (c.http.get("/api/replay/state", params={"t": end}).json()["view"] or {}).get("t") == end,
                     timeout_s=30, what="the 3D view at the end")
            # the browser's 3D view changes with the scene: the map and the obstacle cloud appear
            wait_for(lambda: np.abs(_png(view.screenshot()) - _png(early)).mean() > 1.0, timeout_s=60,
                     what="the 3D view to draw the late state")
            canvas = page.locator("#replay-plot")
            assert canvas.is_visible() and canvas.bounding_box()["width"] > 200

            # a replay never hides the emergency stop: it is there and acts on the live mission
            assert page.locator("#btn-estop").is_visible()
            page.click("#btn-estop")
            wait_for(lambda: c.status()["estop"], timeout_s=15, what="the emergency stop")
            assert c.http.post("/api/estop/release", json={}).status_code == 200

            notice = page.frame_locator("#viser").locator(".mantine-Notification-closeButton")
            if notice.count():  # headless Chromium's software WebGL notice, closed for the picture
                # dispatched, not clicked: its slide-in animation can keep a click waiting for it to be stable
                notice.first.dispatch_event("click")
                expect(notice).to_have_count(0, timeout=30_000)
            shot = tmp_path / "replay.png"
            page.screenshot(path=str(shot))
            if SCREENSHOT_COPY:
                Path(SCREENSHOT_COPY).parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(shot, SCREENSHOT_COPY)

            page.locator("#replay-seek").fill("1")  # scrubbed back: the tables follow backwards too
            expect(page.locator("#replay-phase")).to_have_text("survey", timeout=15_000)
            expect(row.locator("td.pos-err")).to_have_text("—", timeout=15_000)
            page.click("#replay-play")  # Play moves the seek bar on by itself
            page.wait_for_function("Number(document.body.dataset.replayT) > 3", timeout=30_000)
            page.click("#replay-play")
            expect(page.locator("#replay-play")).to_have_text("Play")

            page.click("#replay-live")  # back to live
            expect(page.locator("#replay-banner")).to_be_hidden(timeout=15_000)
            wait_for(lambda: c.http.get("/api/replay/state").status_code == 404, timeout_s=15, what="the replay to close")
            assert not page.evaluate("document.body.classList.contains('replaying')")
            assert not page.errors, page.errors
        finally:
            browser.close()


@pytest.mark.slow
def test_after_a_reset_the_previous_mission_and_files_by_name_replay(finished):
    c, http = finished, finished.http
    paths = set(http.get("/openapi.json").json()["paths"])
    assert {"/api/replay/recordings", "/api/replay/open", "/api/replay/state", "/api/replay/close"} <= paths
    assert http.post("/api/reset", json={}).status_code == 200
    wait_for(lambda: c.status()["phase"] == "idle", timeout_s=30, what="a new, idle mission")
    kept = c.console.records.previous.recording.path
    shutil.copyfile(kept, c.rec_dir / "copy-of-holes.mcap")  # a file left in recording.dir, chosen by name
    names = [r["name"] for r in http.get("/api/replay/recordings").json()["recordings"]]
    assert names == ["previous", "copy-of-holes.mcap"]  # the new mission has recorded nothing yet
    for name in names:
        info = http.post("/api/replay/open", json={"name": name}).json()
        assert info["name"] == name and info["phases"][-1][1] == "done"
        state = http.get("/api/replay/state", params={"t": info["duration_s"]}).json()
        assert state["status"]["phase"] == "done" and state["report"]["obstacles"]["detected_count"] == 3
    assert http.post("/api/replay/close", json={}).json() == {"detail": "replay closed"}


@pytest.mark.slow
def test_a_recording_of_the_json_format_replays_on_the_console(finished):
    c, http = finished, finished.http
    name = "2025-12-24T000000Z_holes_01d1.mcap"  # named as the console names its files
    shutil.copyfile(OLD_JSON_RECORDING, c.rec_dir / name)
    assert name in [r["name"] for r in http.get("/api/replay/recordings").json()["recordings"]]
    info = http.post("/api/replay/open", json={"name": name}).json()
    assert info["name"] == name and info["scenario"] == "holes" and info["duration_s"] == pytest.approx(4.0)
    state = http.get("/api/replay/state", params={"t": 4.0}).json()
    assert state["status"]["phase"] == "explore" and state["event_count"] == 2
    view = wait_for(lambda: (v := http.get("/api/replay/state", params={"t": 4.0}).json()["view"]) and
                    v["t"] == 4.0 and v, timeout_s=30, what="the 3D view of the old recording")
    assert view["obstacle_points"] == 3 and view["map"]["cells"] == 48 and view["arena"]["recorded"]
    assert http.post("/api/replay/close", json={}).json() == {"detail": "replay closed"}
