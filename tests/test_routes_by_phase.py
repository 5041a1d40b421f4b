"""Every route in every phase of a real console: data, or a clear 404/409, never a 5xx.

One console (uvicorn on loopback, the real mission, simulator and MAVLink) is driven through
idle, survey, survey held (interrupted in the air), survey interrupted on the ground (failed,
resumable), surveyed (map initialised), exploration, done, aborted and the emergency stop. In
each, every GET route of the OpenAPI schema is called (so that routes added later are covered
too) and the commands that phase forbids must answer 409 with a reason.
"""

from __future__ import annotations

import pytest

from tests.console_server import FAST, ConsoleServer, wait_for

SCENARIO = "localization_single"  # one lane, one UGV: the quickest survey that reaches every phase
OVERRIDES = (*FAST, "mission.exploration_timeout_s=10")  # `done` within seconds of exploring
UAV = ("/api/uav/hold", "/api/uav/return", "/api/uav/land")
SKIP_GET = {"/api/events"}  # also a WebSocket; its GET is called with since=0 below like any other


@pytest.fixture(scope="module")
def console():
    with ConsoleServer(scenario=SCENARIO, overrides=OVERRIDES) as c:
        yield c


def _get_routes(c) -> list[str]:
    paths = c.http.get("/openapi.json").json()["paths"]
    return sorted(p for p, ops in paths.items() if "get" in ops and "{" not in p)


def _sweep(c, phase_name: str) -> dict[str, int]:
    """Every GET route: 2xx, or 404/409 with a detail; returns the codes by route."""
    codes = {}
    for path in _get_routes(c):
        r = c.http.get(path)
        codes[path] = r.status_code
        assert r.status_code < 500, f"{phase_name}: GET {path} -> {r.status_code}: {r.text[:400]}"
        if r.status_code >= 400:
            assert r.status_code in (404, 409) and r.json()["detail"], f"{phase_name}: GET {path}: {r.text[:300]}"
    status = c.status()
    for key in ("alarms", "preflight", "timers", "mission_time_s", "resume_available", "wall_cluster_count"):
        assert key in status, f"{phase_name}: status lacks {key}"
    assert {"heading_deg", "ground_speed_mps"} <= set(status["uav"])
    report = c.http.get("/api/report").json()
    assert set(report["success_state"]) == set(report["success"])
    for k, v in report["success_state"].items():
        assert v in ("pending", "pass", "fail") and report["success"][k] == (v == "pass")
    return codes


def _refused(c, phase_name: str, *paths: str) -> None:
    for path in paths:
        r = c.http.post(path, json={})
        assert r.status_code == 409, f"{phase_name}: POST {path} -> {r.status_code}: {r.text[:300]}"
        assert r.json()["detail"], f"{phase_name}: POST {path}: no reason given"


def _post(c, path: str, body: dict | None = None) -> dict:
    r = c.http.post(path, json={} if body is None else body)
    assert r.status_code == 200, f"POST {path} -> {r.status_code}: {r.text[:400]}"
    return r.json()


def _preflight_ok(c) -> bool:
    return all(ch["ok"] for ch in c.status()["preflight"])


def _fresh(c) -> None:
    _post(c, "/api/reset")
    wait_for(lambda: c.status()["phase"] == "idle", timeout_s=60, what="an idle mission")
    wait_for(lambda: _preflight_ok(c), timeout_s=60, what="the preflight checks to pass")


def _flying(c) -> bool:
    s = c.status()
    return s["phase"] == "survey" and s["uav"]["landed_state"] == "IN_AIR" and (s["uav"]["altitude_m"] or 0) > 0.5


