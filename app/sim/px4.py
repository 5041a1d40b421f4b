"""A simulated PX4 multicopter that speaks MAVLink 2 (every byte encoded by pymavlink).

What a ground station sees is what PX4 does (v1.14 semantics, simplified):
- HEARTBEAT 1 Hz (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base_mode flags, PX4 custom_mode
  = main_mode << 16 | sub_mode << 24); LOCAL_POSITION_NED and ATTITUDE at
  `telemetry_rate_hz` (stamped time_boot_ms, the vehicle clock); EXTENDED_SYS_STATE 5 Hz
  (landed state); SYS_STATUS 2 Hz; BATTERY_STATUS 1 Hz (with charge_state); STATUSTEXT on
  failsafes and rejections.
  GLOBAL_POSITION_INT (about the EKF origin `origin_*`), HOME_POSITION, MISSION_CURRENT; every
  stream's rate set by MAV_CMD_SET_MESSAGE_INTERVAL, any of them (and AUTOPILOT_VERSION,
  GPS_GLOBAL_ORIGIN) sent once on MAV_CMD_REQUEST_MESSAGE; TIMESYNC answered.
- Every COMMAND_LONG and COMMAND_INT addressed to us is answered by one COMMAND_ACK: ACCEPTED,
  TEMPORARILY_REJECTED where PX4's checks deny it now (a mode whose requirements are not met,
  arming while a pre-arm check fails, disarming in the air), DENIED for invalid parameters
  (NaN where a value is needed, inf, out of range), UNSUPPORTED for commands it does not know.
  NaN in a param the command does not need is "unset", as the command protocol defines it.
- SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) with its type_mask: position, velocity
  (feed-forward when both), yaw, yaw rate. Other frames, and inf anywhere, are ignored.
- The parameter protocol (PARAM_REQUEST_LIST / _READ / PARAM_SET) over the PX4 names in
  :data:`PX4_PARAMS`, with PX4's types, checked like config.toml; the mission protocol and
  AUTO.MISSION (app/sim/px4_mission.py); home set when the estimate first is valid and at
  every arming; RTL climbs to RTL_RETURN_ALT above home, returns and lands.
- One message can never stop the vehicle: a handler that raises is logged and counted in
  `rx_errors` (a bug to fix: the fuzz tests assert it stays 0).
- Failsafes: offboard loss (no setpoint for COM_OF_LOSS_T), data-link loss (no ground heartbeat
  for COM_DL_LOSS_T), low and critical battery. Each holds for COM_FAIL_ACT_T, then acts
  (COM_OBL_RC_ACT, NAV_DLL_ACT, COM_LOW_BAT_ACT; critical battery lands). If the condition
  clears during the hold the vehicle returns to the mode the user asked for; a mode change by
  the ground station during the hold or after the action is a takeover that ends the failsafe.
  Battery failsafes never clear.

Dynamics: a position controller (P on position plus velocity feed-forward, speed limits,
acceleration limits) drives a point mass; the attitude tilts with the (filtered) acceleration
and turns to the yaw setpoint at MPC_YAWRAUTO_MAX. Battery drains with the hover current
while armed. No wall clock inside: `step(now_s)` with an injected clock does everything.

Frames: the simulated world is ENU in `map` (x right along the arena, z up, body FLU).
LOCAL_POSITION_NED's origin is the map origin (the arena's lower-left corner): NED x = ENU y,
NED y = ENU x, NED z = -ENU z; conversions are app.mavlink.link's. The pose sent is the EKF
*estimate*: the truth `est_lag_s` ago plus white noise and a constant bias drawn per run
(`est_pos_bias_sigma_m`, `est_att_bias_sigma_deg`; app/sim/realism.py), stamped with the current time.
"""

from __future__ import annotations

import logging
import math
import struct
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from app.mavlink.transport import Endpoint, mavlink2 as mav, signing_key
from app.mavlink.px4 import (PX4_MAIN, PX4_SUB_AUTO, LocalProjection, attitude_enu_to_ned, command_int, enu_to_ned,
                             ned_to_enu, px4_custom_mode, yaw_ned_to_enu)
from app.sim.px4_mission import SKIPPED_COMMANDS, MissionServer, item_target
from app.sim.realism import EstimateBias
from pipeline.frames import PoseBuffer, transform
from pipeline.params import ParamError, updated

log = logging.getLogger(__name__)

G = 9.81
_MAX_SETPOINT_M = 1e4  # a setpoint farther than this [m, m/s] from the origin is garbage
_MAX_RATE_HZ = 500.0  # SET_MESSAGE_INTERVAL faster than this is capped

# The streams, by message id, with their default period [s] (None: telemetry_rate_hz). PX4's
# defaults for an onboard link are in src/modules/mavlink/mavlink_main.cpp (configure_streams).
_STREAMS: dict[int, float | None] = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 0.5,
    mav.MAVLINK_MSG_ID_ATTITUDE: None,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: None,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
    mav.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
    mav.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
}
_SUBSTEP_S = 0.01
RX_LOG_S = 600.0  # [s] of received messages kept in `rx_log` (10 min, as the onboard pose log)

MODE_NAMES = {
    (PX4_MAIN["MANUAL"], 0): "MANUAL", (PX4_MAIN["ALTCTL"], 0): "ALTCTL",
    (PX4_MAIN["POSCTL"], 0): "POSCTL", (PX4_MAIN["OFFBOARD"], 0): "OFFBOARD",
    (PX4_MAIN["STABILIZED"], 0): "STABILIZED", (PX4_MAIN["ACRO"], 0): "ACRO",
    **{(PX4_MAIN["AUTO"], v): f"AUTO.{k}" for k, v in PX4_SUB_AUTO.items()},
}
_ACTION_MODE = {"hold": "AUTO.LOITER", "land": "AUTO.LAND", "return": "AUTO.RTL"}

