"""Stop does not wait for a step: Abort and the emergency stop through a real console (uvicorn, the
runner's stepping thread) while that thread is stuck in a slow pipeline call. The UGVs' motors
(the simulator's own command state) and the UAV's inbox must hold the stop before that call
returns; whatever the rest of the step then commands must not move anything."""

from __future__ import annotations

import math
import threading

import httpx
import pytest
from pymavlink.dialects.v20 import common as mavlink2

import app.mission.fleet as fleet_module
from pipeline.markers import MarkerDetector
from tests.console_server import FAST, ConsoleServer, wait_for

STOP_LIMIT_M = 0.02  # the bound on how far a UGV may move after Abort


class SlowCall:
    """`fn`, except that its first call after `arm()` blocks until `release` is set: the slow
    step (a map merge or a marker detection on a loaded machine) without a sleep of any length."""

    def __init__(self, fn):
        self.fn = fn
        self.armed = False
        self.entered, self.release, self.returned = threading.Event(), threading.Event(), threading.Event()

    def arm(self) -> None:
        self.armed = True

    def __call__(self, *args, **kwargs):
        if not self.armed:
            return self.fn(*args, **kwargs)
        self.armed = False
        self.entered.set()
        self.release.wait(120.0)
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.returned.set()


def _post_in_thread(c: ConsoleServer, path: str) -> tuple[threading.Thread, dict]:
    """POST `path` from another thread (it answers once the mission applied it, after the slow step)."""
    out: dict = {}

    def post() -> None:
        with httpx.Client(base_url=c.url, timeout=120.0, headers={"Authorization": f"Bearer {c.token}"}) as http:
            out["response"] = http.post(path, json={})

    t = threading.Thread(target=post, daemon=True)
    t.start()
    return t, out


@pytest.mark.slow
def test_abort_zeroes_every_ugv_before_a_slow_step_returns_and_the_rest_of_that_step_moves_nothing(monkeypatch):
    slow = SlowCall(fleet_module.merge_maps)
    monkeypatch.setattr(fleet_module, "merge_maps", slow)  # the fleet's map merge, every 1 s of mission time
    with ConsoleServer(overrides=FAST) as c:
        assert c.http.post("/api/survey", json={}).status_code == 200
        wait_for(lambda: c.status()["phase"] == "map_initialised", timeout_s=600, what="the survey")
        assert c.http.post("/api/explore", json={}).status_code == 200
        backend = c.provider.world(c.console.runner.session.backend)  # the simulated world under it
        ugvs = backend.sim.ugvs
        wait_for(lambda: all(abs(u.v) > 0.15 for u in ugvs.values()), timeout_s=300, what="both UGVs driving")
        slow.arm()
        wait_for(slow.entered.is_set, timeout_s=60, what="the stepping thread to enter the slow merge")
        mission = c.console.mission
        contacts = sum(len(u.events) for u in ugvs.values())
        t_stop = backend.clock.now()  # the world stands still while the step is stuck: nothing has moved yet
        start = {n: u.pose for n, u in ugvs.items()}
        post, answer = _post_in_thread(c, "/api/abort")
        try:
            wait_for(lambda: all(u.command == (0.0, 0.0, True) for u in ugvs.values()), timeout_s=30,
                     what="zero velocity (braking) on every UGV's motors")
            assert not slow.returned.is_set(), "the stop had to wait for the step"
            assert mission._phase == "exploration"  # the mission's own abort follows the step (its lock is the step's)
        finally:
            slow.release.set()
        post.join(120.0)
        assert answer["response"].status_code == 200
        assert slow.returned.is_set() and mission.snapshot().phase == "aborted"
        # the rest of the stuck step commanded the robots on (the fleet did not know yet): held as stops
        assert all(u.command[:2] == (0.0, 0.0) for u in ugvs.values())
        wait_for(lambda: backend.clock.now() > t_stop + 5.0, timeout_s=120, what="5 s of mission time after the stop")
        moved = max(math.hypot(u.pose[0] - start[n][0], u.pose[1] - start[n][1]) for n, u in ugvs.items())
        assert moved < STOP_LIMIT_M, f"a UGV moved {100 * moved:.1f} cm after Abort"
        assert sum(len(u.events) for u in ugvs.values()) == contacts
        assert all(u.v == 0.0 and u.w == 0.0 for u in ugvs.values())


def _land_commands(backend) -> int:
    """NAV_LAND commands waiting in the simulated PX4's inbox (read, not taken: it is not stepping)."""
    try:
        datagrams = list(backend._vehicle_end._inbox)
    except RuntimeError:  # appended to while copied: look again
        return 0
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    msgs = [m for d in datagrams for m in (parser.parse_buffer(d) or [])]
    return sum(1 for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == mavlink2.MAV_CMD_NAV_LAND)