@pytest.mark.slow
def test_every_route_in_every_phase(console):
    c = console
    # --- idle: nothing runs; the simulated world does (heartbeats, camera), the mission clock does not
    wait_for(lambda: _preflight_ok(c), timeout_s=60, what="the preflight checks to pass")
    s = c.status()
    assert s["phase"] == "idle" and s["mission_time_s"] is None
    assert s["timers"] == {"survey_s": None, "exploration_s": None} and s["resume_available"] is False
    assert {ch["name"] for ch in s["preflight"]} == {"battery", "endurance", "link", "estimate", "camera", "commands"}
    codes = _sweep(c, "idle")
    assert codes["/api/map.pgm"] == 404 and codes["/api/status"] == 200
    _refused(c, "idle", "/api/explore", "/api/survey/resume", "/api/survey/swap", *UAV)
    assert all(v == "pending" for v in c.http.get("/api/report").json()["success_state"].values())

    # --- survey, in the air
    _post(c, "/api/survey")
    wait_for(lambda: _flying(c), timeout_s=120, what="the UAV climbing on its survey")
    s = c.status()
    assert s["mission_time_s"] is not None and s["timers"]["survey_s"] is not None
    assert s["uav"]["heading_deg"] is not None and s["uav"]["ground_speed_mps"] is not None
    _sweep(c, "survey")
    _refused(c, "survey", "/api/survey", "/api/explore", "/api/survey/resume", "/api/survey/swap")
    assert c.http.post("/api/scenario", json={"name": SCENARIO}).status_code == 409

    # --- survey held by the operator: interrupted in the air, resumable; the answer is PX4's
    assert _post(c, "/api/uav/hold")["message"] == "UAV hold accepted by the vehicle"
    wait_for(lambda: c.status()["uav"]["mode"] == "AUTO.LOITER" and c.status()["resume_available"],
             timeout_s=60, what="the UAV holding with Resume offered")
    assert c.status()["uav"]["survey_interrupted"]
    _sweep(c, "survey held")
    _refused(c, "survey held", "/api/survey", "/api/explore")

    # --- land it: the survey ends as interrupted (phase failed), resumable on the ground
    assert _post(c, "/api/uav/land")["message"] == "UAV land accepted by the vehicle"
    wait_for(lambda: not c.status()["resume_available"], timeout_s=30, what="Resume withdrawn while landing")
    wait_for(lambda: c.status()["phase"] == "failed", timeout_s=120, what="the interrupted survey on the ground")
    wait_for(lambda: c.status()["resume_available"], timeout_s=30, what="Resume offered once landed")
    frozen = c.status()["timers"]["survey_s"]
    t_sim = c.status()["sim_time_s"]
    wait_for(lambda: c.status()["sim_time_s"] > t_sim + 2.0, timeout_s=60, what="the world to step on")
    _sweep(c, "survey interrupted")
    assert c.status()["timers"]["survey_s"] == frozen, "the survey timer ran on after the survey stopped"
    _refused(c, "survey interrupted", "/api/survey", "/api/explore", *UAV)

    # --- a whole survey: map initialised
    _fresh(c)
    _post(c, "/api/survey")
    wait_for(lambda: c.status()["phase"] != "survey", timeout_s=300, what="the survey to end")
    assert c.status()["phase"] == "map_initialised", c.status()["last_error"]
    _sweep(c, "surveyed")
    _refused(c, "surveyed", "/api/survey", "/api/survey/resume", "/api/survey/swap", *UAV)
    state = c.http.get("/api/report").json()["success_state"]
    assert state["ugvs_localized"] == "pass" and state["safe_traversal"] == "pending"

    # --- exploration: the report right after the start (the merged map does not exist yet)
    _post(c, "/api/explore")
    for _ in range(5):
        r = c.http.get("/api/report")
        assert r.status_code == 200, r.text[:400]
    _sweep(c, "exploration")
    _refused(c, "exploration", "/api/survey", "/api/explore", "/api/survey/resume", "/api/survey/swap", *UAV)
    assert c.http.post("/api/scenario", json={"name": SCENARIO}).status_code == 409

    # --- done (the exploration's time-out): its timer stops there
    wait_for(lambda: c.status()["phase"] == "done", timeout_s=300, what="the exploration to end")
    t_expl = c.status()["timers"]["exploration_s"]
    t_report = c.http.get("/api/report").json()["exploration"]["time_s"]
    t_sim = c.status()["sim_time_s"]
    wait_for(lambda: c.status()["sim_time_s"] > t_sim + 2.0, timeout_s=60, what="the world to step on")
    _sweep(c, "done")
    assert c.status()["timers"]["exploration_s"] == t_expl
    assert c.http.get("/api/report").json()["exploration"]["time_s"] == t_report
    assert t_expl is not None and abs(t_expl - t_report) < 0.5
    _refused(c, "done", "/api/survey", "/api/explore", "/api/survey/resume", "/api/survey/swap", *UAV)

    # --- aborted in the survey: every pending criterion fails at once
    _fresh(c)
    _post(c, "/api/survey")
    wait_for(lambda: _flying(c), timeout_s=120, what="the UAV in the air")
    _post(c, "/api/abort")
    wait_for(lambda: c.status()["phase"] == "aborted", timeout_s=30, what="the abort")
    report = c.http.get("/api/report").json()
    assert report["success_state"]["all"] == "fail" and report["success"]["all"] is False
    assert report["success_state"]["safe_traversal"] == "fail"
    _sweep(c, "aborted")
    _refused(c, "aborted", "/api/survey", "/api/explore", "/api/survey/resume", "/api/survey/swap")

    # --- the emergency stop: an alarm, and nothing that moves a vehicle is accepted
    _post(c, "/api/estop")
    wait_for(lambda: any(a["id"] == "estop" for a in c.status()["alarms"]), timeout_s=10, what="the estop alarm")
    alarm = next(a for a in c.status()["alarms"] if a["id"] == "estop")
    assert alarm["severity"] == "critical" and alarm["text"]
    _sweep(c, "estop")
    _refused(c, "estop", "/api/survey", "/api/reset", "/api/explore", "/api/uav/hold", "/api/uav/return")
    assert c.http.post("/api/scenario", json={"name": SCENARIO}).status_code == 409
    events = c.http.get("/api/events").json()
    assert any(e["source"] == "alarm" and e["level"] == "error" and "emergency stop" in e["message"] for e in events)
    _post(c, "/api/estop/release")
    wait_for(lambda: not any(a["id"] == "estop" for a in c.status()["alarms"]), timeout_s=10,
             what="the estop alarm to clear")
    _fresh(c)
    _sweep(c, "idle again")


