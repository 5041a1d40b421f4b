"""The ground link flying surveys of the simulated PX4: memory pipe (fast) and real UDP (loopback)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.config import load_config
from app.sim.px4 import SimulatedPx4
from app.sim.scenario import load_scenario, parse_scenario
from app.mavlink.transport import memory_pipe, mavlink2 as mav, udp_endpoint, udp_pair
from app.mavlink.link import RealtimeRunner, UavLink, run_lockstep
from app.mavlink.px4 import (attitude_enu_to_ned, attitude_ned_to_enu, enu_to_ned, ned_to_enu, px4_custom_mode,
                             px4_mode_name, yaw_enu_to_ned, yaw_ned_to_enu)
from pipeline.survey import CameraFov, plan_survey

# a small arena flown fast: three lanes at 0.6 m in about 25 s of simulated time
FAST = ["uav.height_m=0.6", "uav.speed_mps=0.5", "uav.transit_speed_mps=0.5"]
SMALL = parse_scenario({"scenario": {"name": "small", "seed": 1}, "arena": {"size": [2.0, 1.5]},
                        "ugv": [{"name": "robot_1", "marker_id": 1, "pose": [1.0, 0.75, 0.0]}],
                        "uav": {"start": [0.2, 0.2], "height": 0.6, "speed": 0.5}})


class Rig:
    """Vehicle + ground link on one transport, with a record of truth and vehicle modes."""

    def __init__(self, *overrides: str, scenario=None, transport="memory", loss=0.0, seed=7):
        self.cfg = load_config("/dev/null", overrides=list(overrides))
        self.scenario = scenario or SMALL
        maker = memory_pipe if transport == "memory" else udp_pair
        self.ground_end, self.vehicle_end = maker(loss_a_to_b=loss, loss_b_to_a=loss, seed=seed)
        self.imp = self.ground_end.impairment
        self.veh = SimulatedPx4(self.cfg, self.scenario, self.vehicle_end, seed=seed)
        self.at_event: list[tuple[dict, np.ndarray]] = []
        self.link = UavLink(self.cfg, self.ground_end, on_event=lambda e: self.at_event.append((e, self.veh.p.copy())))
        cams = [CameraFov(self.cfg.camera.color_hfov_deg, self.cfg.camera.color_width, self.cfg.camera.color_height),
                CameraFov(self.cfg.camera.depth_hfov_deg, self.cfg.camera.depth_width, self.cfg.camera.depth_height)]
        self.plan = plan_survey(self.scenario.arena.size, self.cfg.uav, cameras=cams, start_xy=self.scenario.uav.start)
        self.truth: list[tuple[float, np.ndarray]] = []
        self.modes: list[tuple[float, str]] = []
        self.hooks = []

    def record(self, now: float) -> None:
        self.truth.append((self.veh.time_boot_s, self.veh.true_pose()))
        if not self.modes or self.modes[-1][1] != self.veh.mode:
            self.modes.append((now, self.veh.mode))
        for h in self.hooks:
            h(now)

    def fly(self, max_s: float = 400.0) -> float:
        self.link.fly_survey(self.plan)
        return run_lockstep(self.veh.step, self.link.update, self.record, stop=lambda: self.link.done, max_s=max_s)

    def fly_udp(self, *, speed: float = 4.0, max_wall_s: float = 25.0) -> None:
        self.link.fly_survey(self.plan)
        runner = RealtimeRunner(self.veh.step, self.link.update, self.record, rate_hz=250.0, speed=speed).start()
        try:
            t0 = time.monotonic()
            while not self.link.done and time.monotonic() - t0 < max_wall_s and runner.error is None:
                time.sleep(0.05)
        finally:
            runner.stop()
            self.ground_end.close()
            self.vehicle_end.close()
        assert runner.error is None, runner.error

    def events(self, kind: str) -> list[dict]:
        return [e for e in self.link.events if e["type"] == kind]

    def cut_on_lane(self, lane: int, seconds: float, *, after_m: float = 0.4) -> dict:
        """Cut the link `seconds` once the vehicle is `after_m` into survey lane `lane`."""
        state = {}

        def hook(now):
            p = self.link.progress
            if "at" not in state and p.phase == "survey" and p.lane == lane and \
                    self.plan.lane[p.waypoint - 1] == lane and self.link._leg_progress() > after_m:
                state.update(at=now, pos=self.veh.p.copy())
                self.imp.cut_until(now + seconds)
        self.hooks.append(hook)
        return state

    def assert_complete(self) -> None:
        assert self.link.phase == "done", [e for e in self.link.events if e["type"] != "waypoint_reached"]
        reached = [e for e, _ in self.at_event if e["type"] == "waypoint_reached"]
        assert [e["waypoint"] for e in reached] == list(range(len(self.plan.waypoints)))
        assert sorted({e["lane"] for e in self.events("lane_complete")}) == list(range(self.plan.n_lanes))
        # waypoints are reached by position (the estimate within tolerance), never by a timer
        tol = self.cfg.uav.waypoint_tolerance_m
        for e, p in self.at_event:
            if e["type"] == "waypoint_reached":
                assert np.linalg.norm(p - self.plan.waypoints[e["waypoint"]]) < tol + 0.02
        assert not self.veh.armed and self.veh.p[2] == 0.0


# --- frames ------------------------------------------------------------------------------------

def test_enu_ned_positions_both_ways():
    assert np.allclose(enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    assert np.allclose(ned_to_enu([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])
    v = np.random.default_rng(0).normal(size=(50, 3))
    assert np.allclose(ned_to_enu(enu_to_ned(v)), v) and np.allclose(enu_to_ned(ned_to_enu(v)), v)


def test_enu_ned_headings_and_attitudes_both_ways():
    assert math.isclose(yaw_enu_to_ned(0.0), math.pi / 2)  # east
    assert math.isclose(yaw_enu_to_ned(math.pi / 2), 0.0, abs_tol=1e-12)  # north
    assert math.isclose(yaw_ned_to_enu(math.pi / 2), 0.0, abs_tol=1e-12)
    # heading north in NED: body x (forward) points to map +y; body y (left) to map -x; z up
    R = attitude_ned_to_enu(0.0, 0.0, 0.0)
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0]) and np.allclose(R @ [0, 1, 0], [-1, 0, 0])
    assert np.allclose(R @ [0, 0, 1], [0, 0, 1])
    # positive NED roll (right wing down) tips body y (left) up in ENU
    assert (attitude_ned_to_enu(0.2, 0.0, 0.0) @ [0, 1, 0])[2] > 0
    # positive NED pitch (nose up) lifts body x
    assert (attitude_ned_to_enu(0.0, 0.2, 0.0) @ [1, 0, 0])[2] > 0
    for R in Rotation.random(30, random_state=1).as_matrix():
        r, p, y = attitude_enu_to_ned(R)
        assert np.allclose(attitude_ned_to_enu(r, p, y), R, atol=1e-9)
        assert math.isclose(yaw_ned_to_enu(y), math.atan2(R[1, 0], R[0, 0]), abs_tol=1e-6) or abs(abs(p) - math.pi / 2) < 1e-3


def test_px4_custom_modes():
    assert px4_custom_mode("OFFBOARD") == (6, 0) and px4_custom_mode("AUTO.LAND") == (4, 6)
    assert px4_mode_name((3 << 24) | (4 << 16)) == "AUTO.LOITER"
    assert px4_mode_name(6 << 16) == "OFFBOARD"
    with pytest.raises(ValueError, match="unknown PX4 mode"):
        px4_custom_mode("AUTO.NOPE")


# --- whole surveys over the memory pipe ---------------------------------------------------------

@pytest.fixture(scope="module")
def builtin_flight():
    rig = Rig(scenario=load_scenario("full_two_ugvs"))
    rig.sim_s = rig.fly()
    return rig


def test_builtin_survey_completes(builtin_flight):
    rig = builtin_flight
    rig.assert_complete()
    assert rig.plan.n_lanes >= 2
    assert rig.sim_s < rig.plan.duration_s + 15.0  # the estimate holds, warm-up and disarm aside
    tel = rig.link.telemetry
    assert tel.mode == "AUTO.LAND" and not tel.armed and tel.landed_state == "ON_GROUND" and tel.link_up
    assert 80.0 < tel.battery_pct < 100.0
    assert rig.link.progress.fraction == 1.0


def test_pose_buffer_holds_the_lagging_estimate(builtin_flight):
    rig = builtin_flight
    buf = rig.link.pose_buffer
    lag = rig.cfg.sim.px4.est_lag_s
    errs_now, errs_lag = [], []
    truth_t = np.array([t for t, _ in rig.truth])
    for t, T in rig.truth[2000:6000:50]:
        T_est = buf.at(t, max_gap_s=0.1)
        errs_now.append(np.linalg.norm(T_est[:3, 3] - T[:3, 3]))
        T_then = rig.truth[int(np.searchsorted(truth_t, t - lag))][1]
        errs_lag.append(np.linalg.norm(T_est[:3, 3] - T_then[:3, 3]))
    assert max(errs_now) < 0.02 and np.median(errs_lag) < 0.006
    assert np.median(errs_lag) < np.median(errs_now)  # the estimate is the truth, a little late


def test_an_idle_ground_links_heartbeats_keep_the_received_log_bounded():
    """The simulated PX4 keeps RX_LOG_S (10 min) of what ground stations sent: the 10k messages it
    kept before filled with an idle console's 1 Hz heartbeats over 2.8 h, growing it all along."""
    rig = Rig()
    for k in range(1300):  # 1300 s of an idle ground station, one step per heartbeat
        rig.ground_end.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        rig.veh.step(float(k))
    log = rig.veh.rx_log
    assert [k for _, k, *_ in log] == ["HEARTBEAT"] * len(log)
    assert 590 <= len(log) <= 602 and log[-1][0] - log[0][0] <= 600.0


