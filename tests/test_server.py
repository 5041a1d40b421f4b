"""The web API against a real console (uvicorn on loopback, the real mission and simulator).

Every route; bad input (422 naming key, value and range; 409 on a conflicting launch; 401 without
the token, loopback too); 20 WebSocket clients during a mission; schemathesis over OpenAPI.
The whole mission through to the merged-map downloads runs once, in tests/test_browser.py.
"""

from __future__ import annotations

import io
import json
import re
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

from tests.console_server import FAST, RUNNING, ConsoleServer, wait_for
from tests.foxglove_decode import decode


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
                 "auth_required": True, "exposed": False, "tls": False, "warnings": [],
                 "instance_id": h["instance_id"]}
    assert re.fullmatch(r"[0-9a-f]{16}", h["instance_id"])  # random per server: the page tells a restart by it
    assert console.http.get("/docs").status_code == 200
    assert {"/", "/api/health", "/api/status", "/api/scenarios", "/api/scenario", "/api/survey", "/api/explore",
            "/api/abort", "/api/reset", "/api/speed", "/api/params", "/api/params/schema", "/api/report",
            "/api/map.pgm", "/api/map.yaml", "/api/obstacles.ply", "/api/record.mcap", "/api/events"} <= _paths(console)


def test_status_reports_the_scenario_truth(idle):
    s = idle.status()
    assert s["phase"] == "idle" and 0.0 <= s["progress"] <= 1.0
    assert {"mode", "armed", "landed_state", "battery_pct", "altitude_m", "position", "link_up"} <= set(s["uav"])
    truth = {u.name: u for u in idle.provider.world(idle.console.runner.session.backend).scenario.ugvs}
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
    assert before["obstacles"]["plane_threshold_m"] == 0.02 and before["server"]["token"] == "***"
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
        assert r.status_code == 422 and r.json()["detail"]["key"] == "sim.world.speed", r.text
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

    mission._obstacles.process = broken  # the next depth frame raises inside the mission's step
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
    np.testing.assert_allclose(pts, console.console.mission.snapshot().obstacle_cloud_without_walls, atol=1e-6)
    (tmp_path / "all.ply").write_bytes(console.http.get("/api/obstacles.ply", params={"walls": "true"}).content)
    every = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "all.ply")).points)
    np.testing.assert_allclose(every, console.console.mission.snapshot().obstacle_cloud, atol=1e-6)
    # the recording closes (summary written) at the mission's first step after it ended
    wait_for(lambda: console.console.recording().finished, timeout_s=30, what="the recording to close")
    rec = console.http.get("/api/record.mcap")
    assert rec.status_code == 200
    reader = make_reader(io.BytesIO(rec.content))
    assert "foxglove.Log" in {s.name for s in reader.get_summary().schemas.values()}
    uav = [m.log_time * 1e-9 for schema, channel, m in reader.iter_messages(topics=["/tf"])
           if decode(channel.message_encoding, schema, m.data)["child_frame_id"] == "uav/base_link"]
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
        uav = [m for m in tf if m.transforms[0].child_frame_id == "uav/base_link"]
        assert len(uav) > 50 and all(m.transforms[0].header.frame_id == "map" for m in uav)


def _ws_client(url: str, token: str, out: list, stop: threading.Event, errors: list) -> None:
    try:
        with connect(url, open_timeout=30, additional_headers={"Authorization": f"Bearer {token}"}) as ws:
            while not stop.is_set():
                out.append(json.loads(ws.recv(timeout=10)))
    except Exception as exc:  # reported by the test
        if not stop.is_set():
            errors.append(exc)


@pytest.mark.slow
def test_twenty_websocket_clients_and_status_during_a_survey(idle, tmp_path):
    # the latency is printed, not bounded: a wall-clock bound fails on a loaded machine (it did, at
    # load 14-17); bench/console_load.py measures p50/p99 under the issue's load instead
    url = idle.url.replace("http", "ws") + "/api/events"
    stop, errors = threading.Event(), []
    inboxes = [[] for _ in range(20)]
    threads = [threading.Thread(target=_ws_client, args=(url, idle.token, box, stop, errors), daemon=True) for box in inboxes]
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
        assert idle.console.mission._obstacles.params.plane_threshold_m == 0.01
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
    assert {box[0]["instance_id"] for box in inboxes} == {idle.http.get("/api/health").json()["instance_id"]}
    assert min(n_updates) >= 5, n_updates  # every client kept receiving the live feed
    phases = {m["status"]["phase"] for box in inboxes for m in box if "status" in m}
    assert "survey" in phases
    assert any("survey" in e["message"].lower() for box in inboxes for m in box for e in m.get("events", []))