def test_a_failed_preflight_check_refuses_the_launch_and_names_it():
    # 18 % charge: PX4 would fly (it is above its critical threshold), the console must not launch
    with ConsoleServer(scenario=SCENARIO, overrides=(*FAST, "sim.px4.bat_initial_pct=18")) as c:
        wait_for(lambda: {ch["name"]: ch["ok"] for ch in c.status()["preflight"]}.get("link"), timeout_s=60,
                 what="the vehicle heard")
        wait_for(lambda: {ch["name"]: ch["ok"] for ch in c.status()["preflight"]}.get("camera"), timeout_s=60,
                 what="camera frames")
        checks = {ch["name"]: ch for ch in c.status()["preflight"]}
        assert not checks["battery"]["ok"] and "18 %" in checks["battery"]["detail"]
        r = c.http.post("/api/survey", json={})
        assert r.status_code == 409 and "battery" in r.json()["detail"] and "18 %" in r.json()["detail"]
        assert "link:" not in r.json()["detail"] and "camera:" not in r.json()["detail"]  # only the failed ones
        assert c.status()["phase"] == "idle"
        events = c.http.get("/api/events").json()
        assert any("preflight" in e["message"] and e["level"] == "warning" for e in events)


def test_guided_commands_need_the_token(monkeypatch):
    monkeypatch.delenv("UAVEXP_TOKEN", raising=False)
    with ConsoleServer(scenario=SCENARIO, overrides=FAST, config_host="0.0.0.0", token="guided-token") as c:
        for path in UAV:
            assert c.anon.post(path, json={}).status_code == 401
            r = c.http.post(path, json={})
            assert r.status_code == 409 and "not flying" in r.json()["detail"]  # on the ground, idle