def test_message_sequence_follows_px4_rules(builtin_flight):
    rig = builtin_flight
    log = list(rig.veh.rx_log)
    assert {(s, c) for _, _, s, c, _ in log} == {(245, 190)}
    hb = np.array([t for t, k, *_ in log if k == "HEARTBEAT"])
    assert np.diff(hb).max() < 1.05 and np.diff(hb).min() > 0.95
    sp = [(t, m) for t, k, _, _, m in log if k == "SET_POSITION_TARGET_LOCAL_NED"]
    assert all(m.coordinate_frame == mav.MAV_FRAME_LOCAL_NED and m.target_system == 1 for _, m in sp)
    assert all(m.type_mask == 64 | 128 | 256 | 512 | 2048 for _, m in sp)  # position + velocity + yaw
    cmds = [(t, m) for t, k, _, _, m in log if k == "COMMAND_LONG"]
    assert all(m.target_system == 1 and m.target_component == 1 for _, m in cmds)
    order = [m.command for _, m in cmds]
    assert order == [mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_NAV_LAND]
    t_offboard = cmds[0][0]
    assert (cmds[0][1].param2, cmds[0][1].param3) == px4_custom_mode("OFFBOARD")
    sp_t = np.array([t for t, _ in sp])
    before = sp_t[sp_t < t_offboard]
    assert t_offboard - before[0] > 1.0 and np.diff(before).max() <= 0.5  # > 2 Hz for > 1 s first
    accepted = {c: t for t, c, r in rig.veh.commands_received if r == mav.MAV_RESULT_ACCEPTED}
    assert accepted[mav.MAV_CMD_DO_SET_MODE] < cmds[1][0]  # arm only once OFFBOARD is engaged
    t_land = cmds[2][0]
    during = sp_t[(sp_t > t_offboard) & (sp_t < t_land)]
    assert np.diff(during).max() <= 1.5 / rig.cfg.mavlink.setpoint_rate_hz
    last_wp = [e for e, _ in rig.at_event if e["type"] == "waypoint_reached"][-1]
    assert last_wp["t"] <= t_land and last_wp["waypoint"] == len(rig.plan.waypoints) - 1


