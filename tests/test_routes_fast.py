"""The web API's routes on a fake console: no uvicorn, no mission, no simulator (the fast lane).

`create_app(config, provider, view=False)` under FastAPI's TestClient, *not* entered as a context
manager, so the app's lifespan (which builds the real Console, the 3D view and the broadcaster)
never runs; `app.dependency_overrides[get_console]` hands every route a FakeConsole instead. What
the routes need besides the console (the sessions, the guard's policy, the stop path's threads,
the slow-read limiter) is made by create_app itself. tests/test_server.py covers the same routes
against the real console.
"""

from __future__ import annotations

import dataclasses
import threading
from types import SimpleNamespace

import pytest
from fastapi.testclient import TestClient

from app.config import Config, ServerConfig
from app.mission.events import MissionStatus, UavStatus, UgvStatus
from app.mission.mission import MissionConflict
from app.web.server import create_app, get_console

TOKEN = "fast-lane-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


class FakeConsole:
    """What the routes call on app/console.py's Console, recorded; the parameters are checked by
    the real Config (so a bad value is refused as the console refuses it)."""

    def __init__(self, config: Config):
        self.calls: list[tuple[str, str]] = []  # (method, thread name)
        self.mission = SimpleNamespace(phase="idle", site=SimpleNamespace(name="fake_site"), config=config,
                                       events=lambda since=0: [])
        self.conflict: str | None = None  # launch_survey raises MissionConflict(conflict) when set
        self.answer: str | None = "ACCEPTED"  # what guided() says the vehicle answered

    def _call(self, name: str) -> None:
        self.calls.append((name, threading.current_thread().name))

    def status(self) -> dict:
        self._call("status")
        uav = UavStatus(mode="HOLD", armed=False, landed_state="ON_GROUND", battery_pct=87.5, altitude_m=0.0,
                        position=(1.0, 2.0, 0.0), link_up=True, survey_interrupted=False)
        ugv = UgvStatus(name="robot_1", marker_id=3, estimated_pose=None, readings=0, localization="never_seen")
        return MissionStatus(phase=self.mission.phase, progress=0.0, sim_time_s=12.5, uav=uav, ugvs=(ugv,),
                             obstacle_count=0, last_error="", scenario="fake_site").as_dict()

    def report(self) -> dict:
        self._call("report")
        return {"scenario": "fake_site", "seed": 7, "success": {"localization": False}}

    def set_params(self, changes: dict) -> Config:
        self._call("set_params")
        self.mission.config = self.mission.config.with_changes(changes)  # ParamError on a bad value
        return self.mission.config

    def launch_survey(self) -> None:
        self._call("launch_survey")
        if self.conflict:
            raise MissionConflict(self.conflict)
        self.mission.phase = "survey"

    def emergency_stop(self, press: str | None = None) -> bool:
        self._call("emergency_stop")
        return True

    def guided(self, action: str, *, answer_s: float, wall_s: float) -> tuple[int, str | None]:
        self._call(f"guided {action}")
        return 7, self.answer  # the vehicle's answer (None: not yet)

    def scenarios(self) -> list[str]:
        return ["fake_site"]


@pytest.fixture()
def config(tmp_path) -> Config:
    return dataclasses.replace(Config(), server=ServerConfig(token=TOKEN, param_sets_dir=str(tmp_path)))


@pytest.fixture()
def fake(config) -> FakeConsole:
    return FakeConsole(config)


@pytest.fixture()
def client(config, fake):
    app = create_app(config, provider=None, view=False)  # the provider is used by the lifespan's Console only
    app.dependency_overrides[get_console] = lambda: fake
    # not `with TestClient(app)`: that would run the lifespan and build the real console
    client = TestClient(app, base_url="http://127.0.0.1")  # the guard takes IP literals and localhost as Host
    try:
        yield client
    finally:
        client.close()
        app.state.stop_pool.shutdown(wait=True)


def test_every_route_needs_the_token(client, fake):
    for method, path in (("GET", "/api/status"), ("GET", "/api/params"), ("GET", "/api/report"),
                         ("PATCH", "/api/params"), ("POST", "/api/estop"), ("POST", "/api/survey")):
        body = {"json": {}} if method != "GET" else {}
        for headers in ({}, {"Authorization": "Bearer wrong-token"}, {"Authorization": TOKEN}):
            r = client.request(method, path, headers=headers, **body)
            assert r.status_code == 401, (method, path, headers, r.text)
    assert fake.calls == []  # refused before any route ran