@pytest.mark.slow
def test_the_emergency_stop_reaches_the_uav_and_the_ugvs_while_a_marker_detection_is_stuck(monkeypatch):
    slow = SlowCall(MarkerDetector.detect)
    monkeypatch.setattr(MarkerDetector, "detect", lambda self, image: slow(self, image))
    with ConsoleServer(overrides=FAST) as c:
        assert c.http.post("/api/survey", json={}).status_code == 200
        wait_for(lambda: (c.status()["uav"]["altitude_m"] or 0.0) > 1.0, timeout_s=300, what="the UAV in the air")
        held = c.console.runner.session.backend  # what the mission commands, its UGVs behind the stop hold
        backend = c.provider.world(held)  # the simulated world under it
        assert _land_commands(backend) == 0
        slow.arm()
        wait_for(slow.entered.is_set, timeout_s=60, what="the stepping thread to enter the slow detection")
        post, answer = _post_in_thread(c, "/api/estop")
        try:
            wait_for(lambda: _land_commands(backend) >= 1, timeout_s=30, what="NAV_LAND on its way to the UAV")
            wait_for(lambda: all(u.command == (0.0, 0.0, True) for u in backend.sim.ugvs.values()), timeout_s=30,
                     what="every UGV braking")
            assert not slow.returned.is_set(), "the stop had to wait for the step"
        finally:
            slow.release.set()
        post.join(120.0)
        assert answer["response"].status_code == 200
        assert c.status()["estop"]  # at once; the mission's bookkeeping follows the stuck step
        wait_for(lambda: c.status()["phase"] == "aborted", timeout_s=60, what="the survey aborted by the stop")
        wait_for(lambda: c.status()["uav"]["landed_state"] == "ON_GROUND", timeout_s=300, what="the UAV landed")
        # held until released, whatever commands a robot meanwhile (a stale controller)
        for ugv in held.ugvs.values():
            ugv.cmd_vel(0.22, 0.0)
        assert all(u.command[:2] == (0.0, 0.0) for u in backend.sim.ugvs.values())
        assert c.http.post("/api/estop/release", json={}).status_code == 200
        assert not c.status()["estop"]


def test_the_emergency_stop_is_answered_and_reaches_every_vehicle_while_a_step_holds_the_mission_lock():
    """The E-stop route's answer waits for no step: the stepping thread is stuck inside the
    backend's step (the mission's lock held) while the stop is answered, shown in the status and
    sent to the UAV and every UGV; the mission's bookkeeping follows the step, and a release
    after it is applied after it."""
    with ConsoleServer(overrides=FAST) as c:
        assert c.http.post("/api/survey", json={}).status_code == 200
        wait_for(lambda: (c.status()["uav"]["altitude_m"] or 0.0) > 0.5, timeout_s=300, what="the UAV in the air")
        held = c.console.runner.session.backend
        backend = c.provider.world(held)
        mission = c.console.mission
        slow = SlowCall(held.step)
        held.step = slow  # the mission's step calls its backend's step under the mission's lock
        slow.arm()
        wait_for(slow.entered.is_set, timeout_s=60, what="the stepping thread to enter the slow step")
        try:
            assert not mission._lock.acquire(blocking=False), "the slow step holds the mission's lock"
            post, answer = _post_in_thread(c, "/api/estop")
            wait_for(lambda: "response" in answer, timeout_s=60, what="the E-stop's answer")
            assert answer["response"].status_code == 200 and not slow.returned.is_set()
            assert all(u.command == (0.0, 0.0, True) for u in backend.sim.ugvs.values())
            assert _land_commands(backend) >= 1
            s = c.status()  # a GET answered from the published status, the stop shown at once
            assert s["estop"] and not slow.returned.is_set()
            released, release_answer = _post_in_thread(c, "/api/estop/release")  # waits for the stop's bookkeeping
        finally:
            slow.release.set()
        post.join(60.0)
        released.join(120.0)
        assert release_answer["response"].status_code == 200
        # applied in order: the stop's bookkeeping (survey aborted), then the release
        assert mission.snapshot().phase == "aborted" and not mission.snapshot().estop
        messages = [e.message for e in mission.events()]
        engaged = next(i for i, m in enumerate(messages) if m.startswith("EMERGENCY STOP engaged"))
        assert any(m.startswith("emergency stop released") for m in messages[engaged:])
        wait_for(lambda: not c.status()["estop"], timeout_s=30, what="the published status to show the release")