def test_twenty_percent_loss_both_ways_memory():
    rig = Rig(*FAST, loss=0.2, seed=11)
    rig.fly()
    rig.assert_complete()
    assert 0.17 < rig.imp.dropped["b_to_a"] / rig.imp.sent["b_to_a"] < 0.23
    assert 0.15 < rig.imp.dropped["a_to_b"] / rig.imp.sent["a_to_b"] < 0.25


def test_link_cut_holds_then_resumes_the_same_lane_memory():
    rig = Rig(*FAST)
    cut = rig.cut_on_lane(1, 5.0)
    rig.fly()
    rig.assert_complete()
    t_cut = cut["at"]
    # the vehicle held position (PX4 offboard-loss failsafe), then flew on in OFFBOARD
    held = [m for t, m in rig.modes if t_cut < t < t_cut + 5.0]
    assert held == ["AUTO.LOITER"]
    assert [m for t, m in rig.modes if t > t_cut + 5.0][0] == "OFFBOARD"
    hold_truth = [T[:3, 3] for t, T in rig.truth if t_cut + 1.5 < t < t_cut + 5.0]
    assert np.ptp(np.array(hold_truth), axis=0).max() < 0.03
    lost, restored = rig.events("link_lost"), rig.events("link_restored")
    assert len(lost) == 1 and len(restored) == 1 and lost[0]["lane"] == 1 and restored[0]["lane"] == 1
    assert t_cut < lost[0]["t"] <= t_cut + rig.cfg.mavlink.heartbeat_timeout_s + 0.1
    assert 4.9 < restored[0]["down_s"] < 5.3
    assert [e["lane"] for e in rig.events("lane_complete")] == [0, 1, 2]  # lane 1 finished after the cut
    # the pose history has the cut as its only gap; poses either side are kept
    stamps = np.array(rig.link.pose_buffer._t)
    gaps = np.diff(stamps)
    assert (gaps > 0.5).sum() == 1 and 4.9 < gaps.max() < 5.2