# what a visitor without the token may reach: the page's redirect to the login form, the form, the login
PUBLIC = {("GET", "/"), ("GET", "/login"), ("POST", "/api/session")}


def _operations(c: ConsoleServer) -> list[tuple[str, str]]:
    """(method, path) of every documented route, path parameters filled with a harmless value."""
    out = []
    for path, ops in c.http.get("/openapi.json").json()["paths"].items():
        filled = path.replace("{name}", "a").replace("{path}", "x")
        out += [(m.upper(), filled) for m in ops if m in ("get", "post", "put", "patch", "delete")]
    return out


@pytest.mark.parametrize("host", ["127.0.0.1", "0.0.0.0"])
def test_every_route_needs_the_token_loopback_too(host, monkeypatch):
    monkeypatch.delenv("UAVEXP_TOKEN", raising=False)
    with ConsoleServer(overrides=FAST, config_host=host, token="s3cret-token") as c:
        operations = _operations(c)
        assert len(operations) > 30
        for method, path in operations:
            for client, headers in ((c.anon, {}), (c.anon, {"Authorization": "Bearer wrong"}),
                                    (c.anon, {"Cookie": "uavexp_session=1.forged.00"})):
                r = client.request(method, path, json={} if method != "GET" else None, headers=headers)
                if (method, path) in PUBLIC and path != "/api/session":
                    assert r.status_code in (200, 303), (method, path, r.status_code)
                    continue
                assert r.status_code == 401, (method, path, r.status_code, r.text)
                assert "s3cret-token" not in r.text
        for path in ("/api/events", "/api/camera/depth.ws", "/view/forged/"):  # the WebSockets too
            with pytest.raises(Exception):
                with connect(c.url.replace("http", "ws") + path, open_timeout=30) as ws:
                    ws.recv(timeout=10)
        assert c.console.mission.config.obstacles.plane_threshold_m == 0.02 and c.status()["phase"] == "idle"
        assert c.anon.get("/", follow_redirects=False).headers["location"] == "/login"
        # the printed URL: a session cookie (HttpOnly, no token in it) and the token out of the address
        r = c.anon.get("/?token=s3cret-token", follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "/"
        cookie = r.headers["set-cookie"]
        assert "HttpOnly" in cookie and "SameSite=strict" in cookie and "s3cret-token" not in cookie
        assert c.anon.get("/api/status").status_code == 200  # the cookie travels with the client
        assert c.anon.post("/api/session/logout", json={}).status_code == 200
        c.anon.cookies.clear()
        assert c.anon.get("/?token=wrong", follow_redirects=False).headers["location"].startswith("/login")


def test_a_logged_out_session_cookie_opens_nothing(idle):
    r = idle.anon.post("/api/session", json={"token": idle.token})
    assert r.status_code == 200
    value = idle.anon.cookies["uavexp_session"]
    assert idle.anon.get("/api/report").status_code == 200
    assert idle.anon.post("/api/session/logout", json={}).status_code == 200
    replayed = {"Cookie": f"uavexp_session={value}"}  # a copy of the cookie, kept by someone
    assert idle.anon.get("/api/report", headers=replayed).status_code == 401


def test_a_session_outlives_a_restart_of_the_console_but_not_a_logout_or_a_new_token(tmp_path):
    import stat

    from app.web.auth import Sessions

    def console(token="t0ken", keep=tmp_path):  # one console process's sessions
        return Sessions(token, hours=1, secure=False, keep=keep)

    first = console()
    kept, dropped = first.issue(), first.issue()
    assert console().cookie_ok(kept) and console().cookie_ok(dropped)  # restarted: the operator stays in
    assert stat.S_IMODE((tmp_path / "cookie_secret").stat().st_mode) == 0o600
    assert "t0ken" not in (tmp_path / "cookie_secret").read_text()
    first.revoke(dropped)
    again = console()
    assert again.cookie_ok(kept) and not again.cookie_ok(dropped)  # the logout is remembered
    assert not console(token="another").cookie_ok(kept)  # a new token ends every session
    assert not console(keep=None).cookie_ok(kept)  # nothing kept: sessions end with the process
    (tmp_path / "cookie_secret").chmod(0o644)  # readable by others: not trusted, a new secret
    assert not console().cookie_ok(kept)


def test_a_session_cookie_expires(monkeypatch):
    import app.web.auth as auth

    with ConsoleServer(overrides=FAST) as c:
        assert c.anon.post("/api/session", json={"token": c.token}).status_code == 200
        assert c.anon.get("/api/status").status_code == 200
        hours = c.config.server.session_hours
        later = time.time() + hours * 3600 + 60
        monkeypatch.setattr(auth.time, "time", lambda: later)
        assert c.anon.get("/api/status").status_code == 401
        assert c.http.get("/api/status").status_code == 200  # the bearer token does not expire


def test_token_from_the_environment_or_the_private_file(monkeypatch, tmp_path):
    import os
    import stat

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    monkeypatch.setenv("UAVEXP_TOKEN", "from-env")
    with ConsoleServer(overrides=FAST, token="") as c:  # none configured
        assert c.anon.put("/api/speed", json={"speed": 5}).status_code == 401
        r = c.anon.put("/api/speed", json={"speed": 5}, headers={"Authorization": "Bearer from-env"})
        assert r.status_code == 200
    monkeypatch.delenv("UAVEXP_TOKEN")
    with ConsoleServer(overrides=FAST, token="") as c:  # nothing given: generated into the private file
        path = tmp_path / "uavexp" / "token"
        token = path.read_text().strip()
        assert len(token) >= 24 and stat.S_IMODE(path.stat().st_mode) == 0o600
        assert c.anon.put("/api/speed", json={"speed": 5},
                          headers={"Authorization": f"Bearer {token}"}).status_code == 200
    with ConsoleServer(overrides=FAST, token="") as c:  # a restarted console keeps the file's token
        assert path.read_text().strip() == token
        assert c.anon.get("/api/status", headers={"Authorization": f"Bearer {token}"}).status_code == 200
    os.chmod(path, 0o644)  # readable by others: not trusted, a new one is made
    with ConsoleServer(overrides=FAST, token=""):
        assert path.read_text().strip() != token and stat.S_IMODE(path.stat().st_mode) == 0o600


@pytest.mark.slow
def test_schemathesis_finds_no_server_error():
    schemathesis = pytest.importorskip("schemathesis")
    with ConsoleServer(overrides=FAST) as console:  # its own console: generated changes stay in it
        _fuzz(schemathesis, console)


def _fuzz(schemathesis, console: ConsoleServer) -> None:
    """Every operation with generated inputs: no 5xx, and every response matches its declared schema."""
    from hypothesis import HealthCheck, given, settings
    from schemathesis.checks import not_a_server_error, response_schema_conformance

    auth = {"Authorization": f"Bearer {console.token}"}
    schema = schemathesis.openapi.from_url(console.url + "/openapi.json", headers=auth)
    failures, operations, calls = [], 0, []
    for result in schema.get_all_operations():
        operation = result.ok()
        operations += 1

        @settings(max_examples=20, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(case=operation.as_strategy())
        def run(case):
            calls.append(case.path)
            case.call_and_validate(base_url=console.url, headers=auth,
                                   checks=[not_a_server_error, response_schema_conformance])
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


def _mcap_topics(content: bytes) -> set[str]:
    return {ch.topic for _, ch, _ in make_reader(io.BytesIO(content)).iter_messages()}


def test_idle_records_nothing_and_reset_keeps_the_last_mission_until_the_next_one_ends(idle):
    """The previous mission's links last until the next mission ends; its file is never deleted
    (issue 22: recordings are the operator's), and each mission has a file of its own."""
    http, console = idle.http, idle.console
    before = {p.name for p in console.records.dir.glob("*.mcap")}  # earlier tests' missions: all kept
    time.sleep(1.0)
    assert http.get("/api/record.mcap").status_code == 404  # idle: nothing recorded
    assert console.recording() is None
    assert {p.name for p in console.records.dir.glob("*.mcap")} == before
    assert http.post("/api/survey", json={}).status_code == 200
    wait_for(lambda: console.recording() is not None and console.recording().messages > 50, timeout_s=60,
             what="the survey's first recorded samples")
    first = console.recording().path
    assert first.name not in before
    live = http.get("/api/record.mcap")  # mid-mission: the file so far, closed as valid MCAP
    assert live.status_code == 200 and {"/tf", "/events"} <= _mcap_topics(live.content)
    assert http.post("/api/reset", json={}).status_code == 200
    s = idle.status()
    assert s["phase"] == "idle" and s["previous_mission"] == "full_two_ugvs"
    kept = http.get("/api/previous/report").json()
    assert kept["phase"] == "aborted" and kept["config"]["server"]["token"] in ("", "***")
    prev = http.get("/api/previous/record.mcap")
    assert prev.status_code == 200 and make_reader(io.BytesIO(prev.content)).get_summary().statistics.message_count > 50
    assert prev.content == first.read_bytes()  # the file on disk, closed
    assert http.get("/api/record.mcap").status_code == 404  # the new mission has recorded nothing yet
    # the next mission ends: the previous one is let go, its file stays as it was
    idle.wait_preflight()
    assert http.post("/api/survey", json={}).status_code == 200
    assert http.post("/api/abort", json={}).status_code == 200
    wait_for(lambda: idle.status()["previous_mission"] is None, timeout_s=30, what="the previous mission to go")
    assert http.get("/api/previous/report").status_code == 404
    second = console.recording().path
    assert second != first and first.read_bytes() == prev.content
    assert {p.name for p in console.records.dir.glob("*.mcap")} == before | {first.name, second.name}
    listed = [r["name"] for r in http.get("/api/replay/recordings").json()["recordings"]]
    assert listed[0] == "current" and first.name in listed  # the let-go mission, replayable by name


def test_the_3d_view_opens_only_through_this_server_with_the_sessions_ticket(monkeypatch):
    import httpx
    import viser

    with ConsoleServer(overrides=FAST, view=True) as c:
        health = c.http.get("/api/health").json()
        assert health["viser_path"] == "/api/view"
        # viser's own port answers no one but this server's proxy (another local user, a page)
        assert httpx.get(f"http://127.0.0.1:{c.viser_port}/", timeout=30).status_code == 403
        with pytest.raises(Exception):
            with connect(f"ws://127.0.0.1:{c.viser_port}", open_timeout=30) as ws:
                ws.recv(timeout=10)
        assert c.anon.get("/api/view").status_code == 401
        assert c.anon.get("/view/1.forged.00/").status_code == 401
        path = c.http.get("/api/view").json()["path"]
        page = c.anon.get(path)  # the ticket alone opens the view (the frame gets no cookie of the page's)
        assert page.status_code == 200 and "<html" in page.text.lower() and c.token not in path
        # framed by the console's page under either loopback name, and by no other site
        assert page.headers["content-security-policy"] == f"frame-ancestors 'self' http://localhost:{c.port}"
        url = c.url.replace("http", "ws") + path.rstrip("/")
        with connect(url, subprotocols=[f"viser-v{viser.__version__}"], open_timeout=30) as ws:
            assert ws.recv(timeout=30)  # viser's first messages, through the proxy
        with pytest.raises(Exception):  # another site's page
            with connect(url, additional_headers={"Origin": "http://127.0.0.1:1"}, open_timeout=30) as ws:
                ws.recv(timeout=10)


def test_the_emergency_stop_route_holds_until_released(idle):
    http = idle.http
    assert http.post("/api/survey", json={}).status_code == 200
    assert http.post("/api/estop", json={}).status_code == 200
    assert idle.status()["estop"]  # at once; the mission's bookkeeping follows between two steps
    wait_for(lambda: idle.status()["phase"] == "aborted", timeout_s=30, what="the survey aborted by the stop")
    for path, body in (("/api/survey", {}), ("/api/reset", {}), ("/api/scenario", {"name": "holes"})):
        r = http.post(path, json=body)
        assert r.status_code == 409 and "emergency stop" in r.json()["detail"], path
    assert http.post("/api/estop/release", json={}).status_code == 200
    assert not idle.status()["estop"]
    assert http.post("/api/reset", json={}).status_code == 200


def test_a_late_try_of_a_stop_press_engages_nothing_after_the_release(idle):
    """The page sends every try of one press with its id: a try the console answers after the
    operator has released (its first answer was late) must not engage the stop again."""
    http = idle.http
    assert http.post("/api/estop", json={"press": "p1"}).json()["message"] == "emergency stop engaged"
    assert http.post("/api/estop/release", json={}).status_code == 200
    r = http.post("/api/estop", json={"press": "p1"})  # the late try
    assert r.status_code == 200 and r.json()["message"] == "emergency stop: this press was applied already"
    assert not idle.status()["estop"]
    assert http.post("/api/estop", json={"press": "p2"}).json()["message"] == "emergency stop engaged"  # a new press
    assert idle.status()["estop"]
    assert http.post("/api/estop", json={}).status_code == 200  # scripts send no press: always applied
    assert http.post("/api/estop", json={"press": "x" * 65}).status_code == 422  # bounded
    assert http.post("/api/estop/release", json={}).status_code == 200


def test_serve_prints_the_login_url_and_logs_no_secret(monkeypatch, tmp_path, caplog, capsys):
    import uvicorn

    from app.backends.compose import SimProvider
    from app.config import load_config
    from app.sim.scenario import load_scenario
    from app.web.server import serve

    monkeypatch.delenv("UAVEXP_TOKEN", raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    ran = {}
    monkeypatch.setattr(uvicorn, "run", lambda *a, **kw: ran.update(kw))  # no server: what serve() says
    with caplog.at_level("INFO"):
        serve(load_config(overrides=["server.host=0.0.0.0", "mavlink.signing_key=0123abcd" * 8]),
              SimProvider(load_scenario("full_two_ugvs")))
    token = (tmp_path / "uavexp" / "token").read_text().strip()
    out = capsys.readouterr().out
    assert f"http://127.0.0.1:8000/?token={token}" in out and str(tmp_path / "uavexp" / "token") in out
    assert token not in caplog.text and "0123abcd" not in caplog.text
    assert "without TLS" in caplog.text and "ssl_certfile" not in ran


def _raw_request(c: ConsoleServer, head: str, body_bytes: int) -> tuple[str, int]:
    """Send `head` then up to `body_bytes` of chunked body; (the status line, bytes the server let in)."""
    import socket

    sent = 0
    with socket.create_connection(("127.0.0.1", c.port), timeout=30) as s:
        s.sendall(head.encode())
        status = s.makefile("rb").readline().decode().strip()  # answered on the headers alone
        chunk = b"%x\r\n" % 65536 + b"x" * 65536 + b"\r\n"
        try:
            while sent < body_bytes:
                s.sendall(chunk)
                sent += 65536
        except OSError:  # closed by the server: the rest was never read
            pass
    return status, sent


def test_a_chunked_body_is_refused_on_its_headers_and_never_read(idle):
    head = ("PATCH /api/params HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            "Transfer-Encoding: chunked\r\n{auth}\r\n")
    size = 10 * 2 ** 20
    status, sent = _raw_request(idle, head.format(auth=""), size)  # a stranger's 10 MiB
    # answered on the headers, and the connection closed before the body could all go in (the old
    # guard read and parsed all 10 MiB: RSS +20 MB)
    assert status.startswith("HTTP/1.1 401") and sent < size, (status, sent)
    status, sent = _raw_request(idle, head.format(auth=f"Authorization: Bearer {idle.token}\r\n"), size)
    assert status.startswith("HTTP/1.1 411") and sent < size, (status, sent)  # the operator's: no length, refused
    assert idle.console.mission.config.obstacles.plane_threshold_m == 0.02
    r = idle.anon.patch("/api/params", json={"obstacles": {"plane_threshold_m": 0.01}})
    assert r.status_code == 401  # the token first, then the body: never a 422 to a stranger


@pytest.mark.slow
def test_a_request_whose_headers_never_end_is_closed(console):
    import socket

    from app.web.slow_clients import HEADER_TIMEOUT_S

    with socket.create_connection(("127.0.0.1", console.port), timeout=HEADER_TIMEOUT_S * 6) as s:
        s.sendall(b"GET /api/status HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # and never the blank line
        assert s.recv(1024) == b""  # closed by the console, not by this client's timeout
    assert console.http.get("/api/status").status_code == 200  # others are served meanwhile and after


def test_an_exposed_console_with_a_certificate_serves_https_only(tmp_path, monkeypatch):
    import httpx

    from app.web.tls import main as cert_main

    monkeypatch.delenv("UAVEXP_TOKEN", raising=False)
    assert cert_main(["--out", str(tmp_path), "--host", "ops.example"]) == 0  # what the README says to run
    cert, key = tmp_path / "console-cert.pem", tmp_path / "console-key.pem"
    assert oct(key.stat().st_mode & 0o777) == "0o600"
    assert cert_main(["--out", str(tmp_path)]) == 2  # an existing pair is the operator's: kept
    tls = (f'server.tls_cert="{cert}"', f'server.tls_key="{key}"')
    with ConsoleServer(overrides=(*FAST, *tls), config_host="0.0.0.0") as c:
        assert c.url.startswith("https://")
        health = c.http.get("/api/health").json()
        assert health["tls"] and health["exposed"] and health["warnings"] == []  # no "in clear" warning
        r = c.anon.get(f"/?token={c.token}", follow_redirects=False)
        assert r.status_code == 303 and "Secure" in r.headers["set-cookie"]  # the cookie never goes in clear
        with pytest.raises(httpx.HTTPError):  # nothing answers in clear on the console's port
            httpx.get(c.url.replace("https", "http") + "/api/health", timeout=30)
