"""The simulated PX4 against PX4's documented behaviour, driven by raw pymavlink messages.

The ground side here is a bare endpoint: every message is built by hand with pymavlink, so
these tests check the vehicle, not our ground link.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from app.config import load_config
from app.sim.px4 import SimulatedPx4
from app.sim.scenario import load_scenario
from app.mavlink.transport import mavlink2 as mav, memory_pipe
from app.mavlink.px4 import attitude_ned_to_enu, enu_to_ned, ned_to_enu, px4_custom_mode, px4_mode_name

DT = 0.01
OFFBOARD = px4_custom_mode("OFFBOARD")


class Ground:
    """A hand-driven ground station on a memory pipe, with its own clock."""

    def __init__(self, *overrides: str, start=None):
        self.cfg = load_config("/dev/null", overrides=list(overrides))
        self.scenario = load_scenario("full_two_ugvs")
        self.end, vend = memory_pipe()
        self.end.set_source(245, 190)
        self.px4 = SimulatedPx4(self.cfg, self.scenario, vend, seed=3)
        self.t = 0.0
        self.rx: list = []
        self.acks: list = []
        self.sp = None  # (NED position or None, NED velocity or None, yaw or None)
        self.sp_rate = 0.0
        self._next_sp = 0.0
        self.heartbeat = True
        self._next_hb = 0.0

    def run(self, seconds: float, until=None) -> None:
        end = self.t + seconds
        while self.t < end - 1e-9:
            if self.heartbeat and self.t >= self._next_hb:
                self._next_hb = self.t + 1.0
                self.end.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            if self.sp is not None and self.sp_rate > 0 and self.t >= self._next_sp - 1e-9:
                self._next_sp = self.t + 1.0 / self.sp_rate
                self._send_sp()
            self.px4.step(self.t)
            for m in self.end.poll(self.t):
                self.rx.append((self.t, m))
                if m.get_type() == "COMMAND_ACK":
                    self.acks.append(m)
            self.t += DT
            if until is not None and until():
                return

    def _send_sp(self) -> None:
        pos, vel, yaw = self.sp
        mask = 64 | 128 | 256 | 512 | 2048
        if pos is None:
            mask |= 1 | 2 | 4
        if vel is None:
            mask |= 8 | 16 | 32
        if yaw is None:
            mask |= 1024
        x, y, z = pos if pos is not None else (0, 0, 0)
        vx, vy, vz = vel if vel is not None else (0, 0, 0)
        self.end.mav.set_position_target_local_ned_send(int(self.t * 1000), 1, 1, mav.MAV_FRAME_LOCAL_NED, mask,
                                                        x, y, z, vx, vy, vz, 0, 0, 0, yaw or 0.0, 0)

    def command(self, command: int, *params: float) -> int:
        """Send a COMMAND_LONG and return the COMMAND_ACK result."""
        p = list(params) + [0.0] * (7 - len(params))
        n = len(self.acks)
        self.end.mav.command_long_send(1, 1, command, 0, *p)
        self.run(0.1, until=lambda: len(self.acks) > n)
        assert len(self.acks) > n, "no COMMAND_ACK"
        ack = self.acks[-1]
        assert ack.command == command
        return int(ack.result)

    def set_mode(self, name: str) -> int:
        main, sub = px4_custom_mode(name)
        return self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def arm(self, value: float = 1.0) -> int:
        return self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, value)

    def of_type(self, kind: str) -> list:
        return [(t, m) for t, m in self.rx if m.get_type() == kind]

    def take_off_offboard(self, height: float = 1.0) -> np.ndarray:
        """Stream a position above the start, OFFBOARD, arm, climb; returns the NED target."""
        start = self.px4.p.copy()
        target = enu_to_ned([start[0], start[1], height])
        self.sp, self.sp_rate = (target, None, None), 10.0
        self.run(1.5)
        assert self.set_mode("OFFBOARD") == mav.MAV_RESULT_ACCEPTED
        assert self.arm() == mav.MAV_RESULT_ACCEPTED
        self.run(6.0)
        assert np.linalg.norm(self.px4.p - ned_to_enu(target)) < 0.05
        return target


def test_heartbeat_and_telemetry_follow_px4():
    g = Ground()
    g.run(5.0)
    hbs = g.of_type("HEARTBEAT")
    assert 4 <= len(hbs) <= 6  # 1 Hz
    hb = hbs[-1][1]
    assert hb.type == mav.MAV_TYPE_QUADROTOR and hb.autopilot == mav.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert px4_mode_name(hb.custom_mode) == "POSCTL" and hb.get_srcSystem() == 1
    # pose at >= 30 Hz once EKF2 has a position (ekf_init_s = 1 s), stamped on the vehicle clock
    lpn = g.of_type("LOCAL_POSITION_NED")
    att = g.of_type("ATTITUDE")
    assert len(lpn) / 4.0 >= 30 and len(att) / 4.0 >= 30
    stamps = np.array([m.time_boot_ms for _, m in lpn])
    assert stamps[0] >= 1000 and np.all(np.diff(stamps) > 0)
    assert abs(stamps[-1] / 1000 - g.px4.time_boot_s) < 0.05
    # the estimate is the truth (start on the floor) plus millimetre noise, in NED
    last = lpn[-1][1]
    assert np.allclose(ned_to_enu([last.x, last.y, last.z]), [*g.scenario.uav.start, 0.0], atol=0.01)
    for kind in ("EXTENDED_SYS_STATE", "SYS_STATUS", "BATTERY_STATUS"):
        assert g.of_type(kind), kind
    assert g.of_type("EXTENDED_SYS_STATE")[-1][1].landed_state == mav.MAV_LANDED_STATE_ON_GROUND
    assert g.of_type("BATTERY_STATUS")[-1][1].battery_remaining == 100


def test_offboard_needs_a_recent_setpoint_as_px4s_offboard_check():
    g = Ground()
    g.run(1.5)
    assert g.set_mode("OFFBOARD") == mav.MAV_RESULT_TEMPORARILY_REJECTED  # no setpoint at all
    g.sp = ((0.0, 0.0, -1.0), None, None)
    g._send_sp()  # one setpoint, as MAVSDK's offboard.start() sends before it asks
    assert g.set_mode("OFFBOARD") == mav.MAV_RESULT_ACCEPTED
    assert g.set_mode("POSCTL") == mav.MAV_RESULT_ACCEPTED
    g.run(g.cfg.sim.px4.com_of_loss_t_s + 0.1)  # the setpoint is now older than COM_OF_LOSS_T
    assert g.set_mode("OFFBOARD") == mav.MAV_RESULT_TEMPORARILY_REJECTED
    g.sp_rate, g._next_sp = 5.0, g.t
    g.run(0.3)
    assert g.set_mode("OFFBOARD") == mav.MAV_RESULT_ACCEPTED
    g.run(1.1)
    assert px4_mode_name(g.of_type("HEARTBEAT")[-1][1].custom_mode) == "OFFBOARD"


def test_command_results_follow_px4():
    g = Ground("sim.px4.ekf_init_s=2.0")
    g.run(0.5)
    assert g.arm() == mav.MAV_RESULT_TEMPORARILY_REJECTED  # no position estimate yet
    assert "position" in g.px4.statustexts[-1][1]
    assert g.arm(2.0) == mav.MAV_RESULT_DENIED  # invalid parameter
    assert g.command(mav.MAV_CMD_DO_SET_MODE, 0, 6, 0) == mav.MAV_RESULT_DENIED  # no custom mode flag
    assert g.command(mav.MAV_CMD_DO_SET_HOME, 1) == mav.MAV_RESULT_UNSUPPORTED
    assert g.set_mode("AUTO.MISSION") == mav.MAV_RESULT_TEMPORARILY_REJECTED  # no mission
    g.run(2.0)
    assert g.arm() == mav.MAV_RESULT_ACCEPTED
    assert g.arm() == mav.MAV_RESULT_ACCEPTED  # already armed
    assert g.arm(0.0) == mav.MAV_RESULT_ACCEPTED  # disarm on the ground


def test_takeoff_land_and_auto_disarm():
    g = Ground()
    g.run(1.2)
    assert g.arm() == mav.MAV_RESULT_ACCEPTED
    amsl = g.cfg.sim.px4.origin_alt_m + 0.8  # param7 is AMSL; home is on the floor at the origin's altitude
    assert g.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, amsl) == mav.MAV_RESULT_ACCEPTED
    assert g.px4.mode == "AUTO.TAKEOFF"
    g.run(5.0)
    assert abs(g.px4.p[2] - 0.8) < 0.06 and g.px4.mode == "AUTO.LOITER"
    assert g.arm(0.0) == mav.MAV_RESULT_TEMPORARILY_REJECTED  # not in the air
    assert g.of_type("EXTENDED_SYS_STATE")[-1][1].landed_state == mav.MAV_LANDED_STATE_IN_AIR
    xy = g.px4.p[:2].copy()
    assert g.command(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    g.run(1.0)
    assert g.of_type("EXTENDED_SYS_STATE")[-1][1].landed_state == mav.MAV_LANDED_STATE_LANDING
    g.run(5.0)
    assert g.px4.p[2] == 0.0 and not g.px4.armed  # landed and auto-disarmed (COM_DISARM_LAND)
    assert np.linalg.norm(g.px4.p[:2] - xy) < 0.02


def test_type_mask_position_velocity_and_yaw():
    g = Ground()
    target = g.take_off_offboard(1.0)
    # velocity only: 0.3 m/s north (ENU +y)
    g.sp = (None, (0.3, 0.0, 0.0), None)
    g.run(3.0)
    assert np.allclose(g.px4.v, [0.0, 0.3, 0.0], atol=0.02)
    # position with a yaw: 90 deg NED (east, ENU yaw 0) -> -90 deg NED (west, ENU pi)
    g.sp = (target, None, -math.pi / 2)
    g.run(8.0)
    assert np.linalg.norm(g.px4.p - ned_to_enu(target)) < 0.03
    assert abs(abs(g.px4.yaw) - math.pi) < 0.03
    att = g.of_type("ATTITUDE")[-1][1]
    assert abs(att.yaw + math.pi / 2) < 0.03  # sent back in NED


def test_speed_and_acceleration_limits_and_tilt():
    g = Ground("sim.px4.mpc_xy_vel_max=1.0", "sim.px4.mpc_acc_hor=1.5")
    target = g.take_off_offboard(1.0)
    far = target + np.array([0.0, 4.0, 0.0])  # 4 m along ENU x
    g.sp = (far, None, None)
    speeds, poses = [], []
    for _ in range(150):
        g.run(DT)
        speeds.append(np.linalg.norm(g.px4.v[:2]))
        poses.append(g.px4.true_pose())
    speeds = np.array(speeds)
    assert speeds.max() <= 1.0 + 1e-6
    assert np.abs(np.diff(speeds)).max() / DT <= 1.5 + 1e-6
    # accelerating along +x: the nose pitches down, the body z axis leans forward
    z_axis = poses[20][:3, 2]
    assert z_axis[0] > 0.05 and abs(z_axis[1]) < 0.01
    assert np.allclose(poses[20][:3, :3].T @ poses[20][:3, :3], np.eye(3), atol=1e-9)


def test_estimate_is_noisy_and_lagging_truth():
    g = Ground("sim.px4.est_lag_s=0.1")
    g.take_off_offboard(1.0)
    g.sp = (None, (0.0, 0.5, 0.0), None)  # 0.5 m/s along ENU x
    g.run(3.0)
    est = g.px4.estimate_log
    t_last, T_est = est.latest()
    truth_x = g.px4.p[0]
    lag_error = truth_x - T_est[0, 3]
    assert 0.03 < lag_error < 0.08  # 0.5 m/s x 0.1 s behind (and the last step)


def test_offboard_loss_holds_then_lands():
    g = Ground()
    g.take_off_offboard(1.0)
    held_at = g.px4.p.copy()
    g.sp_rate = 0.0  # setpoints stop
    g.run(0.9)
    assert g.px4.mode == "OFFBOARD"
    g.run(0.3)
    assert g.px4.mode == "AUTO.LOITER"  # COM_OF_LOSS_T = 1 s
    g.run(4.5)
    assert g.px4.mode == "AUTO.LOITER" and np.linalg.norm(g.px4.p - held_at) < 0.05
    g.run(0.5)
    assert g.px4.mode == "AUTO.LAND"  # after COM_FAIL_ACT_T = 5 s
    g.run(6.0)
    assert not g.px4.armed and g.px4.p[2] == 0.0
    assert any("offboard_loss" in t for _, t in g.px4.statustexts)


def test_offboard_loss_clears_when_the_stream_returns():
    g = Ground()
    g.take_off_offboard(1.0)
    g.sp_rate = 0.0
    g.run(2.0)
    assert g.px4.mode == "AUTO.LOITER"
    g.sp_rate = 10.0
    g.run(0.5)
    assert g.px4.mode == "OFFBOARD"
    g.run(6.0)
    assert g.px4.mode == "OFFBOARD" and g.px4.armed


def test_datalink_loss_returns_home_and_lands():
    g = Ground("sim.px4.com_dl_loss_t_s=2.0", "sim.px4.com_fail_act_t_s=1.0", "sim.px4.nav_dll_act=return")
    target = g.take_off_offboard(1.0)
    g.sp = (target + np.array([1.0, 1.0, 0.0]), None, None)
    g.run(3.0)
    g.heartbeat = False  # setpoints keep coming, heartbeats stop
    g.run(2.5)
    assert g.px4.mode == "AUTO.LOITER"
    g.run(1.0)
    assert g.px4.mode == "AUTO.RTL"
    g.run(12.0)
    assert not g.px4.armed
    assert np.linalg.norm(g.px4.p[:2] - np.array(g.scenario.uav.start)) < 0.06


def test_low_battery_returns_and_critical_lands():
    g = Ground("sim.px4.bat_initial_pct=20.0", "sim.px4.bat_hover_current_a=60.0", "sim.px4.com_fail_act_t_s=0.5")
    target = g.take_off_offboard(1.0)
    g.sp = (target + np.array([1.5, 1.5, 0.0]), None, None)  # fly away from home
    g.run(30.0, until=lambda: g.px4.mode == "AUTO.RTL")
    assert g.px4.mode == "AUTO.RTL" and g.px4.battery_pct < 15.0
    assert g.of_type("BATTERY_STATUS")[-1][1].charge_state == mav.MAV_BATTERY_CHARGE_STATE_LOW
    assert g.set_mode("OFFBOARD") == mav.MAV_RESULT_ACCEPTED  # the user may take over...
    g.run(30.0, until=lambda: g.px4.mode == "AUTO.LAND")
    assert g.px4.mode == "AUTO.LAND" and g.px4.battery_pct < 7.0  # ...but critical always lands
    g.run(10.0)
    assert not g.px4.armed and g.px4.p[2] == 0.0
    assert g.arm() == mav.MAV_RESULT_TEMPORARILY_REJECTED  # no arming on a critical battery


@pytest.mark.parametrize("seed", [0, 1])
def test_same_seed_same_flight(seed):
    def fly():
        g = Ground()
        g.px4.rng = np.random.default_rng(seed)
        g.take_off_offboard(1.0)
        return [m.x for _, m in g.of_type("LOCAL_POSITION_NED")]
    assert fly() == fly()


def test_true_pose_and_estimate_frames_agree():
    g = Ground()
    g.take_off_offboard(1.0)
    g.sp = (None, (0.0, 0.0, 0.0), -math.pi / 2 + 0.5)
    g.run(4.0)
    T = g.px4.true_pose()
    att = g.of_type("ATTITUDE")[-1][1]
    R = attitude_ned_to_enu(att.roll, att.pitch, att.yaw)
    angle = np.degrees(np.arccos(np.clip((np.trace(R.T @ T[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 1.0


def _int_param(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", value))[0]


def test_parameter_protocol_reads_and_sets_px4_parameters():
    g = Ground()
    g.run(0.2)
    g.end.mav.param_request_list_send(1, 1)
    g.run(0.1)
    values = {m.param_id: m for _, m in g.of_type("PARAM_VALUE")}
    assert values["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    assert values["COM_OF_LOSS_T"].param_count == len(values)
    assert _int_param(values["NAV_DLL_ACT"].param_value) == 2  # return
    assert values["NAV_DLL_ACT"].param_type == mav.MAV_PARAM_TYPE_INT32
    # a valid change is applied and echoed; an invalid one is refused and the old value echoed
    g.end.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 2.0, mav.MAV_PARAM_TYPE_REAL32)
    g.end.mav.param_set_send(1, 1, b"NAV_DLL_ACT", struct.unpack("<f", struct.pack("<i", 3))[0],
                             mav.MAV_PARAM_TYPE_INT32)
    g.end.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", -1.0, mav.MAV_PARAM_TYPE_REAL32)
    g.run(0.1)
    echoed = [m for _, m in g.of_type("PARAM_VALUE")][-3:]
    assert [m.param_id for m in echoed] == ["COM_OF_LOSS_T", "NAV_DLL_ACT", "MPC_XY_VEL_MAX"]
    assert echoed[0].param_value == pytest.approx(2.0) and echoed[2].param_value == pytest.approx(2.0)
    assert g.px4.cfg.com_of_loss_t_s == 2.0 and g.px4.cfg.nav_dll_act == "land"
    assert "mpc_xy_vel_max" in g.px4.statustexts[-1][1] or "must be" in g.px4.statustexts[-1][1]
    # the new COM_OF_LOSS_T is in force
    g.take_off_offboard(1.0)
    g.sp_rate = 0.0
    g.run(1.5)
    assert g.px4.mode == "OFFBOARD"
    g.run(0.7)
    assert g.px4.mode == "AUTO.LOITER"


def test_autopilot_version_on_request():
    g = Ground()
    assert g.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mav.MAV_RESULT_ACCEPTED
    g.run(0.05)
    (_, v), = g.of_type("AUTOPILOT_VERSION")
    assert v.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert v.capabilities & mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED


# --- issue 13: PX4 as standard clients see it ----------------------------------------------------

def _nan(n: int) -> list[float]:
    return [math.nan] * n


def test_nan_and_inf_params_as_the_command_protocol_defines_them():
    g = Ground()
    g.run(1.2)
    # MAVSDK's arm: param1 = 1 and NaN in every unused param
    assert g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, *_nan(6)) == mav.MAV_RESULT_ACCEPTED and g.px4.armed
    assert g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, math.inf, *_nan(5)) == mav.MAV_RESULT_ACCEPTED
    for bad in (math.nan, math.inf, -math.inf, 1e30):  # a value is needed: DENIED, never a crash
        assert g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, bad) == mav.MAV_RESULT_DENIED
        assert g.command(mav.MAV_CMD_DO_SET_MODE, bad, 6, 0) == mav.MAV_RESULT_DENIED
        assert g.command(mav.MAV_CMD_DO_SET_MODE, 1, bad, 0) == mav.MAV_RESULT_DENIED
        assert g.command(mav.MAV_CMD_REQUEST_MESSAGE, bad) == mav.MAV_RESULT_DENIED
        assert g.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 32, bad) == mav.MAV_RESULT_DENIED
    assert g.px4.rx_errors == 0 and not g.px4.armed


def test_command_int_is_answered_like_command_long():
    g = Ground()
    g.run(1.2)
    n = len(g.acks)
    g.end.mav.command_int_send(1, 1, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    g.end.mav.command_int_send(1, 1, mav.MAV_FRAME_GLOBAL, 4242, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    g.end.mav.command_int_send(1, 1, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0,
                               g.cfg.sim.px4.origin_alt_m + 0.7)
    g.run(0.2)
    assert [(a.command, a.result) for a in g.acks[n:]] == [
        (mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, mav.MAV_RESULT_ACCEPTED), (4242, mav.MAV_RESULT_UNSUPPORTED),
        (mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_RESULT_ACCEPTED)]
    assert all(a.target_system == 245 and a.target_component == 190 for a in g.acks[n:])


def test_set_message_interval_and_request_message():
    g = Ground()
    g.run(1.5)
    lpn = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    assert g.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 100_000) == mav.MAV_RESULT_ACCEPTED  # 10 Hz
    t0 = g.t
    g.run(2.0)
    assert len([1 for t, _ in g.of_type("LOCAL_POSITION_NED") if t > t0]) == pytest.approx(20, abs=2)
    assert g.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, -1) == mav.MAV_RESULT_ACCEPTED  # off
    t0 = g.t
    g.run(1.0)
    assert not [1 for t, _ in g.of_type("LOCAL_POSITION_NED") if t > t0]
    assert g.command(mav.MAV_CMD_GET_MESSAGE_INTERVAL, lpn) == mav.MAV_RESULT_ACCEPTED
    g.run(0.05)
    assert g.of_type("MESSAGE_INTERVAL")[-1][1].interval_us == -1
    assert g.command(mav.MAV_CMD_REQUEST_MESSAGE, lpn) == mav.MAV_RESULT_ACCEPTED  # once, though off
    g.run(0.05)
    assert g.of_type("LOCAL_POSITION_NED")[-1][0] > t0
    assert g.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 0) == mav.MAV_RESULT_ACCEPTED  # default again
    assert g.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == mav.MAV_RESULT_DENIED
    assert g.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN) == mav.MAV_RESULT_ACCEPTED


def test_sys_status_prearm_bit_follows_the_prearm_checks():
    g = Ground("sim.px4.ekf_init_s=1.0")
    g.run(0.6)
    s = g.of_type("SYS_STATUS")[-1][1]
    assert s.onboard_control_sensors_present & mav.MAV_SYS_STATUS_PREARM_CHECK
    assert not s.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK  # no estimate yet
    g.run(1.0)
    assert g.of_type("SYS_STATUS")[-1][1].onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK


def test_com_dl_loss_t_is_an_int32_and_a_type_mismatch_is_refused():
    g = Ground()
    g.end.mav.param_request_read_send(1, 1, b"COM_DL_LOSS_T", -1)
    g.run(0.05)
    v = g.of_type("PARAM_VALUE")[-1][1]
    assert v.param_type == mav.MAV_PARAM_TYPE_INT32 and _int_param(v.param_value) == 10
    g.end.mav.param_set_send(1, 1, b"COM_DL_LOSS_T", 12.0, mav.MAV_PARAM_TYPE_REAL32)  # wrong type
    g.end.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", math.nan, mav.MAV_PARAM_TYPE_REAL32)
    g.run(0.05)
    assert g.px4.cfg.com_dl_loss_t_s == 10.0 and g.px4.cfg.com_of_loss_t_s == 1.0
    g.end.mav.param_set_send(1, 1, b"COM_DL_LOSS_T", struct.unpack("<f", struct.pack("<i", 12))[0],
                             mav.MAV_PARAM_TYPE_INT32)
    g.run(0.05)
    assert g.px4.cfg.com_dl_loss_t_s == 12.0 and _int_param(g.of_type("PARAM_VALUE")[-1][1].param_value) == 12


def test_mav_sys_id_change_applies_to_sending_and_listening():
    g = Ground()
    g.end.mav.param_set_send(1, 1, b"MAV_SYS_ID", struct.unpack("<f", struct.pack("<i", 7))[0],
                             mav.MAV_PARAM_TYPE_INT32)
    g.run(0.05)
    echo = g.of_type("PARAM_VALUE")[-1][1]
    assert echo.get_srcSystem() == 7 and _int_param(echo.param_value) == 7
    g.run(1.1)
    assert g.of_type("HEARTBEAT")[-1][1].get_srcSystem() == 7
    n = len(g.acks)
    g.end.mav.command_long_send(7, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                0, 0, 0, 0, 0, 0)
    g.end.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                0, 0, 0, 0, 0, 0)  # the old id is no longer ours
    g.run(0.1)
    assert len(g.acks) == n + 1 and g.acks[-1].get_srcSystem() == 7


def test_home_is_set_at_arming_and_rtl_climbs_to_rtl_return_alt():
    g = Ground("sim.px4.rtl_return_alt=1.5")
    target = g.take_off_offboard(1.0)
    home = g.of_type("HOME_POSITION")[-1][1]
    assert (home.x, home.y, home.z) == pytest.approx(tuple(enu_to_ned(g.px4.home)), abs=1e-4)
    g.sp = (target + np.array([1.0, 1.0, 0.0]), None, None)
    g.run(4.0)
    assert g.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH) == mav.MAV_RESULT_ACCEPTED
    g.run(20.0, until=lambda: not g.px4.armed)
    peak = max(-m.z for _, m in g.of_type("LOCAL_POSITION_NED"))
    assert peak == pytest.approx(1.5, abs=0.06) and not g.px4.armed
    assert np.linalg.norm(g.px4.p[:2] - g.px4.home[:2]) < 0.05


def test_modes_need_what_px4s_mode_checks_ask():
    g = Ground("sim.px4.ekf_init_s=3.0")
    g.run(0.5)
    for name in ("AUTO.RTL", "AUTO.LOITER", "AUTO.MISSION", "AUTO.LAND", "OFFBOARD"):
        assert g.set_mode(name) == mav.MAV_RESULT_TEMPORARILY_REJECTED, name  # no position estimate
    assert g.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    g.run(3.0)
    assert g.set_mode("AUTO.LOITER") == mav.MAV_RESULT_ACCEPTED
    assert g.set_mode("AUTO.MISSION") == mav.MAV_RESULT_TEMPORARILY_REJECTED  # no mission
    assert "no mission" in g.px4.statustexts[-1][1]


def _mission_item(seq: int, lat: float, lon: float, alt: float, command: int = mav.MAV_CMD_NAV_WAYPOINT,
                  frame: int = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
    return (1, 1, seq, frame, command, 0, 1, 0.0, 0.1, 0.0, math.nan, int(lat * 1e7), int(lon * 1e7), alt)


def _serve_requests(g: Ground, items: list) -> list:
    """Answer each MISSION_REQUEST_INT with its item until the vehicle's MISSION_ACK."""
    done = len(g.of_type("MISSION_ACK"))
    answered = 0
    for _ in range(200):
        g.run(0.02)
        reqs = g.of_type("MISSION_REQUEST_INT")
        while answered < len(reqs):
            g.end.mav.mission_item_int_send(*items[reqs[answered][1].seq])
            answered += 1
        if len(g.of_type("MISSION_ACK")) > done:
            return [m for _, m in g.of_type("MISSION_ACK")[done:]]
    raise AssertionError("no MISSION_ACK")