def test_long_link_cut_after_failsafe_landing_begins_resumes_the_lane():
    rig = Rig(*FAST, "sim.px4.com_fail_act_t_s=2.0")
    cut = rig.cut_on_lane(1, 4.0)
    rig.fly()
    rig.assert_complete()
    modes = [m for t, m in rig.modes if t > cut["at"]]
    assert modes[:3] == ["AUTO.LOITER", "AUTO.LAND", "OFFBOARD"]  # PX4 began to land; we took it back
    resumed = rig.events("survey_resumed")
    assert len(resumed) == 1 and resumed[0]["lane"] == 1


def test_a_survey_begun_before_the_clock_started_waits_for_the_vehicle_from_the_clocks_start():
    rig = Rig(*FAST)
    for _ in range(3):
        rig.link.update(0.0)  # a clock still at 0: ROS time before the first /clock
    rig.link.fly_survey(rig.plan)
    # the robot side's /clock already past the connect time-out when it is first heard
    t0 = rig.cfg.mavlink.connect_timeout_s + 5.0
    run_lockstep(rig.veh.step, rig.link.update, rig.record, stop=lambda: rig.link.done, t0_s=t0, max_s=400.0)
    assert not rig.events("survey_failed"), rig.events("survey_failed")
    rig.assert_complete()


def test_a_survey_begun_before_the_clock_started_still_fails_when_no_vehicle_answers():
    rig = Rig(*FAST)
    rig.link.update(0.0)
    rig.link.fly_survey(rig.plan)
    t0 = rig.cfg.mavlink.connect_timeout_s + 5.0
    t = run_lockstep(rig.link.update, stop=lambda: rig.link.done, t0_s=t0, max_s=rig.cfg.mavlink.connect_timeout_s + 5.0)
    (failed,) = rig.events("survey_failed")
    assert failed["reason"] == "no heartbeat and position from the vehicle"
    assert t - t0 >= rig.cfg.mavlink.connect_timeout_s  # the whole wait, counted from the clock's start


