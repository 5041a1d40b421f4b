"""The web API against a real console (uvicorn on loopback, the real mission and simulator).

Every route; bad input (422 naming key, value and range; 409 on a conflicting launch; 401 off
loopback without the token); 20 WebSocket clients during a mission; schemathesis over OpenAPI.
The whole mission through to the merged-map downloads runs once, in tests/test_browser.py.
"""

from __future__ import annotations

import io
import json
import threading
import time
import zipfile

import numpy as np
import open3d as o3d
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from websockets.sync.client import connect

from app.web import view_proxy
from tests.console_server import FAST, RUNNING, ConsoleServer, wait_for


@pytest.fixture(scope="module")
def console():
    with ConsoleServer(overrides=FAST) as c:
        yield c


@pytest.fixture()
def idle(console):
    """The console with a fresh, idle mission."""
    r = console.http.post("/api/reset", json={})
    assert r.status_code == 200, r.text
    wait_for(lambda: console.status()["phase"] == "idle", timeout_s=30, what="an idle mission")
    console.wait_preflight()  # a launch before the vehicle and camera are heard is refused (409)
    return console


def _paths(console) -> set[str]:
    return set(console.http.get("/openapi.json").json()["paths"])


def test_page_health_docs_and_openapi(console):
    page = console.http.get("/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert "Launch survey" in page.text and "/static/app.js" in page.text
    for asset in ("/static/app.js", "/static/style.css"):
        assert console.http.get(asset).status_code == 200
    h = console.http.get("/api/health").json()
    assert h == {"status": "ok", "phase": h["phase"], "scenario": "full_two_ugvs", "viser_port": None, "viser_path": None,
                 "auth_required": False}
    assert console.http.get("/docs").status_code == 200
    assert {"/", "/api/health", "/api/status", "/api/scenarios", "/api/scenario", "/api/survey", "/api/explore",
            "/api/abort", "/api/reset", "/api/speed", "/api/params", "/api/params/schema", "/api/report",
            "/api/map.pgm", "/api/map.yaml", "/api/obstacles.ply", "/api/record.mcap", "/api/events"} <= _paths(console)


def test_status_reports_the_scenario_truth(idle):
    s = idle.status()
    assert s["phase"] == "idle" and 0.0 <= s["progress"] <= 1.0
    assert {"mode", "armed", "landed_state", "battery_pct", "altitude_m", "position", "link_up"} <= set(s["uav"])
    truth = {u.name: u for u in idle.console.runner.session.backend.scenario.ugvs}
    assert {u["name"] for u in s["ugvs"]} == set(truth)
    for u in s["ugvs"]:
        assert u["marker_id"] == truth[u["name"]].marker_id
        assert u["true_pose"] == pytest.approx(list(truth[u["name"]].pose), abs=1e-6)
        assert u["estimated_pose"] is None
    assert s["obstacle_count"] == 0


def test_scenarios_list_and_load(idle):
    r = idle.http.get("/api/scenarios").json()
    assert r["current"] == "full_two_ugvs" and {"full_two_ugvs", "full_three_ugvs_trapped"} <= set(r["available"])
    try:
        ok = idle.http.post("/api/scenario", json={"name": "full_three_ugvs_trapped"})
        assert ok.status_code == 200, ok.text
        assert idle.http.get("/api/scenarios").json()["current"] == "full_three_ugvs_trapped"
        assert len(idle.status()["ugvs"]) == 3
        bad = idle.http.post("/api/scenario", json={"name": "../../etc/passwd"})
        assert bad.status_code == 422
        d = bad.json()["detail"]
        assert d["key"] == "name" and d["value"] == "../../etc/passwd" and "full_two_ugvs" in d["allowed"]
        assert idle.http.post("/api/scenario", json={}).status_code == 422
        assert idle.http.get("/api/scenarios").json()["current"] == "full_three_ugvs_trapped"
    finally:
        assert idle.http.post("/api/scenario", json={"name": "full_two_ugvs"}).status_code == 200


def test_params_patch_is_checked_and_all_or_nothing(idle):
    http = idle.http
    before = http.get("/api/params").json()
    assert before["obstacles"]["plane_threshold_m"] == 0.02 and before["server"]["token"] == ""
    schema = http.get("/api/params/schema").json()
    plane = next(p for p in schema["obstacles"] if p["key"] == "plane_threshold_m")
    assert (plane["min"], plane["max"], plane["unit"]) == (0.002, 0.1, "m")

    ok = http.patch("/api/params", json={"obstacles": {"plane_threshold_m": 0.01}})
    assert ok.status_code == 200 and ok.json()["obstacles"]["plane_threshold_m"] == 0.01
    assert http.get("/api/params").json()["obstacles"]["plane_threshold_m"] == 0.01
    assert idle.console.mission.config.obstacles.plane_threshold_m == 0.01

    # one bad value among good ones: 422 naming key, value and range; nothing changes
    bad = http.patch("/api/params", json={"obstacles": {"voxel_m": 0.02, "plane_threshold_m": 5.0}})
    assert bad.status_code == 422
    d = bad.json()["detail"]
    assert d["key"] == "obstacles.plane_threshold_m" and d["value"] == 5.0
    assert "0.002" in d["allowed"] and "0.1" in d["allowed"]
    after = http.get("/api/params").json()
    assert after["obstacles"]["voxel_m"] == before["obstacles"]["voxel_m"]
    assert after["obstacles"]["plane_threshold_m"] == 0.01

    for body, key in (({"obstacles": {"no_such_key": 1}}, "obstacles.no_such_key"),
                      ({"nosection": {"a": 1}}, "nosection"),
                      ({"obstacles": {"dbscan_min_points": 2.5}}, "obstacles.dbscan_min_points"),
                      ({"obstacles": {"mode": "magic"}}, "obstacles.mode"),
                      ({"server": {"port": 9}}, "server")):
        r = http.patch("/api/params", json=body)
        assert r.status_code == 422 and r.json()["detail"]["key"] == key, (body, r.text)
    assert http.patch("/api/params", json=[1, 2]).status_code == 422
    assert http.get("/api/params").json() == after
    assert http.patch("/api/params", json={"obstacles": {"plane_threshold_m": 0.02}}).status_code == 200


def test_speed_is_checked(idle):
    assert idle.http.put("/api/speed", json={"speed": 5}).json() == {"speed": 5.0}
    assert idle.status()["speed"] == 5.0
    for bad in (0.0, -1.0, 1000.0):
        r = idle.http.put("/api/speed", json={"speed": bad})
        assert r.status_code == 422 and r.json()["detail"]["key"] == "sim.speed", r.text
    assert idle.http.put("/api/speed", json={"speed": "fast"}).status_code == 422
    assert idle.status()["speed"] == 5.0
    assert idle.http.put("/api/speed", json={"speed": 100}).status_code == 200


def test_conflicting_launches_are_409_and_abort_reset_recover(idle):
    http = idle.http
    assert http.post("/api/explore", json={}).status_code == 409  # no map yet
    resume = http.post("/api/survey/resume", json={})  # nothing interrupted
    assert resume.status_code == 409 and "no interrupted survey" in resume.json()["detail"]
    assert idle.status()["uav"]["survey_interrupted"] is False
    assert http.get("/api/map.pgm").status_code == 404
    assert http.get("/api/map.yaml").status_code == 404
    r = http.post("/api/survey", json={})
    assert r.status_code == 200, r.text
    assert http.post("/api/survey", json={}).status_code == 409
    conflict = http.post("/api/scenario", json={"name": "full_three_ugvs_trapped"})
    assert conflict.status_code == 409 and "abort" in conflict.json()["detail"]
    assert http.get("/api/scenarios").json()["current"] == "full_two_ugvs"
    assert http.post("/api/abort", json={}).status_code == 200
    wait_for(lambda: idle.status()["phase"] in ("aborted", "failed"), timeout_s=30, what="the abort")
    events = http.get("/api/events").json()
    assert events and [e["seq"] for e in events] == sorted(e["seq"] for e in events)
    assert any("abort" in e["message"].lower() for e in events)
    later = http.get("/api/events", params={"since": events[-1]["seq"]}).json()  # the aborted UAV still reports
    assert later[0] == events[-1] and [e["seq"] for e in later] == list(range(events[-1]["seq"], later[-1]["seq"] + 1))
    assert http.get("/api/events", params={"since": -1}).status_code == 422
    report = http.get("/api/report").json()  # partial: the survey never finished
    assert {"scenario", "seed", "config", "localization", "obstacles", "exploration", "timing", "success"} <= set(report)
    assert report["scenario"] == "full_two_ugvs" and report["success"]["all"] is False
    assert http.post("/api/reset", json={}).status_code == 200
    assert idle.status()["phase"] == "idle"


def test_a_failure_mid_survey_fails_the_mission_visibly_and_the_console_stays_usable(idle):
    http = idle.http
    assert http.post("/api/survey", json={}).status_code == 200
    wait_for(lambda: (idle.status()["uav"]["altitude_m"] or 0.0) > 1.0, timeout_s=120, what="the UAV at survey height")
    mission = idle.console.mission

    def broken(*args, **kwargs):
        raise RuntimeError("injected depth pipeline failure")

    mission.obstacles.process = broken  # the next depth frame raises inside the mission's step
    wait_for(lambda: idle.status()["phase"] == "failed", timeout_s=120, what="the mission to fail")
    s = idle.status()
    assert "RuntimeError: injected depth pipeline failure" in s["last_error"] and "phase survey" in s["last_error"]
    errors = [e for e in http.get("/api/events").json() if e["level"] == "error"]
    assert any("injected depth pipeline failure" in e["message"] for e in errors)
    # the runner lives on: the world and the ground link keep stepping, and the UAV is landed
    t = s["sim_time_s"]
    wait_for(lambda: idle.status()["sim_time_s"] > t + 2.0, timeout_s=60, what="the world to step on")
    wait_for(lambda: idle.status()["uav"]["mode"] == "AUTO.LAND" or not idle.status()["uav"]["armed"],
             timeout_s=60, what="the UAV to land")
    report = http.get("/api/report")
    assert report.status_code == 200 and report.json()["phase"] == "failed"
    assert http.post("/api/survey/resume", json={}).status_code == 409  # a crashed mission is not flown on
    assert http.post("/api/reset", json={}).status_code == 200
    wait_for(lambda: idle.status()["phase"] == "idle" and not idle.status()["last_error"], timeout_s=30,
             what="a fresh mission")
    idle.wait_preflight()
    assert idle.console.mission is not mission and http.post("/api/survey", json={}).status_code == 200
    wait_for(lambda: idle.status()["progress"] > 0.0, timeout_s=120, what="the new survey to fly")
    assert http.post("/api/abort", json={}).status_code == 200


def _check_partial_exports(console, tmp_path) -> None:
    """An aborted survey still exports its obstacle cloud (Open3D reads it) and its recording (mcap reads it)."""
    ply = console.http.get("/api/obstacles.ply")
    assert ply.status_code == 200 and ply.headers["content-disposition"] == 'attachment; filename="obstacles.ply"'
    (tmp_path / "obstacles.ply").write_bytes(ply.content)
    pts = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "obstacles.ply")).points)
    # the arena's wall bases are left out by default, and come with ?walls=true
    np.testing.assert_allclose(pts, console.console.mission.obstacle_cloud_without_walls(), atol=1e-6)
    (tmp_path / "all.ply").write_bytes(console.http.get("/api/obstacles.ply", params={"walls": "true"}).content)
    every = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "all.ply")).points)
    np.testing.assert_allclose(every, console.console.mission.obstacle_cloud(), atol=1e-6)
    # the recording closes (summary written) at the mission's first step after it ended
    wait_for(lambda: console.console.recording().finished, timeout_s=30, what="the recording to close")
    rec = console.http.get("/api/record.mcap")
    assert rec.status_code == 200
    reader = make_reader(io.BytesIO(rec.content))
    assert "foxglove.Log" in {s.name for s in reader.get_summary().schemas.values()}
    uav = [m.log_time * 1e-9 for _, _, m in reader.iter_messages(topics=["/tf"])
           if json.loads(m.data)["child_frame_id"] == "uav/base_link"]
    # sampled on simulated time: at 20x the UAV pose is still there every 0.1 s of the flight
    assert len(uav) > 50 and np.median(np.diff(uav)) == pytest.approx(0.1, abs=0.011)
    bag = console.http.get("/api/record.bag.zip")  # the same mission as a rosbag2, read by rosbags
    assert bag.status_code == 200 and bag.headers["content-type"] == "application/zip"
    zipfile.ZipFile(io.BytesIO(bag.content)).extractall(tmp_path)
    (bag_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert {p.suffix for p in bag_dir.iterdir()} == {".yaml", ".mcap"}
    with AnyReader([bag_dir], default_typestore=get_typestore(Stores.ROS2_KILTED)) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types["/tf"] == "tf2_msgs/msg/TFMessage" and types["/rosout"] == "rcl_interfaces/msg/Log"
        assert types["/uav/obstacles"] == "sensor_msgs/msg/PointCloud2"
        logs = [reader.deserialize(raw, c.msgtype).msg for c, _, raw in
                reader.messages(connections=[c for c in reader.connections if c.topic == "/rosout"])]
        assert any("abort" in m.lower() for m in logs)
        tf = [reader.deserialize(raw, c.msgtype) for c, _, raw in
              reader.messages(connections=[c for c in reader.connections if c.topic == "/tf"])]
        assert len(tf) > 50 and tf[-1].transforms[0].child_frame_id == "uav/base_link"


def _ws_client(url: str, out: list, stop: threading.Event, errors: list) -> None:
    try:
        with connect(url, open_timeout=30) as ws:
            while not stop.is_set():
                out.append(json.loads(ws.recv(timeout=10)))
    except Exception as exc:  # reported by the test
        if not stop.is_set():
            errors.append(exc)


@pytest.mark.slow
def test_twenty_websocket_clients_and_status_during_a_survey(idle, tmp_path):
    # the latency is printed, not bounded: a wall-clock bound fails on a loaded machine (it did, at
    # load 14-17); bench/console_load.py measures p50/p99 under the load instead
    url = idle.url.replace("http", "ws") + "/api/events"
    stop, errors = threading.Event(), []
    inboxes = [[] for _ in range(20)]
    threads = [threading.Thread(target=_ws_client, args=(url, box, stop, errors), daemon=True) for box in inboxes]
    for t in threads:
        t.start()
    try:
        wait_for(lambda: all(box for box in inboxes), timeout_s=30, what="20 WebSocket hellos")
        assert idle.http.post("/api/survey", json={}).status_code == 200
        wait_for(lambda: (s := idle.status())["phase"] == "survey" and s["uav"]["armed"], timeout_s=60,
                 what="the UAV to arm for the survey")
        # the segmentation threshold changes live, for the next frames of this flight
        r = idle.http.patch("/api/params", json={"obstacles": {"plane_threshold_m": 0.01}})
        assert r.status_code == 200, r.text
        assert idle.console.mission.obstacles.params.plane_threshold_m == 0.01
        latencies = []
        for _ in range(300):
            t0 = time.perf_counter()
            r = idle.http.get("/api/status")
            latencies.append(time.perf_counter() - t0)
            assert r.status_code == 200
            time.sleep(0.01)
        assert idle.status()["phase"] == "survey", "the survey ended before the measurement did"
        p99 = float(np.percentile(latencies, 99))
        print(f"/api/status during a survey with 20 WebSocket clients: median {1000 * np.median(latencies):.1f} ms, "
              f"p99 {1000 * p99:.1f} ms over {len(latencies)} requests")
        n_updates = [sum(m["type"] == "update" for m in box) for box in inboxes]
    finally:
        idle.http.post("/api/abort", json={})
        idle.http.patch("/api/params", json={"obstacles": {"plane_threshold_m": 0.02}})
        stop.set()
        for t in threads:
            t.join(timeout=15)
    assert not errors, errors
    wait_for(lambda: idle.status()["phase"] not in RUNNING, timeout_s=30, what="the abort")
    _check_partial_exports(idle, tmp_path)
    assert all(box[0]["type"] == "hello" for box in inboxes)
    assert min(n_updates) >= 5, n_updates  # every client kept receiving the live feed
    phases = {m["status"]["phase"] for box in inboxes for m in box if "status" in m}
    assert "survey" in phases
    assert any("survey" in e["message"].lower() for box in inboxes for m in box for e in m.get("events", []))


def _auth_server(**kw) -> ConsoleServer:
    return ConsoleServer(overrides=FAST, config_host="0.0.0.0", **kw)


def test_token_required_off_loopback(monkeypatch):
    monkeypatch.delenv("UAVEXP_TOKEN", raising=False)
    with _auth_server(token="s3cret-token") as c:
        assert c.http.get("/api/health").json()["auth_required"] is True
        assert c.http.get("/api/status").status_code == 200  # reading stays open
        for method, path, body in (("post", "/api/survey", {}), ("post", "/api/abort", {}),
                                   ("post", "/api/reset", {}), ("post", "/api/explore", {}),
                                   ("post", "/api/scenario", {"name": "full_two_ugvs"}),
                                   ("put", "/api/speed", {"speed": 5}),
                                   ("patch", "/api/params", {"obstacles": {"plane_threshold_m": 0.01}})):
            r = c.http.request(method, path, json=body)
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", (path, r.text)
            r = c.http.request(method, path, json=body, headers={"Authorization": "Bearer wrong"})
            assert r.status_code == 401, path
        assert c.console.mission.config.obstacles.plane_threshold_m == 0.02 and c.status()["phase"] == "idle"
        ok = c.http.put("/api/speed", json={"speed": 5}, headers={"Authorization": "Bearer s3cret-token"})
        assert ok.status_code == 200


def test_token_from_environment_and_none_configured(monkeypatch):
    monkeypatch.setenv("UAVEXP_TOKEN", "from-env")
    with _auth_server() as c:
        assert c.http.put("/api/speed", json={"speed": 5}).status_code == 401
        assert c.http.put("/api/speed", json={"speed": 5}, headers={"Authorization": "Bearer from-env"}).status_code == 200
    monkeypatch.delenv("UAVEXP_TOKEN")
    with _auth_server() as c:  # off loopback with no token at all: nothing may change it
        assert c.http.put("/api/speed", json={"speed": 5}, headers={"Authorization": "Bearer anything"}).status_code == 401
        assert c.http.post("/api/abort", json={}).status_code == 401


@pytest.mark.slow
def test_schemathesis_finds_no_server_error():
    schemathesis = pytest.importorskip("schemathesis")
    with ConsoleServer(overrides=FAST) as console:  # its own console: generated changes stay in it
        _fuzz(schemathesis, console)


def _fuzz(schemathesis, console: ConsoleServer) -> None:
    """Every operation with generated inputs: no 5xx, and every response matches its declared schema."""
    from hypothesis import HealthCheck, given, settings
    from schemathesis.checks import not_a_server_error, response_schema_conformance

    schema = schemathesis.openapi.from_url(console.url + "/openapi.json")
    failures, operations, calls = [], 0, []
    for result in schema.get_all_operations():
        operation = result.ok()
        operations += 1

        @settings(max_examples=20, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(case=operation.as_strategy())
        def run(case):
            calls.append(case.path)
            case.call_and_validate(base_url=console.url, checks=[not_a_server_error, response_schema_conformance])
            if console.status()["phase"] in RUNNING:  # a generated launch must not leave a flight running
                console.http.post("/api/abort", json={})

        try:
            run()
        except (Exception, BaseExceptionGroup) as exc:  # schemathesis reports as an exception group
            failures.append(f"{operation.label}: {exc!r}")
    console.http.post("/api/abort", json={})
    assert operations >= 15 and len(calls) > 5 * operations
    assert not failures, "\n\n".join(failures[:5])


def test_malformed_writes_are_refused_with_the_documented_body_and_change_nothing(idle):
    http = idle.http
    speed = idle.status()["speed"]
    for bad in (True, "5", None, [5]):
        r = http.put("/api/speed", json={"speed": bad})
        assert r.status_code == 422, (bad, r.text)
        d = r.json()["detail"]
        assert set(d) == {"key", "value", "allowed", "message"} and d["key"] == "speed"
    r = http.post("/api/scenario", json={})
    assert r.status_code == 422 and r.json()["detail"]["key"] == "name"
    huge = "x" * 10_000_000
    r = http.patch("/api/params", content=f'{{"obstacles": {{"mode": "{huge}"}}}}',
                   headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and len(r.content) < 1000
    r = http.patch("/api/params", json={"obstacles": {"mode": "y" * 50_000}})
    assert r.status_code == 422 and len(r.content) < 2000  # echoed once, cut short
    assert http.post("/api/survey", content=b"", headers={"Content-Type": "text/plain"}).status_code == 415
    assert idle.status()["speed"] == speed and idle.status()["phase"] == "idle"
    assert http.get("/api/params").json()["obstacles"]["mode"] == "default"


def test_no_response_holds_the_token(monkeypatch):
    monkeypatch.delenv("UAVEXP_TOKEN", raising=False)
    with _auth_server(token="s3cret-token") as c:
        for path in ("/api/report", "/api/params", "/api/status", "/api/health", "/openapi.json"):
            assert "s3cret-token" not in c.http.get(path).text, path
        assert c.http.get("/api/report").json()["config"]["server"]["token"] == "***"


def _mcap_topics(content: bytes) -> set[str]:
    return {ch.topic for _, ch, _ in make_reader(io.BytesIO(content)).iter_messages()}


def test_idle_records_nothing_and_reset_keeps_the_last_mission_until_the_next_one_ends(idle):
    http, console = idle.http, idle.console
    time.sleep(1.0)
    assert http.get("/api/record.mcap").status_code == 404  # idle: nothing recorded
    assert console.recording() is None
    kept = 0 if console.records.previous is None else 1  # earlier tests' mission, kept after their reset
    assert len(list(console.records.dir.glob("*.mcap"))) == kept
    assert http.post("/api/survey", json={}).status_code == 200
    wait_for(lambda: console.recording() is not None and console.recording().messages > 50, timeout_s=60,
             what="the survey's first recorded samples")
    live = http.get("/api/record.mcap")  # mid-mission: the file so far, closed as valid MCAP
    assert live.status_code == 200 and {"/tf", "/events"} <= _mcap_topics(live.content)
    assert http.post("/api/reset", json={}).status_code == 200
    s = idle.status()
    assert s["phase"] == "idle" and s["previous_mission"] == "full_two_ugvs"
    kept = http.get("/api/previous/report").json()
    assert kept["phase"] == "aborted" and kept["config"]["server"]["token"] in ("", "***")
    prev = http.get("/api/previous/record.mcap")
    assert prev.status_code == 200 and make_reader(io.BytesIO(prev.content)).get_summary().statistics.message_count > 50
    assert http.get("/api/record.mcap").status_code == 404  # the new mission has recorded nothing yet
    # the next mission ends: the previous one is let go, its file deleted
    idle.wait_preflight()
    assert http.post("/api/survey", json={}).status_code == 200
    assert http.post("/api/abort", json={}).status_code == 200
    wait_for(lambda: idle.status()["previous_mission"] is None, timeout_s=30, what="the previous mission to go")
    assert http.get("/api/previous/report").status_code == 404
    assert len(list(console.records.dir.glob("*.mcap"))) == 1


def test_an_exposed_console_serves_the_3d_view_behind_its_token(monkeypatch):
    import viser
    monkeypatch.delenv("UAVEXP_TOKEN", raising=False)
    with ConsoleServer(overrides=FAST, config_host="0.0.0.0", token="view-token", view=True) as c:
        health = c.http.get("/api/health").json()
        assert health["viser_path"] == "/viser/"
        assert c.http.get("/viser/").status_code == 401  # no cookie
        assert c.http.post("/api/session", json={}).status_code == 401  # no token
        r = c.http.post("/api/session", json={}, headers={"Authorization": "Bearer view-token"})
        assert r.status_code == 200 and "view-token" not in r.headers["set-cookie"]
        page = c.http.get("/viser/")  # the cookie now travels with the client
        assert page.status_code == 200 and "<html" in page.text.lower()
        url = c.url.replace("http", "ws") + "/viser"
        cookie = {"Cookie": f"{view_proxy.COOKIE}={c.http.cookies[view_proxy.COOKIE]}"}
        with connect(url, additional_headers=cookie, subprotocols=[f"viser-v{viser.__version__}"],
                     open_timeout=30) as ws:
            assert ws.recv(timeout=30)  # viser's first messages, through the proxy
        for headers in ({}, {**cookie, "Origin": "http://127.0.0.1:1"}):  # no cookie; another site's page
            with pytest.raises(Exception):
                with connect(url, additional_headers=headers, open_timeout=30) as ws:
                    ws.recv(timeout=10)


def test_the_emergency_stop_route_holds_until_released(idle):
    http = idle.http
    assert http.post("/api/survey", json={}).status_code == 200
    assert http.post("/api/estop", json={}).status_code == 200
    s = idle.status()
    assert s["estop"] and s["phase"] == "aborted"
    for path, body in (("/api/survey", {}), ("/api/reset", {}), ("/api/scenario", {"name": "holes"})):
        r = http.post(path, json=body)
        assert r.status_code == 409 and "emergency stop" in r.json()["detail"], path
    assert http.post("/api/estop/release", json={}).status_code == 200
    assert not idle.status()["estop"]
    assert http.post("/api/reset", json={}).status_code == 200


def test_a_generated_token_goes_to_a_private_file_not_to_the_log(monkeypatch, tmp_path, caplog):
    import os
    import stat

    import uvicorn

    from app.backends.sim import SimProvider
    from app.config import load_config
    from app.sim.scenario import load_scenario
    from app.web.server import serve

    monkeypatch.delenv("UAVEXP_TOKEN", raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    monkeypatch.setattr(uvicorn, "run", lambda *a, **kw: None)  # no server: only what serve() says and writes
    try:
        with caplog.at_level("INFO"):
            serve(load_config(overrides=["server.host=0.0.0.0"]), SimProvider(load_scenario("full_two_ugvs")))
    finally:
        token = os.environ.pop("UAVEXP_TOKEN", "")  # serve() sets it for its own process
    path = tmp_path / "uavexp" / "token"
    assert path.read_text().strip() == token and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert str(path) in caplog.text and token not in caplog.text