_INT, _REAL = mav.MAV_PARAM_TYPE_INT32, mav.MAV_PARAM_TYPE_REAL32
# PX4 parameters served over the MAVLink parameter protocol: name -> (Px4Config field, PX4's type,
# enum), the types as PX4 declares them (module.yaml / *_params.c: COM_DL_LOSS_T is an int32 in
# seconds, COM_OF_LOSS_T a float). int32 values travel byte-wise in PARAM_VALUE.param_value, as
# PX4 sends them (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).
PX4_PARAMS: dict[str, tuple[str, int, dict | None]] = {
    "MAV_SYS_ID": ("sys_id", _INT, None),
    "COM_OF_LOSS_T": ("com_of_loss_t_s", _REAL, None),
    "COM_OBL_RC_ACT": ("com_obl_rc_act", _INT, {"return": 3, "land": 4, "hold": 5}),
    "COM_FAIL_ACT_T": ("com_fail_act_t_s", _REAL, None),
    "COM_DL_LOSS_T": ("com_dl_loss_t_s", _INT, None),
    "NAV_DLL_ACT": ("nav_dll_act", _INT, {"disabled": 0, "hold": 1, "return": 2, "land": 3}),
    "COM_LOW_BAT_ACT": ("com_low_bat_act", _INT, {"warning": 0, "return": 1, "land": 2}),
    "BAT_LOW_THR": ("bat_low_thr", _REAL, None),
    "BAT_CRIT_THR": ("bat_crit_thr", _REAL, None),
    "BAT1_CAPACITY": ("bat_capacity_mah", _REAL, None),
    "BAT1_N_CELLS": ("bat_n_cells", _INT, None),
    "MPC_XY_VEL_MAX": ("mpc_xy_vel_max", _REAL, None),
    "MPC_XY_CRUISE": ("mpc_xy_cruise", _REAL, None),
    "MPC_ACC_HOR": ("mpc_acc_hor", _REAL, None),
    "MPC_XY_P": ("mpc_xy_p", _REAL, None),
    "MPC_Z_P": ("mpc_z_p", _REAL, None),
    "MPC_Z_VEL_MAX_UP": ("mpc_z_vel_max_up", _REAL, None),
    "MPC_Z_VEL_MAX_DN": ("mpc_z_vel_max_dn", _REAL, None),
    "MPC_ACC_UP_MAX": ("mpc_acc_vert", _REAL, None),
    "MPC_LAND_SPEED": ("mpc_land_speed", _REAL, None),
    "MPC_YAWRAUTO_MAX": ("mpc_yawrauto_max_dps", _REAL, None),
    "MIS_TAKEOFF_ALT": ("mis_takeoff_alt", _REAL, None),
    "NAV_ACC_RAD": ("nav_acc_rad", _REAL, None),
    "RTL_RETURN_ALT": ("rtl_return_alt", _REAL, None),
    "COM_DISARM_LAND": ("com_disarm_land_s", _REAL, None),
    "COM_DISARM_PRFLT": ("com_disarm_prflt_s", _REAL, None),
}
_PARAM_NAMES = list(PX4_PARAMS)


def _param_id(raw) -> str:
    text = raw if isinstance(raw, str) else raw.decode(errors="replace")
    return text.rstrip("\x00")


@dataclass(frozen=True)
class _Cmd:
    """A COMMAND_LONG or COMMAND_INT as the handlers see it: params 1..7 as floats (for
    COMMAND_INT, 5 and 6 are its x and y integers), and who sent it."""
    command: int
    p: tuple[float, ...]
    src: tuple[int, int]

    @classmethod
    def of(cls, m) -> "_Cmd":
        if m.get_type() == "COMMAND_INT":
            p = (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z)
        else:
            p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        return cls(int(m.command), p, (m.get_srcSystem(), m.get_srcComponent()))


@dataclass
class _Failsafe:
    reason: str  # offboard_loss | datalink_loss | battery_low | battery_critical
    since: float
    action: str  # hold | land | return | warning
    acted: bool = False