def test_px4_leaving_offboard_for_a_stall_of_our_own_setpoints_is_taken_back():
    rig = Rig(*FAST)
    state: dict = {}
    update = rig.link.update

    def stalling_update(now: float) -> None:  # the ground process stalls 2.5 s on lane 1: no setpoint goes out
        p = rig.link.progress
        if "at" not in state and p.phase == "survey" and p.lane == 1:
            state["at"] = now
        if "at" in state and now < state["at"] + 2.5:
            return
        update(now)

    rig.link.fly_survey(rig.plan)
    run_lockstep(rig.veh.step, stalling_update, rig.record, stop=lambda: rig.link.done, max_s=400.0)
    rig.assert_complete()
    modes = [m for t, m in rig.modes if t > state["at"]]
    assert modes[:2] == ["AUTO.LOITER", "OFFBOARD"]  # PX4's offboard-loss hold, then ours again
    (stalled,) = rig.events("setpoints_stalled")
    assert stalled["gap_s"] >= 2.5 and stalled["lane"] == 1
    assert not rig.events("survey_interrupted") and not rig.events("link_lost")
    assert [e["lane"] for e in rig.events("offboard_lost")] == [1]


def test_low_battery_interrupts_and_lands():
    rig = Rig(*FAST, "sim.px4.bat_initial_pct=17.0", "sim.px4.bat_hover_current_a=20.0", "sim.px4.com_fail_act_t_s=1.0")
    rig.fly()
    assert rig.link.phase == "interrupted"
    ev = rig.events("survey_interrupted")
    assert len(ev) == 1 and ev[0]["reason"] == "battery"
    assert "AUTO.RTL" in [m for _, m in rig.modes]
    assert not rig.veh.armed and rig.veh.p[2] == 0.0
    assert np.linalg.norm(rig.veh.p[:2] - np.array(rig.scenario.uav.start)) < 0.06  # returned home
    assert rig.link.telemetry.battery_charge_state >= mav.MAV_BATTERY_CHARGE_STATE_LOW


def test_low_battery_interruption_cannot_be_resumed():
    rig = Rig(*FAST, "sim.px4.bat_initial_pct=17.0", "sim.px4.bat_hover_current_a=20.0", "sim.px4.com_fail_act_t_s=1.0")
    rig.fly()
    assert rig.link.phase == "interrupted"
    with pytest.raises(RuntimeError, match="battery low"):
        rig.link.continue_survey()
    assert rig.link.phase == "interrupted" and not rig.veh.armed


def test_nothing_to_continue_before_an_interruption():
    rig = Rig(*FAST)
    with pytest.raises(RuntimeError, match="no interrupted survey"):
        rig.link.continue_survey()


@pytest.mark.parametrize("when", ["returning", "landed"])
def test_operator_resumes_the_same_waypoint_after_a_return(when):
    """The pilot flips the return switch mid-lane: the link does not fight PX4's AUTO.RTL, but the
    operator can send the UAV back to the waypoint it was flying to, while it is returning or once
    it has landed at home (then it takes off there again)."""
    rig = Rig(*FAST)
    state = {}

    def hook(now):
        ph = rig.link.phase
        if "took" not in state and rig.link.progress.waypoint == 3 and rig.link._leg_progress() > 0.3:
            assert rig.veh._request_mode("AUTO.RTL") == mav.MAV_RESULT_ACCEPTED
            state.update(took=now, wp=rig.link.wp)
        ready = (ph == "interrupted_wait" and rig.link.telemetry.airborne and now > state.get("took", 1e9) + 2.0) \
            if when == "returning" else ph == "interrupted"
        if "resumed" not in state and ready:
            state.update(resumed=now, pos=rig.veh.p.copy(), armed=rig.veh.armed)
            rig.link.continue_survey()
    rig.hooks.append(hook)
    rig.fly()
    rig.assert_complete()  # every waypoint once, in order: it carried on where it stopped
    (ev,) = rig.events("survey_interrupted")
    assert ev["reason"] == "mode changed by someone else" and ev["mode"] == "AUTO.RTL" and ev["waypoint"] == state["wp"]
    assert state["armed"] == (when == "returning")
    if when == "landed":  # it had come home
        assert np.linalg.norm(state["pos"][:2] - np.array(rig.scenario.uav.start)) < 0.1
    resumed = [e for e in rig.events("survey_resumed") if e["reason"] == "operator"]
    assert len(resumed) == 1 and resumed[0]["waypoint"] == state["wp"]
    assert "OFFBOARD" in [m for t, m in rig.modes if t > state["resumed"]]