def test_status_through_the_fake_console(client, fake):
    r = client.get("/api/status", headers=AUTH)
    assert r.status_code == 200, r.text
    s = r.json()
    assert s["phase"] == "idle" and s["sim_time_s"] == 12.5 and s["uav"]["battery_pct"] == 87.5
    assert s["ugvs"][0]["name"] == "robot_1" and s["ugvs"][0]["estimated_pose"] is None
    assert [name for name, _ in fake.calls] == ["status"]


def test_report_through_the_fake_console(client):
    r = client.get("/api/report", headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["scenario"] == "fake_site" and r.json()["seed"] == 7


def test_params_are_shown_with_the_token_masked(client):
    r = client.get("/api/params", headers=AUTH)
    assert r.status_code == 200, r.text
    params = r.json()
    assert params["server"]["token"] == "***" and TOKEN not in r.text
    assert params["obstacles"] == dataclasses.asdict(Config().obstacles)


def test_patch_params_applies_through_the_console(client, fake):
    r = client.patch("/api/params", headers=AUTH, json={"obstacles": {"plane_threshold_m": 0.015}})
    assert r.status_code == 200, r.text
    assert r.json()["obstacles"]["plane_threshold_m"] == 0.015
    assert fake.mission.config.obstacles.plane_threshold_m == 0.015
    assert client.get("/api/params", headers=AUTH).json()["obstacles"]["plane_threshold_m"] == 0.015


@pytest.mark.parametrize("body, key", [
    ({"obstacles": {"plane_threshold_m": -1.0}}, "obstacles.plane_threshold_m"),  # out of range (ParamError)
    ({"obstacles": {"no_such_key": 1}}, "obstacles.no_such_key"),  # unknown key (ParamError)
    ({"obstacles": 5}, "obstacles"),  # not a table: refused by the request's schema
], ids=["out-of-range", "unknown-key", "not-a-table"])
def test_a_bad_patch_is_422_with_the_documented_body(client, fake, body, key):
    before = fake.mission.config
    r = client.patch("/api/params", headers=AUTH, json=body)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    # ParamErrorReply: {"detail": {key, value, allowed, message}} (app/web/server.py)
    assert set(detail) == {"key", "value", "allowed", "message"}, detail
    assert detail["key"].startswith(key) and detail["allowed"] and detail["message"]
    assert fake.mission.config is before  # all or nothing: nothing changed


def test_a_mission_conflict_is_409_with_its_reason(client, fake):
    fake.conflict = "preflight failed: battery: 18 % (below 30 % needed to launch)"
    r = client.post("/api/survey", headers=AUTH, json={})
    assert r.status_code == 409, r.text
    assert r.json() == {"detail": fake.conflict}
    fake.conflict = None
    r = client.post("/api/survey", headers=AUTH, json={})
    assert r.status_code == 200 and r.json() == {"phase": "survey", "message": "survey launched"}


@pytest.mark.parametrize("answer, code, said", [
    ("ACCEPTED", 200, "UAV land accepted by the vehicle"),
    (None, 200, "UAV land sent; the vehicle's answer is said when it comes"),
    ("DENIED", 409, "the vehicle refused land: DENIED")])
def test_a_guided_command_returns_its_ticket_and_the_vehicles_answer(client, fake, answer, code, said):
    fake.answer = answer
    r = client.post("/api/uav/land", json={}, headers=AUTH)
    assert r.status_code == code, r.text
    assert said in r.text
    if code == 200:
        assert r.json()["ticket"] == 7 and r.json()["answer"] == answer  # the page waits on ticket 7's event
    assert [name for name, _ in fake.calls] == ["guided land", "status"][:1 + (code == 200)]


def test_the_estop_route_calls_emergency_stop_on_the_stop_path(client, fake):
    r = client.post("/api/estop", headers=AUTH, json={})
    assert r.status_code == 200, r.text
    assert r.json() == {"phase": "idle", "message": "emergency stop engaged"}
    stops = [thread for name, thread in fake.calls if name == "emergency_stop"]
    assert len(stops) == 1
    assert stops[0].startswith("stop-path"), stops  # its own threads, not the shared worker pool


def test_a_write_that_is_not_json_is_refused_before_the_console(client, fake):
    r = client.post("/api/estop", headers={**AUTH, "Content-Type": "text/plain"}, content=b"{}")
    assert r.status_code == 415, r.text
    assert fake.calls == []