class SimulatedPx4:
    """PX4 multicopter on one MAVLink endpoint; see the module docstring.

    config: app.config.Config (uses `config.sim.px4`); scenario: takes off from `scenario.uav.start`
    on the floor; transport_end: an app.mavlink.transport Endpoint; seed: estimate noise; boot_s: the
    simulation time [s] at which the autopilot booted, so time_boot_ms = (now - boot_s) * 1000
    (the default 0 makes the vehicle clock the simulation clock).
    """

    def __init__(self, config, scenario, transport_end: Endpoint, *, seed: int, boot_s: float = 0.0):
        self.cfg = config.sim.px4
        self.end = transport_end
        self.end.set_source(self.cfg.sys_id, self.cfg.comp_id)
        key = signing_key(config.mavlink.signing_key, config.mavlink.signing_key_file)
        if key is not None:  # PX4 keeps its key from SETUP_SIGNING; ours shares the console's config
            self.end.enable_signing(key)
        self.rng = np.random.default_rng(seed)
        self.bias = EstimateBias.drawn(self.cfg, seed)  # the estimate's constant error (sim.world.realism)
        sx, sy = scenario.uav.start
        self.p = np.array([float(sx), float(sy), 0.0])  # ENU [m]
        self.v = np.zeros(3)
        self.yaw = 0.0  # ENU [rad]
        self.yaw_rate = 0.0
        self._acc_f = np.zeros(3)
        self.R = np.eye(3)  # R_map_uav (body FLU)
        self.home: np.ndarray | None = None  # set when the estimate is valid, and at every arming
        self.armed = False
        self._armed_at = 0.0
        self._landed_at: float | None = None
        self.on_ground = True
        self.user_mode = "POSCTL"
        self._override: str | None = None  # mode imposed by a failsafe
        self._failsafes: dict[str, _Failsafe] = {}
        self._hold = self.p.copy()
        self._hold_yaw = 0.0
        self._takeoff_alt = self.cfg.mis_takeoff_alt
        self._rtl_phase = "return"  # climb | return | land
        self._rtl_alt = 0.0
        self.proj = LocalProjection(self.cfg.origin_lat_deg, self.cfg.origin_lon_deg)
        self.mission = MissionServer(self)
        self._cruise = self.cfg.mpc_xy_cruise
        self._mis_takeoff = False  # AUTO.MISSION started on the ground: climb first (PX4 does)
        self._mis_hold_until: float | None = None
        self._mis_done = False
        self._intervals: dict[int, float | None] = {}  # SET_MESSAGE_INTERVAL: msg id -> period [s] or None (off)
        self.battery_frac = self.cfg.bat_initial_pct / 100.0
        self._pack_frac = self.battery_frac  # the pack's charge when it went in (BATTERY_STATUS current_consumed)
        self._bat_warned = set()
        self._flew = False  # the pack has flown since it went in (a swap follows a flight)
        self._swap_idle_s = 0.0  # disarmed since the flight [s]
        # offboard signal
        self._sp_last: float | None = None
        self._sp_pos = np.full(3, np.nan)
        self._sp_vel = np.full(3, np.nan)
        self._sp_yaw: float | None = None
        self._sp_yaw_rate: float | None = None
        self._gcs_last: float | None = None
        self._gcs_seen = False
        # clocks
        self.boot_s = float(boot_s)
        self.now_s = self.boot_s
        self._started = False
        self._next: dict[str, float] = {}
        self._truth = deque(maxlen=256)
        self._noise: list = []  # (t, p, R) for the delayed estimate
        self.estimate_log = PoseBuffer(max_age_s=600.0)  # onboard log of what was sent (like a ulog), 10 min
        self.commands_received: list[tuple[float, int, int]] = []  # (t, command, result)
        self.rx_errors = 0  # messages whose handler raised (each logged with its traceback)
        self._timesync_asked: list[int] = []  # ts1 of the TIMESYNC requests that came in this step
        # what arrived from ground stations, for checking a ground link against PX4's rules: the last
        # 10k messages (~7 simulated minutes of a ground link's traffic, ~11 MB) -- it grew with a
        # long survey's flight by ~1.4 MB a minute up to 220 MB -- and of these only the last
        # RX_LOG_S: an idle link's 1 Hz heartbeats alone filled the 10k in 2.8 h, ~6 MB of growth
        self.rx_log: deque = deque(maxlen=10_000)  # (t, type, src system, src component, msg)
        self.statustexts: list[tuple[float, str]] = []

    # --- public ------------------------------------------------------------------------

    @property
    def mode(self) -> str:
        """PX4 flight mode as QGroundControl names it (POSCTL, OFFBOARD, AUTO.LOITER, ...)."""
        return self._override or self.user_mode

    @property
    def battery_pct(self) -> float:
        return 100.0 * self.battery_frac

    @property
    def time_boot_s(self) -> float:
        """The vehicle clock [s] (what time_boot_ms stamps)."""
        return self.now_s - self.boot_s

    def true_pose(self) -> np.ndarray:
        """4x4 T_map_uav: true position (ENU, map) and attitude (body FLU)."""
        return transform(self.R, self.p)

    def step(self, now_s: float) -> None:
        """Read every incoming message, advance the dynamics to `now_s` [s], send what is due."""
        if not self._started:
            self._started = True
            self.now_s = max(self.boot_s, float(now_s))
            self._truth.append((self.time_boot_s, self.p.copy(), self.R.copy()))
        if self.home is None and self._estimate_valid() and not self.armed:
            self._set_home()  # PX4 sets home on the ground once the estimate is valid
        step_start = self.time_boot_s
        for msg in self.end.poll(now_s):
            try:
                self._handle(msg)
            except Exception:  # noqa: BLE001 - one datagram must never stop the vehicle
                self.rx_errors += 1
                log.exception("px4: %s from %d/%d not handled", msg.get_type(), msg.get_srcSystem(),
                              msg.get_srcComponent())
        self.mission.tick(self.now_s)
        dt_total = float(now_s) - self.now_s
        n = max(1, math.ceil(dt_total / _SUBSTEP_S - 1e-9)) if dt_total > 0 else 0
        for _ in range(n):
            dt = dt_total / n
            self.now_s += dt
            self._failsafe_checks()
            self._control(dt)
            self._battery(dt)
            self._truth.append((self.time_boot_s, self.p.copy(), self.R.copy()))
        # a request came in at some time during this step: answer now, stamped at the step's middle
        # (stamping it at either end would bias the ground's offset estimate by half a step)
        for ts1 in self._timesync_asked:
            self.end.mav.timesync_send(int(round((step_start + self.time_boot_s) / 2 * 1e9)), ts1)
        self._timesync_asked.clear()
        self._telemetry()

    # --- incoming ------------------------------------------------------------------------

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind in ("HEARTBEAT", "COMMAND_LONG", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED"):
            self.rx_log.append((self.now_s, kind, msg.get_srcSystem(), msg.get_srcComponent(), msg))
            while self.rx_log[0][0] < self.now_s - RX_LOG_S:
                self.rx_log.popleft()
        if kind == "HEARTBEAT":
            if msg.get_srcSystem() != self.cfg.sys_id:
                self._gcs_last = self.now_s
                self._gcs_seen = True
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:  # a request: answered with our clock (PX4 src/modules/mavlink/mavlink_timesync.cpp)
                self._timesync_asked.append(msg.ts1)
        elif self.mission.handle(msg):
            pass
        elif getattr(msg, "target_system", None) not in (0, self.cfg.sys_id):
            return  # for another vehicle
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_component in (0, self.cfg.comp_id):  # not for a camera or gimbal we do not have
                self._command(_Cmd.of(msg))
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(msg)
        elif kind == "PARAM_REQUEST_LIST":
            for i in range(len(_PARAM_NAMES)):
                self._param_value(i)
        elif kind == "PARAM_REQUEST_READ":
            name = _param_id(msg.param_id)
            i = msg.param_index if msg.param_index >= 0 else _PARAM_NAMES.index(name) if name in PX4_PARAMS else -1
            if 0 <= i < len(_PARAM_NAMES):
                self._param_value(i)
        elif kind == "PARAM_SET":
            self._param_set(msg)

    # --- parameter protocol -----------------------------------------------------------------

    def _param_value(self, index: int) -> None:
        name = _PARAM_NAMES[index]
        field, kind, enum = PX4_PARAMS[name]
        value = getattr(self.cfg, field)
        if kind == _INT:
            number = enum[value] if enum is not None else int(round(value))
            wire = struct.unpack("<f", struct.pack("<i", number))[0]
        else:
            wire = float(value)
        self.end.mav.param_value_send(name.encode(), wire, kind, len(_PARAM_NAMES), index)

    def _param_set(self, m) -> None:
        name = _param_id(m.param_id)
        if name not in PX4_PARAMS:
            self.statustext(mav.MAV_SEVERITY_ERROR, f"Parameter {name} not found")
            return
        field, kind, enum = PX4_PARAMS[name]
        value = self._param_decoded(name, m, kind, enum)
        if value is not None:
            try:
                self.cfg = updated(self.cfg, {field: value}, prefix="sim.px4.")
            except ParamError as exc:
                self.statustext(mav.MAV_SEVERITY_ERROR, f"{name}: {exc.allowed}")
        if field == "sys_id":
            # PX4's mavlink module takes a new MAV_SYS_ID at once (mavlink_main.cpp
            # mavlink_update_parameters): we send and listen as the new id from here on
            self.end.set_source(self.cfg.sys_id, self.cfg.comp_id)
        self._param_value(_PARAM_NAMES.index(name))  # PX4 answers with the value now in force

    def _param_decoded(self, name: str, m, kind: int, enum: dict | None):
        """The config value a PARAM_SET asks for, or None (with a STATUSTEXT) when it cannot be one."""
        if m.param_type != kind:
            self.statustext(mav.MAV_SEVERITY_ERROR, f"{name}: type {m.param_type} sent, PX4 has {kind}")
            return None
        if kind == _REAL:
            if not math.isfinite(m.param_value):
                self.statustext(mav.MAV_SEVERITY_ERROR, f"{name}: {m.param_value} is no value")
                return None
            return float(m.param_value)
        number = struct.unpack("<i", struct.pack("<f", m.param_value))[0]
        if enum is not None:
            names = {v: k for k, v in enum.items()}
            if number not in names:
                self.statustext(mav.MAV_SEVERITY_ERROR, f"{name}: {number} is not one of {sorted(names)}")
                return None
            return names[number]
        field = PX4_PARAMS[name][0]
        return float(number) if isinstance(getattr(self.cfg, field), float) else number

    def _setpoint(self, m) -> None:
        if m.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
            return  # PX4 ignores frames it does not support for this message
        mask = m.type_mask
        pos = np.array([m.x, m.y, m.z], dtype=float)
        vel = np.array([m.vx, m.vy, m.vz], dtype=float)
        for i, bit in enumerate((1, 2, 4)):
            if mask & bit:
                pos[i] = np.nan
        for i, bit in enumerate((8, 16, 32)):
            if mask & bit:
                vel[i] = np.nan
        if np.isnan(pos).all() and np.isnan(vel).all():
            return
        # NaN compares false ("unset"), inf true: what np.nan_to_num first did, at a fraction of
        # its cost (per setpoint, at 50 Hz)
        if (np.abs(pos) > _MAX_SETPOINT_M).any() or (np.abs(vel) > _MAX_SETPOINT_M).any():
            return  # inf or absurd: PX4's position controller would reject it (NaN means "unset")
        self._sp_last = self.now_s
        self._sp_pos = ned_to_enu(pos)
        self._sp_vel = ned_to_enu(vel)
        self._sp_yaw = None if (mask & 1024 or not math.isfinite(m.yaw)) else yaw_ned_to_enu(m.yaw)
        self._sp_yaw_rate = None if (mask & 2048 or not math.isfinite(m.yaw_rate)) else -m.yaw_rate

    def offboard_signal(self) -> bool:
        """PX4's offboard check (src/modules/commander/HealthAndArmingChecks/checks/offboardCheck.cpp):
        the last setpoint is younger than COM_OF_LOSS_T and, for a position setpoint, the
        position estimate is valid. One recent setpoint is enough to switch to OFFBOARD."""
        return self._offboard_alive() and (self._estimate_valid() or bool(np.all(np.isnan(self._sp_pos))))

    def _offboard_alive(self) -> bool:
        return self._sp_last is not None and self.now_s - self._sp_last <= self.cfg.com_of_loss_t_s

    def _estimate_valid(self) -> bool:
        return self.time_boot_s >= self.cfg.ekf_init_s

    def _command(self, c: _Cmd) -> None:
        """Run one command and answer it with exactly one COMMAND_ACK (PX4 mavlink_receiver.cpp
        handle_message_command_both; results as https://mavlink.io/en/services/command.html)."""
        handler = {
            mav.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mav.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mav.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mav.MAV_CMD_NAV_LAND: lambda _c: self._request_mode("AUTO.LAND"),
            mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda _c: self._request_mode("AUTO.RTL"),
            mav.MAV_CMD_MISSION_START: self._cmd_mission_start,
            mav.MAV_CMD_DO_SET_MISSION_CURRENT: self._cmd_set_mission_current,
            mav.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_autopilot_version,
            mav.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mav.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
        }.get(c.command)
        result = mav.MAV_RESULT_UNSUPPORTED if handler is None else handler(c)
        self.commands_received.append((self.now_s, c.command, result))
        self.end.mav.command_ack_send(c.command, result, 0, 0, *c.src)

    def _cmd_autopilot_version(self, c: _Cmd) -> int:
        self._send_autopilot_version()
        return mav.MAV_RESULT_ACCEPTED

    def _reject(self, text: str) -> int:
        self.statustext(mav.MAV_SEVERITY_CRITICAL, text)
        return mav.MAV_RESULT_TEMPORARILY_REJECTED

    def prearm_failure(self) -> str | None:
        """Why PX4's pre-arm checks fail now (None when they pass): what SYS_STATUS reports as
        MAV_SYS_STATUS_PREARM_CHECK and what arming checks first."""
        if not self._estimate_valid():
            return "no local position estimate"
        if self.time_boot_s < self.cfg.preflight_s:
            return "preflight checks still running"
        if self.battery_frac < self.cfg.bat_crit_thr:
            return "battery critical"
        return None

    def _cmd_arm(self, c: _Cmd) -> int:
        arm = command_int(c.p[0])
        force = command_int(c.p[1]) == 21196  # MAVLink's magic number to skip the checks
        if arm == 1:
            if self.armed:
                return mav.MAV_RESULT_ACCEPTED
            why = self.prearm_failure()
            if why is not None and not force:
                return self._reject(f"Arming denied: {why}")
            if self.mode == "OFFBOARD" and not self.offboard_signal():
                return self._reject("Arming denied: no offboard signal")
            if self.mode in ("MANUAL", "ALTCTL", "STABILIZED", "ACRO"):
                return self._reject("Arming denied: manual control lost")
            self.armed, self._armed_at, self._landed_at = True, self.now_s, None
            self._bat_warned.clear()
            self._set_home()  # PX4 Commander sets home at arming
            self.statustext(mav.MAV_SEVERITY_INFO, "Armed by external command")
            return mav.MAV_RESULT_ACCEPTED
        if arm == 0:
            if self.armed and not self.on_ground and not force:
                return self._reject("Disarming denied: not landed")
            self._disarm("external command")
            return mav.MAV_RESULT_ACCEPTED
        return mav.MAV_RESULT_DENIED

    def _cmd_set_mode(self, c: _Cmd) -> int:
        base, main = command_int(c.p[0]), command_int(c.p[1])
        if base is None or main is None or not base & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mav.MAV_RESULT_DENIED
        sub = command_int(c.p[2]) if main == PX4_MAIN["AUTO"] else 0
        name = MODE_NAMES.get((main, sub or 0))
        if name is None:
            return self._reject(f"Switching to mode {main}.{sub} is not available")
        return self._request_mode(name)

    def _mode_unavailable(self, name: str) -> str | None:
        """Why `name` cannot run now, after PX4's mode requirements
        (src/modules/commander/ModeUtil/mode_requirements.cpp): a position estimate for the
        AUTO modes (global position: the estimate about the EKF origin), home for RTL, a valid
        mission for AUTO.MISSION, the offboard signal for OFFBOARD. None when it can."""
        if name in ("MANUAL", "ALTCTL", "STABILIZED", "ACRO"):
            return "no manual control"
        if name not in ("POSCTL", "OFFBOARD") and not name.startswith("AUTO"):
            return "not supported by this vehicle"
        if name != "POSCTL" and not self._estimate_valid():
            return "no position estimate"
        if name == "AUTO.RTL" and self.home is None:
            return "no home position"
        if name == "AUTO.MISSION" and not any(it.command not in SKIPPED_COMMANDS for it in self.mission.items):
            return "no mission"
        if name == "OFFBOARD" and not self.offboard_signal():
            return "no offboard signal"
        return None

    def _request_mode(self, name: str) -> int:
        """A mode change asked for by the ground (PX4 Commander: the mode's requirements checked)."""
        why = self._mode_unavailable(name)
        if why is not None:
            return self._reject(f"Switching to {name} is currently not available: {why}")
        self._set_user_mode(name)
        return mav.MAV_RESULT_ACCEPTED

    def _set_user_mode(self, name: str) -> None:
        if self._override is not None:
            self.statustext(mav.MAV_SEVERITY_INFO, "Failsafe: user took over")
        self._override = None
        self._failsafes = {k: f for k, f in self._failsafes.items() if k.startswith("battery")}
        for f in self._failsafes.values():
            f.acted = True  # a takeover after a battery failsafe keeps it from acting again
        self._enter(name)
        self.user_mode = name

    def _cmd_takeoff(self, c: _Cmd) -> int:
        if self.armed and not self.on_ground:
            return self._reject("Takeoff denied: already flying")
        why = self._mode_unavailable("AUTO.TAKEOFF")
        if why is not None:
            return self._reject(f"Takeoff denied: {why}")
        # param7 is the altitude AMSL (MAV_CMD_NAV_TAKEOFF); NaN or not above home: MIS_TAKEOFF_ALT
        home_amsl = self.cfg.origin_alt_m + float(self.home[2])
        alt = c.p[6] - home_amsl if math.isfinite(c.p[6]) else math.nan
        self._takeoff_alt = float(self.home[2]) + (alt if 0.0 < alt < 1000.0 else self.cfg.mis_takeoff_alt)
        self._set_user_mode("AUTO.TAKEOFF")
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_mission_start(self, c: _Cmd) -> int:
        first = command_int(c.p[0])
        if first is not None and not self.mission.set_current(first):
            return mav.MAV_RESULT_DENIED
        return self._request_mode("AUTO.MISSION")

    def _cmd_set_mission_current(self, c: _Cmd) -> int:
        seq = command_int(c.p[0])
        return mav.MAV_RESULT_ACCEPTED if seq is not None and self.mission.set_current(seq) else mav.MAV_RESULT_DENIED

    def _cmd_request_message(self, c: _Cmd) -> int:
        msg_id = command_int(c.p[0])
        sender = self._senders().get(msg_id)
        if sender is None:
            return mav.MAV_RESULT_DENIED  # a message this vehicle does not send
        sender()
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_set_message_interval(self, c: _Cmd) -> int:
        """param1 message id, param2 interval [us]: -1 stops it, 0 restores the default."""
        msg_id, interval = command_int(c.p[0]), command_int(c.p[1])
        if msg_id not in _STREAMS or interval is None or interval < -1:
            return mav.MAV_RESULT_DENIED
        if interval == 0:
            self._intervals.pop(msg_id, None)
        else:
            self._intervals[msg_id] = None if interval == -1 else max(interval * 1e-6, 1.0 / _MAX_RATE_HZ)
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, c: _Cmd) -> int:
        msg_id = command_int(c.p[0])
        if msg_id not in _STREAMS:
            return mav.MAV_RESULT_DENIED
        period = self._period(msg_id)
        self.end.mav.message_interval_send(msg_id, -1 if period is None else int(round(period * 1e6)))
        return mav.MAV_RESULT_ACCEPTED

    # --- mode logic ------------------------------------------------------------------------

    def _enter(self, name: str) -> None:
        self._hold = self.p.copy()
        self._hold_yaw = self.yaw
        if name == "AUTO.RTL" and self.home is not None:
            # PX4 RTL (src/modules/navigator/rtl_direct.cpp): climb to RTL_RETURN_ALT above home
            # unless higher already, fly home at that altitude, land
            self._rtl_alt = max(float(self.p[2]), float(self.home[2]) + self.cfg.rtl_return_alt)
            self._rtl_phase = "climb" if self.p[2] < self._rtl_alt - 0.05 else "return"
            self._cruise = self.cfg.mpc_xy_cruise
        if name == "AUTO.TAKEOFF":
            self._hold[2] = self._takeoff_alt
        if name == "AUTO.MISSION":
            self._mis_takeoff = self.on_ground
            self._mis_hold_until = None
            self._mis_done = False
            self._cruise = self.cfg.mpc_xy_cruise

    def _set_home(self) -> None:
        self.home = self.p.copy()
        self._send_home_position()

    def _disarm(self, why: str) -> None:
        if self.armed:
            self.statustext(mav.MAV_SEVERITY_INFO, f"Disarmed by {why}")
        self.armed = False
        if self._override is not None:
            self.user_mode = self._override  # PX4 stays in the failsafe's mode after landing
        self._override = None
        self._failsafes.clear()

    def _failsafe_checks(self) -> None:
        t = self.now_s
        airborne = self.armed and not self.on_ground
        cfg = self.cfg
        if self.armed and self.user_mode == "OFFBOARD" and not self._offboard_alive():
            self._trigger("offboard_loss", cfg.com_obl_rc_act)
        if airborne and self._gcs_seen and t - (self._gcs_last or t) > cfg.com_dl_loss_t_s \
                and cfg.nav_dll_act != "disabled":
            self._trigger("datalink_loss", cfg.nav_dll_act)
        if self.armed and self.battery_frac < cfg.bat_crit_thr and "battery_critical" not in self._bat_warned:
            self._bat_warned.add("battery_critical")
            self._trigger("battery_critical", "land", delay=False)
        elif self.armed and self.battery_frac < cfg.bat_low_thr and "battery_low" not in self._bat_warned:
            self._bat_warned.add("battery_low")
            self._trigger("battery_low", cfg.com_low_bat_act)
        for key, f in list(self._failsafes.items()):
            cleared = ((key == "offboard_loss" and self._offboard_alive())
                       or (key == "datalink_loss" and t - (self._gcs_last or t) <= cfg.com_dl_loss_t_s))
            if cleared and not f.acted:
                del self._failsafes[key]
                self.statustext(mav.MAV_SEVERITY_INFO, f"Failsafe cleared: {key}")
                if not self._failsafes:
                    self._override = None
                    self._enter(self.user_mode)
            elif not f.acted and t - f.since >= cfg.com_fail_act_t_s:
                f.acted = True
                if f.action in _ACTION_MODE and airborne:
                    self.statustext(mav.MAV_SEVERITY_CRITICAL, f"Failsafe {key}: {f.action}")
                    self._override_mode(_ACTION_MODE[f.action])

    def _trigger(self, key: str, action: str, *, delay: bool = True) -> None:
        if key in self._failsafes:
            return
        self._failsafes[key] = _Failsafe(key, self.now_s, action)
        if action == "warning":
            self.statustext(mav.MAV_SEVERITY_WARNING, f"Failsafe {key}: warning")
            self._failsafes[key].acted = True
            return
        if not delay:
            self._failsafes[key].acted = True
            self.statustext(mav.MAV_SEVERITY_EMERGENCY, f"Failsafe {key}: {action}")
            self._override_mode(_ACTION_MODE[action])
            return
        self.statustext(mav.MAV_SEVERITY_CRITICAL, f"Failsafe {key}: holding {self.cfg.com_fail_act_t_s:g} s, then {action}")
        if self._override not in ("AUTO.LAND", "AUTO.RTL"):
            self._override_mode("AUTO.LOITER")

    def _override_mode(self, name: str) -> None:
        if self._override == "AUTO.LAND" and name != "AUTO.LAND":
            return  # nothing outranks a landing
        if self._mode_unavailable(name) is not None:
            name = "AUTO.LAND"  # PX4's failsafe falls back to Land when Hold or Return cannot run
        self._override = name
        self._enter(name)

    # --- dynamics ------------------------------------------------------------------------

    def _targets(self) -> tuple[np.ndarray, np.ndarray, float | None, float | None]:
        """Position target (NaN = free axis), velocity feed-forward, yaw target, yaw rate (ENU)."""
        mode = self.mode
        zero = np.zeros(3)
        if mode == "OFFBOARD":
            pos, vel = self._sp_pos.copy(), self._sp_vel.copy()
            free = np.isnan(pos) & np.isnan(vel)
            pos[free] = self.p[free]  # an axis with neither is held where it is
            vel[np.isnan(vel)] = 0.0
            return pos, vel, self._sp_yaw, self._sp_yaw_rate
        if mode == "AUTO.LAND":
            pos = np.array([self._hold[0], self._hold[1], np.nan])
            return pos, np.array([0.0, 0.0, -self.cfg.mpc_land_speed]), self._hold_yaw, None
        if mode == "AUTO.RTL":
            if self._rtl_phase == "climb":
                target = np.array([self._hold[0], self._hold[1], self._rtl_alt])
                if abs(self.p[2] - self._rtl_alt) < 0.05:
                    self._rtl_phase = "return"
                return target, zero, self._hold_yaw, None
            if self._rtl_phase == "return":
                target = np.array([self.home[0], self.home[1], self._rtl_alt])
                if np.linalg.norm(target[:2] - self.p[:2]) < 0.05:
                    self._rtl_phase = "land"
                    self._hold = target
                return target, zero, self._hold_yaw, None
            return np.array([self.home[0], self.home[1], np.nan]), np.array([0.0, 0.0, -self.cfg.mpc_land_speed]), self._hold_yaw, None
        if mode == "AUTO.MISSION":
            return self._mission_target()
        if mode == "AUTO.TAKEOFF":
            if abs(self.p[2] - self._takeoff_alt) < 0.05 and self.armed:
                self.user_mode = "AUTO.LOITER"  # PX4 loiters once the take-off height is reached
            return self._hold.copy(), zero, self._hold_yaw, None
        return self._hold.copy(), zero, self._hold_yaw, None

    def _mission_target(self):
        """AUTO.MISSION (PX4 src/modules/navigator/mission.cpp, simplified): a mission started on
        the ground climbs first; each navigation item is flown to at MPC_XY_CRUISE (or the speed a
        DO_CHANGE_SPEED set), reached within its acceptance radius (NAV_ACC_RAD when it gives
        none), held for its hold time, then MISSION_ITEM_REACHED and the next; DO_ items are
        done at once (DO_CHANGE_SPEED applied, the rest skipped) and reported reached too; after the
        last item the vehicle holds there."""
        zero = np.zeros(3)
        items, ms = self.mission.items, self.mission
        while not self._mis_done and ms.current < len(items) and items[ms.current].command in SKIPPED_COMMANDS:
            it = items[ms.current]
            if it.command == mav.MAV_CMD_DO_CHANGE_SPEED and math.isfinite(it.params[1]) and it.params[1] > 0:
                self._cruise = min(float(it.params[1]), self.cfg.mpc_xy_vel_max)
            self._mission_reached()  # PX4 reports a DO_ item reached once done, at once
        if self._mis_done or ms.current >= len(items):
            return self._hold.copy(), zero, self._hold_yaw, None
        it = items[ms.current]
        target = np.array(item_target(it, self.proj, origin_alt_m=self.cfg.origin_alt_m, home_enu=self.home,
                                      here_enu=self._hold))
        if math.isfinite(it.params[3]) and it.command in (mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_CMD_NAV_TAKEOFF):
            self._hold_yaw = yaw_ned_to_enu(math.radians(it.params[3]))  # param4: yaw [deg, NED]
        if self._mis_takeoff or it.command == mav.MAV_CMD_NAV_TAKEOFF:
            climb_to = target[2] if target[2] > self.home[2] + 0.3 else self.home[2] + self.cfg.mis_takeoff_alt
            if abs(self.p[2] - climb_to) < 0.05 and self.armed:
                self._mis_takeoff = False
                self._hold = self.p.copy()
                if it.command == mav.MAV_CMD_NAV_TAKEOFF:
                    self._mission_reached()
            return np.array([self._hold[0], self._hold[1], climb_to]), zero, self._hold_yaw, None
        if it.command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            # the mission hands over to RTL and counts as complete from here (MISSION_CURRENT's
            # mission_state, which MAVSDK's is_mission_finished reads before anything else)
            self._mission_reached()
            self._mis_done = True
            self._set_user_mode("AUTO.RTL")
            self.send_mission_current()
            return self._hold.copy(), zero, self._hold_yaw, None
        if it.command == mav.MAV_CMD_NAV_LAND:
            if self.on_ground and self.p[2] <= 1e-3 and self._landed_at is not None:
                self._mission_reached()
                return self._hold.copy(), zero, self._hold_yaw, None
            if np.linalg.norm(target[:2] - self.p[:2]) > self.cfg.nav_acc_rad:
                return np.array([target[0], target[1], self.p[2]]), zero, self._hold_yaw, None
            return np.array([target[0], target[1], np.nan]), np.array([0.0, 0.0, -self.cfg.mpc_land_speed]), \
                self._hold_yaw, None
        radius = it.params[1] if it.command == mav.MAV_CMD_NAV_WAYPOINT and it.params[1] > 0 else self.cfg.nav_acc_rad
        if self._mis_hold_until is None and np.linalg.norm(target - self.p) < radius:
            hold = it.params[0] if it.command in (mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_CMD_NAV_LOITER_TIME) else 0.0
            self._mis_hold_until = self.now_s + (hold if math.isfinite(hold) and hold > 0 else 0.0)
            if it.command == mav.MAV_CMD_NAV_LOITER_UNLIM:
                self._mis_hold_until = math.inf
        if self._mis_hold_until is not None and self.now_s >= self._mis_hold_until:
            self._mis_hold_until = None
            self._hold = target.copy()
            self._mission_reached()
        return target, zero, self._hold_yaw, None

    def _mission_reached(self) -> None:
        self.end.mav.mission_item_reached_send(self.mission.current)
        self._mission_advance()

    def _mission_advance(self) -> None:
        if self.mission.current + 1 >= len(self.mission.items):
            self._mis_done = True
            self._hold = self.p.copy()
        else:
            self.mission.current += 1
        self.send_mission_current()

    def _control(self, dt: float) -> None:
        # scalar arithmetic: this runs every substep and numpy is slow on 3-vectors
        cfg = self.cfg
        if not self.armed:
            self.v[:] = 0.0
            self._acc_f[:] = 0.0
            self._attitude(dt, 0.0, 0.0, 0.0)
            return
        pos, vff, yaw_sp, yaw_rate_sp = self._targets()
        px, py, pz = self.p.tolist()
        vx0, vy0, vz0 = self.v.tolist()
        tx, ty, tz = pos.tolist()
        fx, fy, fz = vff.tolist()
        kxy, kz = cfg.mpc_xy_p, cfg.mpc_z_p
        dx = (fx if tx != tx else fx + kxy * (tx - px))  # NaN target: feed-forward only
        dy = (fy if ty != ty else fy + kxy * (ty - py))
        dz = (fz if tz != tz else fz + kz * (tz - pz))
        vxy = math.hypot(dx, dy)
        vmax = self._cruise if self.mode in ("AUTO.MISSION", "AUTO.RTL") else cfg.mpc_xy_vel_max
        if vxy > vmax:
            dx, dy = dx * vmax / vxy, dy * vmax / vxy
        vz_des = min(max(dz, -cfg.mpc_z_vel_max_dn), cfg.mpc_z_vel_max_up)
        ax, ay, az = dx - vx0, dy - vy0, vz_des - vz0
        axy = math.hypot(ax, ay)
        lim = cfg.mpc_acc_hor * dt
        if axy > lim:
            ax, ay = ax * lim / axy, ay * lim / axy
        limz = cfg.mpc_acc_vert * dt
        az = min(max(az, -limz), limz)
        vx, vy, vz = vx0 + ax, vy0 + ay, vz0 + az
        if self.on_ground and vz <= 0.0:
            vx = vy = vz = 0.0  # sitting on the floor: no sliding
        px += 0.5 * (vx0 + vx) * dt
        py += 0.5 * (vy0 + vy) * dt
        pz += 0.5 * (vz0 + vz) * dt
        if pz <= 0.0:
            pz, vz = 0.0, max(vz, 0.0)
        touching = pz <= 1e-3 and vz <= 1e-3
        if touching and not self.on_ground:
            self._landed_at = self.now_s
            vx = vy = vz = 0.0
            pz = 0.0
        self.on_ground = touching
        self.p = np.array([px, py, pz])
        self.v = np.array([vx, vy, vz])
        # yaw
        max_rate = math.radians(cfg.mpc_yawrauto_max_dps)
        if self.on_ground:
            self.yaw_rate = 0.0
        elif yaw_sp is not None:
            e = (yaw_sp - self.yaw + math.pi) % (2 * math.pi) - math.pi
            self.yaw_rate = min(max(2.0 * e, -max_rate), max_rate)
        elif yaw_rate_sp is not None:
            self.yaw_rate = min(max(yaw_rate_sp, -max_rate), max_rate)
        else:
            self.yaw_rate = 0.0
        self.yaw = (self.yaw + self.yaw_rate * dt + math.pi) % (2 * math.pi) - math.pi
        self._attitude(dt, (vx - vx0) / dt, (vy - vy0) / dt, (vz - vz0) / dt)
        # PX4 auto-disarm: after landing, or when armed on the floor and never taking off
        if self.on_ground:
            since = self._landed_at if self._landed_at is not None else self._armed_at
            limit = cfg.com_disarm_land_s if self._landed_at is not None else cfg.com_disarm_prflt_s
            if vz_des <= 0.05 and self.now_s - since >= limit:
                self._disarm("auto disarm")
        else:
            self._landed_at = None

    def _attitude(self, dt: float, ax: float, ay: float, az: float) -> None:
        """Body z along the (lagged) thrust = acceleration + gravity; body x at the heading."""
        k = min(1.0, dt / self.cfg.tilt_tau_s)
        f = self._acc_f
        f += k * (np.array([ax, ay, az]) - f)
        zx, zy, zz = f[0], f[1], f[2] + G
        n = math.sqrt(zx * zx + zy * zy + zz * zz)
        zx, zy, zz = zx / n, zy / n, zz / n
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        yx, yy, yz = -zz * s, zz * c, zx * s - zy * c  # z_b x (cos yaw, sin yaw, 0)
        n = math.sqrt(yx * yx + yy * yy + yz * yz)
        yx, yy, yz = yx / n, yy / n, yz / n
        xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx
        self.R = np.array([[xx, yx, zx], [xy, yy, zy], [xz, yz, zz]])

    def _battery(self, dt: float) -> None:
        if self.armed:
            self.battery_frac = max(0.0, self.battery_frac - self.cfg.bat_hover_current_a * dt / 3600.0
                                    / (self.cfg.bat_capacity_mah / 1000.0))
            self._flew = self._flew or not self.on_ground
            self._swap_idle_s = 0.0
        elif self._flew and self.cfg.battery_swap_s > 0:
            # someone swaps the pack while the vehicle stands disarmed after a flight (hot swap, no reboot)
            self._swap_idle_s += dt
            if self._swap_idle_s >= self.cfg.battery_swap_s:
                log.info("px4: battery swapped at %.0f %% for a full pack", self.battery_pct)
                self.battery_frac = self._pack_frac = 1.0
                self._flew = False
                self._bat_warned.clear()  # the new pack's failsafes are armed again

    # --- outgoing ------------------------------------------------------------------------

    def _period(self, msg_id: int) -> float | None:
        if msg_id in self._intervals:
            return self._intervals[msg_id]
        default = _STREAMS[msg_id]
        return 1.0 / self.cfg.telemetry_rate_hz if default is None else default

    def _due(self, msg_id: int) -> bool:
        period = self._period(msg_id)
        if period is None:
            return False
        t = self.now_s
        nxt = self._next.get(msg_id)
        if nxt is None or t >= nxt - 1e-9:
            self._next[msg_id] = (nxt if nxt is not None and t - nxt < period else t) + period
            return True
        return False

    def statustext(self, severity: int, text: str) -> None:
        log.info("px4: %s", text)
        self.statustexts.append((self.now_s, text))
        self.end.mav.statustext_send(severity, text[:50].encode())

    def _estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """Delayed, noisy pose: the truth `est_lag_s` ago (nearest sample) plus white noise and the run's bias."""
        t_want = self.time_boot_s - self.cfg.est_lag_s
        sample = self._truth[-1]
        for s in reversed(self._truth):
            sample = s
            if s[0] <= t_want:
                break
        if not self._noise:
            # drawn in batches: one scipy call for many messages
            n = 512
            pos = self.rng.normal(0.0, self.cfg.est_pos_noise_m, (n, 3))
            rot = Rotation.from_rotvec(self.rng.normal(0.0, math.radians(self.cfg.est_att_noise_deg), (n, 3)))
            self._noise = list(zip(pos, rot.as_matrix()))[::-1]
        dp, dR = self._noise.pop()
        return sample[1] + dp + self.bias.position_m, sample[2] @ self.bias.R_body @ dR

    def _base_mode(self) -> int:
        flags = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        mode = self.mode
        if self.armed:
            flags |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if mode in ("MANUAL", "ALTCTL", "POSCTL", "STABILIZED", "ACRO"):
            flags |= mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if mode != "MANUAL" and mode != "ACRO":
            flags |= mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if mode == "OFFBOARD" or mode.startswith("AUTO") or mode == "POSCTL":
            flags |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        if mode.startswith("AUTO"):
            flags |= mav.MAV_MODE_FLAG_AUTO_ENABLED
        return flags

    def landed_state(self) -> int:
        if not self.armed or self.on_ground:
            return mav.MAV_LANDED_STATE_ON_GROUND
        if self.mode == "AUTO.LAND" or (self.mode == "AUTO.RTL" and self._rtl_phase == "land"):
            return mav.MAV_LANDED_STATE_LANDING
        if self.mode == "AUTO.TAKEOFF" or (self.p[2] < 0.1 and self.v[2] > 0):
            return mav.MAV_LANDED_STATE_TAKEOFF
        return mav.MAV_LANDED_STATE_IN_AIR

    def _charge_state(self) -> int:
        if self.battery_frac < self.cfg.bat_crit_thr:
            return mav.MAV_BATTERY_CHARGE_STATE_CRITICAL
        if self.battery_frac < self.cfg.bat_low_thr:
            return mav.MAV_BATTERY_CHARGE_STATE_LOW
        return mav.MAV_BATTERY_CHARGE_STATE_OK

    def _senders(self) -> dict:
        """Message id -> a function that sends that message now (streams and MAV_CMD_REQUEST_MESSAGE)."""
        return {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self._send_heartbeat,
            mav.MAVLINK_MSG_ID_SYS_STATUS: self._send_sys_status,
            mav.MAVLINK_MSG_ID_ATTITUDE: lambda: self._send_pose(attitude=True, local=False, glob=False),
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: lambda: self._send_pose(attitude=False, local=True, glob=False),
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: lambda: self._send_pose(attitude=False, local=False, glob=True),
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._send_ext_state,
            mav.MAVLINK_MSG_ID_BATTERY_STATUS: self._send_battery,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self._send_home_position,
            mav.MAVLINK_MSG_ID_MISSION_CURRENT: self.send_mission_current,
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._send_autopilot_version,
            mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._send_origin,
        }

    def _telemetry(self) -> None:
        pose = {k: self._due(i) for k, i in (("attitude", mav.MAVLINK_MSG_ID_ATTITUDE),
                                             ("local", mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
                                             ("glob", mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT))}
        if self._due(mav.MAVLINK_MSG_ID_HEARTBEAT):
            self._send_heartbeat()
        if any(pose.values()):
            self._send_pose(**pose)  # one estimate for the messages due together
        for msg_id, send in ((mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, self._send_ext_state),
                             (mav.MAVLINK_MSG_ID_SYS_STATUS, self._send_sys_status),
                             (mav.MAVLINK_MSG_ID_BATTERY_STATUS, self._send_battery),
                             (mav.MAVLINK_MSG_ID_HOME_POSITION, self._send_home_position),
                             (mav.MAVLINK_MSG_ID_MISSION_CURRENT, self.send_mission_current)):
            if self._due(msg_id):
                send()

    def _time_boot_ms(self) -> int:
        return int(round(self.time_boot_s * 1000.0)) & 0xFFFFFFFF

    def _send_heartbeat(self) -> None:
        status = (mav.MAV_STATE_CRITICAL if self._override else
                  mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY)
        main, sub = px4_custom_mode(self.mode)
        self.end.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, self._base_mode(),
                                    (sub << 24) | (main << 16), status, 3)

    def _send_pose(self, *, attitude: bool, local: bool, glob: bool) -> None:
        if not self._estimate_valid():
            return  # EKF2 publishes no position before it has one
        m, t_ms = self.end.mav, self._time_boot_ms()
        p, R = self._estimate()
        self.estimate_log.insert(self.time_boot_s, transform(R, p))
        x, y, z = enu_to_ned(p)
        vx, vy, vz = enu_to_ned(self.v)
        roll, pitch, yaw = attitude_enu_to_ned(R)
        if local:
            m.local_position_ned_send(t_ms, x, y, z, vx, vy, vz)
        if attitude:
            m.attitude_send(t_ms, roll, pitch, yaw, 0.0, 0.0, -self.yaw_rate)
        if glob:
            lat, lon = self.proj.reproject(x, y)
            home_z = float(self.home[2]) if self.home is not None else 0.0
            m.global_position_int_send(t_ms, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                       int(round((self.cfg.origin_alt_m + p[2]) * 1000)),
                                       int(round((p[2] - home_z) * 1000)), int(round(vx * 100)),
                                       int(round(vy * 100)), int(round(vz * 100)),
                                       int(round(math.degrees(yaw) % 360.0 * 100)) % 36000)

    def _send_ext_state(self) -> None:
        self.end.mav.extended_sys_state_send(mav.MAV_VTOL_STATE_UNDEFINED, self.landed_state())

    def _volts_amps(self) -> tuple[float, float]:
        volts = self.cfg.bat_n_cells * (3.5 + 0.7 * self.battery_frac)
        return volts, self.cfg.bat_hover_current_a if self.armed else 0.3

    def _send_sys_status(self) -> None:
        """Sensors present/enabled/healthy, and PX4's pre-arm bit: MAV_SYS_STATUS_PREARM_CHECK is
        healthy when the pre-arm checks pass (src/modules/mavlink/streams/SYS_STATUS.hpp); MAVSDK's
        `health.is_armable` reads it."""
        volts, current = self._volts_amps()
        sensors = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION | mav.MAV_SYS_STATUS_SENSOR_BATTERY
                   | mav.MAV_SYS_STATUS_PREARM_CHECK)
        health = sensors
        if not self._estimate_valid():
            health &= ~mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        if self.prearm_failure() is not None:
            health &= ~mav.MAV_SYS_STATUS_PREARM_CHECK
        self.end.mav.sys_status_send(sensors, sensors, health, 200, int(volts * 1000), int(current * 100),
                                     int(round(self.battery_pct)), 0, 0, 0, 0, 0, 0)

    def _send_battery(self) -> None:
        volts, current = self._volts_amps()
        cells = [int(volts / self.cfg.bat_n_cells * 1000)] * self.cfg.bat_n_cells
        cells += [65535] * (10 - len(cells))
        used = (self._pack_frac - self.battery_frac) * self.cfg.bat_capacity_mah
        self.end.mav.battery_status_send(0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 2500, cells,
                                         int(current * 100), int(used), -1, int(round(self.battery_pct)), 0,
                                         self._charge_state())

    def _send_home_position(self) -> None:
        if self.home is None:
            return
        x, y, z = enu_to_ned(self.home)
        lat, lon = self.proj.reproject(x, y)
        self.end.mav.home_position_send(int(round(lat * 1e7)), int(round(lon * 1e7)),
                                        int(round((self.cfg.origin_alt_m + self.home[2]) * 1000)),
                                        x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.time_boot_s * 1e6))

    def _send_origin(self) -> None:
        self.end.mav.gps_global_origin_send(int(round(self.cfg.origin_lat_deg * 1e7)),
                                            int(round(self.cfg.origin_lon_deg * 1e7)),
                                            int(round(self.cfg.origin_alt_m * 1000)), int(self.time_boot_s * 1e6))

    def send_mission_current(self) -> None:
        items = self.mission.items
        state = (mav.MISSION_STATE_NO_MISSION if not items else mav.MISSION_STATE_COMPLETE if self._mis_done
                 else mav.MISSION_STATE_ACTIVE if self.mode == "AUTO.MISSION" else mav.MISSION_STATE_NOT_STARTED)
        self.end.mav.mission_current_send(min(self.mission.current, max(0, len(items) - 1)), len(items), state,
                                          int(self.mode == "AUTO.MISSION"))

    def _send_autopilot_version(self) -> None:
        caps = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
        self.end.mav.autopilot_version_send(caps, 0x010E0000, 0, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, 0)