def test_pause_holds_and_resume_finishes():
    rig = Rig(*FAST)
    state = {}

    def hook(now):
        p = rig.link.progress
        if "paused" not in state and p.phase == "survey" and p.waypoint == 3 and rig.link._leg_progress() > 0.5:
            rig.link.pause()
            state.update(paused=now, pos=rig.veh.p.copy(), progress=p.fraction)
        if "paused" in state and "resumed" not in state and now > state["paused"] + 5.0:
            state.update(resumed=now, pos_end=rig.veh.p.copy(), progress_end=rig.link.progress.fraction)
            rig.link.resume()
    rig.hooks.append(hook)
    rig.fly()
    rig.assert_complete()
    assert np.linalg.norm(state["pos_end"] - state["pos"]) < 0.15  # braked and held
    assert abs(state["progress_end"] - state["progress"]) < 0.05
    assert rig.veh.mode == "AUTO.LAND"


def test_abort_lands_where_it_is():
    rig = Rig(*FAST)
    state = {}

    def hook(now):
        if "at" not in state and rig.link.progress.waypoint == 3:
            rig.link.abort()
            state.update(at=now, pos=rig.veh.p.copy())
    rig.hooks.append(hook)
    rig.fly()
    assert rig.link.phase == "aborted" and not rig.veh.armed
    assert np.linalg.norm(rig.veh.p[:2] - state["pos"][:2]) < 0.3


def test_someone_else_taking_over_interrupts_then_abort_lands():
    rig = Rig(*FAST)
    state = {}

    def hook(now):
        if "took" not in state and rig.link.progress.waypoint == 3:
            assert rig.veh._request_mode("AUTO.LOITER") == mav.MAV_RESULT_ACCEPTED  # e.g. the RC pilot
            state["took"] = now
        if "took" in state and "aborted" not in state and rig.link.phase == "interrupted_wait" \
                and now > state["took"] + 3.0:
            state["aborted"] = now
            state["held"] = rig.veh.mode
            rig.link.abort()
    rig.hooks.append(hook)
    rig.fly()
    (ev,) = rig.events("survey_interrupted")
    assert ev["reason"] == "mode changed by someone else" and ev["lane"] == 1
    assert state["held"] == "AUTO.LOITER"  # we did not fight the pilot
    assert rig.link.phase == "aborted" and not rig.veh.armed and rig.veh.mode == "AUTO.LAND"


def test_busy_link_refuses_a_second_survey():
    rig = Rig(*FAST)
    rig.link.fly_survey(rig.plan)
    with pytest.raises(RuntimeError, match="already running"):
        rig.link.fly_survey(rig.plan)


# --- the command protocol against scripted vehicles ---------------------------------------------

class ScriptedVehicle:
    """A bare MAVLink vehicle: heartbeat, pose, and a fixed answer (or none) to every command."""

    def __init__(self, end, result, *, airborne: bool = False):
        self.end, self.result, self.airborne = end, result, airborne
        end.set_source(1, 1)
        self.commands = []
        self._next = 0.0

    def step(self, now):
        for m in self.end.poll(now):
            if m.get_type() == "COMMAND_LONG":
                self.commands.append((now, m.command, m.confirmation))
                if self.result is not None:
                    self.end.mav.command_ack_send(m.command, self.result, 0, 0, 245, 190)
        if now >= self._next:
            self._next = now + 0.1
            armed = mav.MAV_MODE_FLAG_SAFETY_ARMED if self.airborne else 0
            self.end.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 1 | armed, 3 << 16, 3)
            if self.airborne:
                self.end.mav.extended_sys_state_send(0, mav.MAV_LANDED_STATE_IN_AIR)
            self.end.mav.local_position_ned_send(int(now * 1000), 0, 0, 0, 0, 0, 0)
            self.end.mav.attitude_send(int(now * 1000), 0, 0, 0, 0, 0, 0)