def test_mission_protocol_upload_download_clear_and_fly():
    g = Ground()
    g.run(1.2)
    lat0, lon0 = g.cfg.sim.px4.origin_lat_deg, g.cfg.sim.px4.origin_lon_deg
    here = g.px4.proj.reproject(*enu_to_ned(g.px4.p)[:2])
    east = g.px4.proj.reproject(*enu_to_ned(g.px4.p + [0.6, 0.0, 0.0])[:2])
    items = [_mission_item(0, *here, 1.0, mav.MAV_CMD_NAV_TAKEOFF), _mission_item(1, *east, 1.0),
             _mission_item(2, 0, 0, math.nan, mav.MAV_CMD_NAV_LAND)]
    # a bad item ends the upload with the reason; the stored plan does not change
    g.end.mav.mission_count_send(1, 1, 2)
    acks = _serve_requests(g, [items[0], _mission_item(1, *east, 1.0, frame=mav.MAV_FRAME_LOCAL_NED)])
    assert acks[-1].type == mav.MAV_MISSION_UNSUPPORTED_FRAME and g.px4.mission.items == []
    g.end.mav.mission_count_send(1, 1, 65535)
    g.run(0.05)
    assert g.of_type("MISSION_ACK")[-1][1].type == mav.MAV_MISSION_NO_SPACE
    g.end.mav.mission_count_send(1, 1, len(items))
    assert _serve_requests(g, items)[-1].type == mav.MAV_MISSION_ACCEPTED
    # download
    g.end.mav.mission_request_list_send(1, 1)
    g.run(0.05)
    assert g.of_type("MISSION_COUNT")[-1][1].count == 3
    g.end.mav.mission_request_int_send(1, 1, 1)
    g.run(0.05)
    got = g.of_type("MISSION_ITEM_INT")[-1][1]
    assert (got.seq, got.x, got.y, got.z) == (1, items[1][11], items[1][12], 1.0)
    g.end.mav.mission_ack_send(1, 1, mav.MAV_MISSION_ACCEPTED)
    # fly it: arm, AUTO.MISSION, items reached in order, landed where the land item says
    assert g.arm() == mav.MAV_RESULT_ACCEPTED
    assert g.set_mode("AUTO.MISSION") == mav.MAV_RESULT_ACCEPTED
    g.run(30.0, until=lambda: not g.px4.armed)
    assert [m.seq for _, m in g.of_type("MISSION_ITEM_REACHED")] == [0, 1, 2]
    assert np.linalg.norm(g.px4.p[:2] - (np.array(g.px4.home[:2]) + [0.6, 0.0])) < 0.1 and g.px4.p[2] == 0.0
    assert g.of_type("MISSION_CURRENT")[-1][1].mission_state == mav.MISSION_STATE_COMPLETE
    assert abs(lat0 - here[0]) < 1e-4 and abs(lon0 - here[1]) < 1e-4  # the map origin is the EKF origin
    g.end.mav.mission_clear_all_send(1, 1)
    g.run(0.05)
    assert g.of_type("MISSION_ACK")[-1][1].type == mav.MAV_MISSION_ACCEPTED and g.px4.mission.items == []