@pytest.mark.parametrize("result", [None, mav.MAV_RESULT_DENIED])
def test_unanswered_or_denied_command_fails_the_survey(result):
    cfg = load_config("/dev/null")
    a, b = memory_pipe()
    veh = ScriptedVehicle(b, result)
    link = UavLink(cfg, a)
    rig_plan = Rig().plan
    link.fly_survey(rig_plan)
    run_lockstep(veh.step, link.update, stop=lambda: link.done, max_s=60)
    assert link.phase == "failed"
    sent = [c for _, c, _ in veh.commands]
    assert set(sent) == {mav.MAV_CMD_DO_SET_MODE}
    if result is None:  # retransmitted with `confirmation` counting up, then given up
        assert [conf for *_, conf in veh.commands] == list(range(cfg.mavlink.command_retries + 1))
        assert link.events[-2]["reason"] == "offboard failed: no COMMAND_ACK"
    else:  # DENIED is final: no retry
        assert len(sent) == 1
        assert [e["result"] for e in link.events if e["type"] == "command_rejected"] == ["DENIED"]


@pytest.mark.parametrize("result, answer", [(mav.MAV_RESULT_ACCEPTED, "ACCEPTED"), (mav.MAV_RESULT_DENIED, "DENIED"),
                                            (None, "no COMMAND_ACK")])
def test_a_guided_command_keeps_the_vehicles_answer_for_the_operator(result, answer):
    cfg = load_config("/dev/null")
    a, b = memory_pipe()
    veh = ScriptedVehicle(b, result, airborne=True)
    link = UavLink(cfg, a)
    t = run_lockstep(veh.step, link.update, stop=lambda: link.telemetry.airborne, max_s=10)
    ticket = link.guided("hold")
    assert link.guided_answer(ticket) is None  # sent, not answered yet
    run_lockstep(veh.step, link.update, stop=lambda: link.guided_answer(ticket) is not None, t0_s=t, max_s=60)
    assert link.guided_answer(ticket) == answer
    said = [e for e in link.events if e["type"] == "guided_answer"]
    assert [(e["ticket"], e["answer"]) for e in said] == [(ticket, answer)]  # once, for the log and the page
    assert [c for _, c, _ in veh.commands] == [mav.MAV_CMD_DO_SET_MODE] * (1 if result is not None else cfg.mavlink.command_retries + 1)
    assert link.phase == "idle"  # a refused operator's command fails no survey


# --- real UDP sockets on loopback (simulated clock 4x the wall clock) ---------------------------

@pytest.mark.slow
def test_udp_survey_completes_with_a_rejected_arm_retried():
    rig = Rig(*FAST, "sim.px4.preflight_s=5.0", transport="udp")
    rig.fly_udp()
    rig.assert_complete()
    rejected = [e for e in rig.events("command_rejected") if e["command"] == "arm"]
    assert len(rejected) >= 2 and all(e["result"] == "TEMPORARILY_REJECTED" for e in rejected)
    assert "preflight" in rejected[0]["text"]
    arm = [e for e in rig.events("command_accepted") if e["command"] == "arm"]
    assert arm[0]["rejections"] == len(rejected) and arm[0]["t"] >= 5.0


@pytest.mark.slow
def test_udp_twenty_percent_loss_both_ways():
    rig = Rig(*FAST, transport="udp", loss=0.2, seed=5)
    rig.fly_udp()
    rig.assert_complete()
    assert rig.imp.dropped["b_to_a"] > 0.15 * rig.imp.sent["b_to_a"]
    assert rig.imp.dropped["a_to_b"] > 0.12 * rig.imp.sent["a_to_b"]


@pytest.mark.slow
def test_udp_link_cut_holds_and_resumes_the_same_lane():
    rig = Rig(*FAST, transport="udp")
    cut = rig.cut_on_lane(1, 5.0)
    rig.fly_udp(max_wall_s=30.0)
    rig.assert_complete()
    assert "AUTO.LOITER" in [m for t, m in rig.modes if t > cut["at"]]
    lost, restored = rig.events("link_lost"), rig.events("link_restored")
    assert len(lost) == 1 and lost[0]["lane"] == 1 and restored[0]["lane"] == 1
    assert [e["lane"] for e in rig.events("lane_complete")] == [0, 1, 2]


def test_pose_buffer_pairs_position_and_attitude_with_different_stamps():
    cfg = load_config("/dev/null")
    a, b = memory_pipe()
    b.set_source(1, 1)
    link = UavLink(cfg, a)
    b.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 1, 3 << 16, 3)
    for k in range(5):  # as PX4 does: the two messages come from different modules
        b.mav.local_position_ned_send(1000 + 20 * k, 1.0 + 0.1 * k, 2.0, -1.0, 0, 0, 0)
        b.mav.attitude_send(1003 + 20 * k, 0.0, 0.0, 0.0, 0, 0, 0)  # heading north
        link.update(0.01 * k)
    assert len(link.pose_buffer) == 5
    t, T = link.pose_buffer.latest()
    assert t == pytest.approx(1.08)
    assert np.allclose(T[:3, 3], [2.0, 1.4, 1.0])  # NED x north -> ENU y
    assert np.allclose(T[:3, 0], [0.0, 1.0, 0.0])  # body x points north (map +y)
    assert link.telemetry.connected and link.telemetry.mode == "POSCTL"


def test_link_from_config_connects_over_udp():
    cfg = load_config("/dev/null", ["mavlink.connection=udpin:127.0.0.1:0"])
    link = UavLink.from_config(cfg)
    try:
        vehicle = udp_endpoint(f"udpout:127.0.0.1:{link.end.port}", source_system=1, source_component=1)
        vehicle.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 1, 6 << 16, 3)
        t0 = time.monotonic()
        while not link.telemetry.connected and time.monotonic() - t0 < 2.0:
            link.update(time.monotonic() - t0)
            time.sleep(0.005)
        assert link.telemetry.connected and link.telemetry.mode == "OFFBOARD"
        got = []
        while not got and time.monotonic() - t0 < 3.0:  # our heartbeat goes back to the vehicle
            link.update(time.monotonic() - t0)
            got = [m for m in vehicle.poll() if m.get_type() == "HEARTBEAT"]
            time.sleep(0.005)
        assert got and got[0].get_srcSystem() == 245 and got[0].type == mav.MAV_TYPE_GCS
        vehicle.close()
    finally:
        link.close()


def test_link_cut_long_enough_for_a_failsafe_landing_takes_off_again_on_the_same_lane():
    rig = Rig(*FAST, "sim.px4.com_fail_act_t_s=2.0")
    cut = rig.cut_on_lane(1, 12.0)
    rig.fly()
    rig.assert_complete()
    after = [(t, m) for t, m in rig.modes if t > cut["at"]]
    assert [m for _, m in after][:3] == ["AUTO.LOITER", "AUTO.LAND", "OFFBOARD"]
    t_back = after[2][0]
    landed = [T for t, T in rig.truth if cut["at"] + 8.0 < t < cut["at"] + 12.0]
    assert all(T[2, 3] == 0.0 for T in landed)  # PX4 had landed (and disarmed) during the cut
    assert t_back > cut["at"] + 12.0
    (resumed,) = rig.events("survey_resumed")
    assert resumed["lane"] == 1 and resumed["reason"] == "taking off again"
    assert [e["command"] for e in rig.events("command_accepted")].count("arm") == 2
    assert [e["lane"] for e in rig.events("lane_complete")] == [0, 1, 2]


def test_survey_as_a_px4_mission_reaches_every_waypoint_by_position():
    rig = Rig(*FAST, "uav.survey_mode=mission")
    yaw_err = []
    rig.hooks.append(lambda now: rig.link.phase == "survey" and rig.link.wp > 0 and yaw_err.append(
        abs((rig.veh.yaw - rig.plan.yaw_rad + math.pi) % (2 * math.pi) - math.pi)))
    rig.fly()
    rig.assert_complete()
    assert [e["type"] for e in rig.link.events if e["type"] in ("mission_uploaded", "takeoff_complete")] == [
        "mission_uploaded", "takeoff_complete"]
    assert "OFFBOARD" not in {m for _, m in rig.modes} and "AUTO.MISSION" in {m for _, m in rig.modes}
    assert yaw_err and max(yaw_err) < 0.05  # the lanes are flown at the plan's heading, as in offboard
