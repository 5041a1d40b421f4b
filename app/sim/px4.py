"""A simulated PX4 multicopter that speaks MAVLink 2 (every byte encoded by pymavlink).

What a ground station sees is what PX4 does (v1.14 semantics, simplified):
- HEARTBEAT 1 Hz (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base_mode flags, PX4 custom_mode
  = main_mode << 16 | sub_mode << 24); LOCAL_POSITION_NED and ATTITUDE at
  `telemetry_rate_hz` (stamped time_boot_ms, the vehicle clock); EXTENDED_SYS_STATE 5 Hz
  (landed state); SYS_STATUS 2 Hz; BATTERY_STATUS 1 Hz (with charge_state); STATUSTEXT on
  failsafes and rejections.
- COMMAND_LONG ARM_DISARM, DO_SET_MODE, NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH answered by
  COMMAND_ACK: TEMPORARILY_REJECTED where PX4's state machine denies a transition (OFFBOARD
  without a setpoint stream above 2 Hz for over 1 s, arming without a position estimate or on
  a critical battery, disarming in the air), DENIED for invalid parameters, UNSUPPORTED for
  other commands.
- SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) with its type_mask: position, velocity
  (feed-forward when both), yaw, yaw rate. Other frames are ignored.
- The parameter protocol (PARAM_REQUEST_LIST / _READ / PARAM_SET) over the PX4 names in
  :data:`PX4_PARAMS`, checked like config.toml; MAV_CMD_REQUEST_MESSAGE for AUTOPILOT_VERSION.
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
*estimate*: the truth `est_lag_s` ago plus white noise, stamped with the current time.
"""

from __future__ import annotations

import logging
import math
import struct
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from app.mavlink.transport import Endpoint, mavlink2 as mav
from app.mavlink.px4 import (PX4_MAIN, PX4_SUB_AUTO, attitude_enu_to_ned, enu_to_ned, ned_to_enu, px4_custom_mode,
                             yaw_ned_to_enu)
from pipeline.frames import PoseBuffer, transform
from pipeline.params import ParamError, updated

log = logging.getLogger(__name__)

G = 9.81
_SIGNAL_GAP_S = 0.5  # a setpoint stream slower than 2 Hz does not count (PX4 offboard rule)
_SIGNAL_WARMUP_S = 1.0  # PX4 enables offboard only after the signal has lasted this long
_SUBSTEP_S = 0.01

MODE_NAMES = {
    (PX4_MAIN["MANUAL"], 0): "MANUAL", (PX4_MAIN["ALTCTL"], 0): "ALTCTL",
    (PX4_MAIN["POSCTL"], 0): "POSCTL", (PX4_MAIN["OFFBOARD"], 0): "OFFBOARD",
    (PX4_MAIN["STABILIZED"], 0): "STABILIZED", (PX4_MAIN["ACRO"], 0): "ACRO",
    **{(PX4_MAIN["AUTO"], v): f"AUTO.{k}" for k, v in PX4_SUB_AUTO.items()},
}
_ACTION_MODE = {"hold": "AUTO.LOITER", "land": "AUTO.LAND", "return": "AUTO.RTL"}

# PX4 parameters served over the MAVLink parameter protocol: name -> (Px4Config field, enum).
# Integer parameters travel byte-wise in PARAM_VALUE.param_value, as PX4 sends them.
PX4_PARAMS: dict[str, tuple[str, dict | None]] = {
    "MAV_SYS_ID": ("sys_id", None),
    "COM_OF_LOSS_T": ("com_of_loss_t_s", None),
    "COM_OBL_RC_ACT": ("com_obl_rc_act", {"return": 3, "land": 4, "hold": 5}),
    "COM_FAIL_ACT_T": ("com_fail_act_t_s", None),
    "COM_DL_LOSS_T": ("com_dl_loss_t_s", None),
    "NAV_DLL_ACT": ("nav_dll_act", {"disabled": 0, "hold": 1, "return": 2, "land": 3}),
    "COM_LOW_BAT_ACT": ("com_low_bat_act", {"warning": 0, "return": 1, "land": 2}),
    "BAT_LOW_THR": ("bat_low_thr", None),
    "BAT_CRIT_THR": ("bat_crit_thr", None),
    "BAT1_CAPACITY": ("bat_capacity_mah", None),
    "BAT1_N_CELLS": ("bat_n_cells", None),
    "MPC_XY_VEL_MAX": ("mpc_xy_vel_max", None),
    "MPC_ACC_HOR": ("mpc_acc_hor", None),
    "MPC_XY_P": ("mpc_xy_p", None),
    "MPC_Z_P": ("mpc_z_p", None),
    "MPC_Z_VEL_MAX_UP": ("mpc_z_vel_max_up", None),
    "MPC_Z_VEL_MAX_DN": ("mpc_z_vel_max_dn", None),
    "MPC_ACC_UP_MAX": ("mpc_acc_vert", None),
    "MPC_LAND_SPEED": ("mpc_land_speed", None),
    "MPC_YAWRAUTO_MAX": ("mpc_yawrauto_max_dps", None),
    "MIS_TAKEOFF_ALT": ("mis_takeoff_alt", None),
    "COM_DISARM_LAND": ("com_disarm_land_s", None),
    "COM_DISARM_PRFLT": ("com_disarm_prflt_s", None),
}
_PARAM_NAMES = list(PX4_PARAMS)


def _param_id(raw) -> str:
    text = raw if isinstance(raw, str) else raw.decode(errors="replace")
    return text.rstrip("\x00")


@dataclass
class _Failsafe:
    reason: str  # offboard_loss | datalink_loss | battery_low | battery_critical
    since: float
    action: str  # hold | land | return | warning
    acted: bool = False


class SimulatedPx4:
    """PX4 multicopter on one MAVLink endpoint; see the module docstring.

    config: app.config.Config (uses `config.px4`); scenario: takes off from `scenario.uav.start`
    on the floor; transport_end: an app.mavlink.transport Endpoint; seed: estimate noise; boot_s: the
    simulation time [s] at which the autopilot booted, so time_boot_ms = (now - boot_s) * 1000
    (the default 0 makes the vehicle clock the simulation clock).
    """

    def __init__(self, config, scenario, transport_end: Endpoint, *, seed: int, boot_s: float = 0.0):
        self.cfg = config.px4
        self.end = transport_end
        self.end.set_source(self.cfg.sys_id, self.cfg.comp_id)
        self.rng = np.random.default_rng(seed)
        sx, sy = scenario.uav.start
        self.p = np.array([float(sx), float(sy), 0.0])  # ENU [m]
        self.v = np.zeros(3)
        self.yaw = 0.0  # ENU [rad]
        self.yaw_rate = 0.0
        self._acc_f = np.zeros(3)
        self.R = np.eye(3)  # R_map_uav (body FLU)
        self.home = self.p.copy()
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
        self._rtl_phase = "return"
        self.battery_frac = self.cfg.bat_initial_pct / 100.0
        self._bat_warned = set()
        # offboard signal
        self._sp_last: float | None = None
        self._sp_stream_since: float | None = None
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
        # what arrived from ground stations, for checking a ground link against PX4's rules
        self.rx_log: deque = deque(maxlen=200_000)  # (t, type, src system, src component, msg)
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
        for msg in self.end.poll(now_s):
            self._handle(msg)
        dt_total = float(now_s) - self.now_s
        n = max(1, math.ceil(dt_total / _SUBSTEP_S - 1e-9)) if dt_total > 0 else 0
        for _ in range(n):
            dt = dt_total / n
            self.now_s += dt
            self._failsafe_checks()
            self._control(dt)
            self._battery(dt)
            self._truth.append((self.time_boot_s, self.p.copy(), self.R.copy()))
        self._telemetry()

    # --- incoming ------------------------------------------------------------------------

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind in ("HEARTBEAT", "COMMAND_LONG", "SET_POSITION_TARGET_LOCAL_NED"):
            self.rx_log.append((self.now_s, kind, msg.get_srcSystem(), msg.get_srcComponent(), msg))
        if kind == "HEARTBEAT":
            if msg.get_srcSystem() != self.cfg.sys_id:
                self._gcs_last = self.now_s
                self._gcs_seen = True
        elif kind == "COMMAND_LONG":
            if msg.target_system in (0, self.cfg.sys_id):
                self._command(msg)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.target_system in (0, self.cfg.sys_id):
                self._setpoint(msg)
        elif kind == "PARAM_REQUEST_LIST":
            if msg.target_system in (0, self.cfg.sys_id):
                for i in range(len(_PARAM_NAMES)):
                    self._param_value(i)
        elif kind == "PARAM_REQUEST_READ":
            if msg.target_system in (0, self.cfg.sys_id):
                name = _param_id(msg.param_id)
                i = msg.param_index if msg.param_index >= 0 else _PARAM_NAMES.index(name) if name in PX4_PARAMS else -1
                if 0 <= i < len(_PARAM_NAMES):
                    self._param_value(i)
        elif kind == "PARAM_SET":
            if msg.target_system in (0, self.cfg.sys_id):
                self._param_set(msg)

    # --- parameter protocol -----------------------------------------------------------------

    def _param_value(self, index: int) -> None:
        name = _PARAM_NAMES[index]
        field, enum = PX4_PARAMS[name]
        value = getattr(self.cfg, field)
        if enum is not None or isinstance(value, int):
            number = enum[value] if enum is not None else value
            wire, kind = struct.unpack("<f", struct.pack("<i", number))[0], mav.MAV_PARAM_TYPE_INT32
        else:
            wire, kind = float(value), mav.MAV_PARAM_TYPE_REAL32
        self.end.mav.param_value_send(name.encode(), wire, kind, len(_PARAM_NAMES), index)

    def _param_set(self, m) -> None:
        name = _param_id(m.param_id)
        if name not in PX4_PARAMS:
            self._statustext(mav.MAV_SEVERITY_ERROR, f"Parameter {name} not found")
            return
        field, enum = PX4_PARAMS[name]
        current = getattr(self.cfg, field)
        if m.param_type == mav.MAV_PARAM_TYPE_REAL32:
            value = float(m.param_value)
        else:
            value = struct.unpack("<i", struct.pack("<f", m.param_value))[0]
        if enum is not None:
            names = {v: k for k, v in enum.items()}
            value = names.get(value, value)
        elif isinstance(current, int):
            value = int(value)
        try:
            self.cfg = updated(self.cfg, {field: value}, prefix="px4.")
        except ParamError as exc:
            self._statustext(mav.MAV_SEVERITY_ERROR, f"{name}: {exc.allowed}")
        self._param_value(_PARAM_NAMES.index(name))  # PX4 answers with the value now in force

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
        if np.all(np.isnan(pos)) and np.all(np.isnan(vel)):
            return
        t = self.now_s
        if self._sp_last is None or t - self._sp_last > _SIGNAL_GAP_S:
            self._sp_stream_since = t
        self._sp_last = t
        self._sp_pos = ned_to_enu(pos)
        self._sp_vel = ned_to_enu(vel)
        self._sp_yaw = None if (mask & 1024 or not math.isfinite(m.yaw)) else yaw_ned_to_enu(m.yaw)
        self._sp_yaw_rate = None if (mask & 2048 or not math.isfinite(m.yaw_rate)) else -m.yaw_rate

    def offboard_signal(self) -> bool:
        """A setpoint stream faster than 2 Hz that has lasted over 1 s (PX4's condition)."""
        return (self._sp_last is not None and self.now_s - self._sp_last <= _SIGNAL_GAP_S
                and self.now_s - self._sp_stream_since > _SIGNAL_WARMUP_S)

    def _offboard_alive(self) -> bool:
        return self._sp_last is not None and self.now_s - self._sp_last <= self.cfg.com_of_loss_t_s

    def _estimate_valid(self) -> bool:
        return self.time_boot_s >= self.cfg.ekf_init_s

    def _command(self, m) -> None:
        c = m.command
        handler = {
            mav.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mav.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mav.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mav.MAV_CMD_NAV_LAND: self._cmd_land,
            mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
        }.get(c)
        if c in (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES) and (
                c == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES or int(m.param1) == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION):
            handler = self._cmd_autopilot_version
        result = mav.MAV_RESULT_UNSUPPORTED if handler is None else handler(m)
        self.commands_received.append((self.now_s, c, result))
        self.end.mav.command_ack_send(c, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())

    def _cmd_autopilot_version(self, m) -> int:
        caps = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
        self.end.mav.autopilot_version_send(caps, 0x010E0000, 0, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, 0)
        return mav.MAV_RESULT_ACCEPTED

    def _reject(self, text: str) -> int:
        self._statustext(mav.MAV_SEVERITY_CRITICAL, text)
        return mav.MAV_RESULT_TEMPORARILY_REJECTED

    def _cmd_arm(self, m) -> int:
        force = int(round(m.param2)) == 21196
        if m.param1 == 1.0:
            if self.armed:
                return mav.MAV_RESULT_ACCEPTED
            if not self._estimate_valid() and not force:
                return self._reject("Arming denied: no local position estimate")
            if self.time_boot_s < self.cfg.preflight_s and not force:
                return self._reject("Arming denied: preflight checks still running")
            if self.battery_frac < self.cfg.bat_crit_thr and not force:
                return self._reject("Arming denied: battery critical")
            if self.mode == "OFFBOARD" and not self._offboard_alive():
                return self._reject("Arming denied: no offboard signal")
            if self.mode in ("MANUAL", "ALTCTL", "STABILIZED", "ACRO"):
                return self._reject("Arming denied: manual control lost")
            self.armed, self._armed_at, self._landed_at = True, self.now_s, None
            self._bat_warned.clear()
            self._statustext(mav.MAV_SEVERITY_INFO, "Armed by external command")
            return mav.MAV_RESULT_ACCEPTED
        if m.param1 == 0.0:
            if self.armed and not self.on_ground and not force:
                return self._reject("Disarming denied: not landed")
            self._disarm("external command")
            return mav.MAV_RESULT_ACCEPTED
        return mav.MAV_RESULT_DENIED

    def _cmd_set_mode(self, m) -> int:
        if not int(m.param1) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mav.MAV_RESULT_DENIED
        name = MODE_NAMES.get((int(m.param2), int(m.param3) if int(m.param2) == PX4_MAIN["AUTO"] else 0))
        if name is None:
            return self._reject(f"Switching to mode {int(m.param2)}.{int(m.param3)} is not available")
        return self._request_mode(name)

    def _request_mode(self, name: str) -> int:
        """A mode change asked for by the ground (PX4 main_state_transition)."""
        if name in ("MANUAL", "ALTCTL", "STABILIZED", "ACRO"):
            return self._reject(f"Switching to {name} is currently not available (no manual control)")
        if name == "AUTO.MISSION":
            return self._reject("Switching to Mission is currently not available (no mission)")
        if name not in ("POSCTL", "OFFBOARD", "AUTO.LOITER", "AUTO.TAKEOFF", "AUTO.LAND", "AUTO.RTL"):
            return self._reject(f"Switching to {name} is not supported by this vehicle")
        if name != "POSCTL" and not self._estimate_valid():
            return self._reject(f"Switching to {name} is currently not available (no position)")
        if name == "OFFBOARD" and not self.offboard_signal():
            return self._reject("Switching to Offboard is currently not available")
        self._set_user_mode(name)
        return mav.MAV_RESULT_ACCEPTED

    def _set_user_mode(self, name: str) -> None:
        if self._override is not None:
            self._statustext(mav.MAV_SEVERITY_INFO, "Failsafe: user took over")
        self._override = None
        self._failsafes = {k: f for k, f in self._failsafes.items() if k.startswith("battery")}
        for f in self._failsafes.values():
            f.acted = True  # a takeover after a battery failsafe keeps it from acting again
        self._enter(name)
        self.user_mode = name

    def _cmd_takeoff(self, m) -> int:
        if not self._estimate_valid():
            return self._reject("Takeoff denied: no position estimate")
        if self.armed and not self.on_ground:
            return self._reject("Takeoff denied: already flying")
        # our local frame has no AMSL reference: param7 is the height above the take-off point
        self._takeoff_alt = float(m.param7) if math.isfinite(m.param7) and m.param7 > 0 else self.cfg.mis_takeoff_alt
        self._set_user_mode("AUTO.TAKEOFF")
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_land(self, m) -> int:
        if not self._estimate_valid():
            return self._reject("Land denied: no position estimate")
        self._set_user_mode("AUTO.LAND")
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, m) -> int:
        if not self._estimate_valid():
            return self._reject("Return denied: no position estimate")
        self._set_user_mode("AUTO.RTL")
        return mav.MAV_RESULT_ACCEPTED

    # --- mode logic ------------------------------------------------------------------------

    def _enter(self, name: str) -> None:
        self._hold = self.p.copy()
        self._hold_yaw = self.yaw
        if name == "AUTO.RTL":
            self._rtl_phase = "return"
        if name == "AUTO.TAKEOFF":
            self._hold[2] = self._takeoff_alt

    def _disarm(self, why: str) -> None:
        if self.armed:
            self._statustext(mav.MAV_SEVERITY_INFO, f"Disarmed by {why}")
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
                self._statustext(mav.MAV_SEVERITY_INFO, f"Failsafe cleared: {key}")
                if not self._failsafes:
                    self._override = None
                    self._enter(self.user_mode)
            elif not f.acted and t - f.since >= cfg.com_fail_act_t_s:
                f.acted = True
                if f.action in _ACTION_MODE and airborne:
                    self._statustext(mav.MAV_SEVERITY_CRITICAL, f"Failsafe {key}: {f.action}")
                    self._override_mode(_ACTION_MODE[f.action])

    def _trigger(self, key: str, action: str, *, delay: bool = True) -> None:
        if key in self._failsafes:
            return
        self._failsafes[key] = _Failsafe(key, self.now_s, action)
        if action == "warning":
            self._statustext(mav.MAV_SEVERITY_WARNING, f"Failsafe {key}: warning")
            self._failsafes[key].acted = True
            return
        if not delay:
            self._failsafes[key].acted = True
            self._statustext(mav.MAV_SEVERITY_EMERGENCY, f"Failsafe {key}: {action}")
            self._override_mode(_ACTION_MODE[action])
            return
        self._statustext(mav.MAV_SEVERITY_CRITICAL, f"Failsafe {key}: holding {self.cfg.com_fail_act_t_s:g} s, then {action}")
        if self._override not in ("AUTO.LAND", "AUTO.RTL"):
            self._override_mode("AUTO.LOITER")

    def _override_mode(self, name: str) -> None:
        if self._override == "AUTO.LAND" and name != "AUTO.LAND":
            return  # nothing outranks a landing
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
            if self._rtl_phase == "return":
                z = max(self._hold[2], 0.5)
                target = np.array([self.home[0], self.home[1], z])
                if np.linalg.norm(target[:2] - self.p[:2]) < 0.05:
                    self._rtl_phase = "land"
                    self._hold = target
                return target, zero, self._hold_yaw, None
            return np.array([self.home[0], self.home[1], np.nan]), np.array([0.0, 0.0, -self.cfg.mpc_land_speed]), self._hold_yaw, None
        if mode == "AUTO.TAKEOFF":
            if abs(self.p[2] - self._takeoff_alt) < 0.05 and self.armed:
                self.user_mode = "AUTO.LOITER"  # PX4 loiters once the take-off height is reached
            return self._hold.copy(), zero, self._hold_yaw, None
        return self._hold.copy(), zero, self._hold_yaw, None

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
        if vxy > cfg.mpc_xy_vel_max:
            dx, dy = dx * cfg.mpc_xy_vel_max / vxy, dy * cfg.mpc_xy_vel_max / vxy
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

    # --- outgoing ------------------------------------------------------------------------

    def _due(self, name: str, period: float) -> bool:
        t = self.now_s
        nxt = self._next.get(name)
        if nxt is None or t >= nxt - 1e-9:
            self._next[name] = (nxt if nxt is not None and t - nxt < period else t) + period
            return True
        return False

    def _statustext(self, severity: int, text: str) -> None:
        log.info("px4: %s", text)
        self.statustexts.append((self.now_s, text))
        self.end.mav.statustext_send(severity, text[:50].encode())

    def _estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """Delayed, noisy pose: the truth `est_lag_s` ago (nearest sample) plus white noise."""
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
        return sample[1] + dp, sample[2] @ dR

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

    def _telemetry(self) -> None:
        m = self.end.mav
        t_ms = int(round(self.time_boot_s * 1000.0))
        if self._due("heartbeat", 1.0):
            status = (mav.MAV_STATE_CRITICAL if self._override else
                      mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY)
            main, sub = px4_custom_mode(self.mode)
            m.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, self._base_mode(),
                             (sub << 24) | (main << 16), status, 3)
        if self._due("pose", 1.0 / self.cfg.telemetry_rate_hz) and self._estimate_valid():
            p, R = self._estimate()
            x, y, z = enu_to_ned(p)
            vx, vy, vz = enu_to_ned(self.v)
            m.local_position_ned_send(t_ms, x, y, z, vx, vy, vz)
            roll, pitch, yaw = attitude_enu_to_ned(R)
            m.attitude_send(t_ms, roll, pitch, yaw, 0.0, 0.0, -self.yaw_rate)
            self.estimate_log.insert(self.time_boot_s, transform(R, p))
        if self._due("ext_state", 0.2):
            m.extended_sys_state_send(mav.MAV_VTOL_STATE_UNDEFINED, self.landed_state())
        volts = self.cfg.bat_n_cells * (3.5 + 0.7 * self.battery_frac)
        current = self.cfg.bat_hover_current_a if self.armed else 0.3
        pct = int(round(self.battery_pct))
        if self._due("sys_status", 0.5):
            sensors = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION | mav.MAV_SYS_STATUS_SENSOR_BATTERY)
            health = sensors if self._estimate_valid() else sensors & ~mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            m.sys_status_send(sensors, sensors, health, 200, int(volts * 1000), int(current * 100), pct,
                              0, 0, 0, 0, 0, 0)
        if self._due("battery", 1.0):
            cells = [int(volts / self.cfg.bat_n_cells * 1000)] * self.cfg.bat_n_cells
            cells += [65535] * (10 - len(cells))
            used = (self.cfg.bat_initial_pct / 100.0 - self.battery_frac) * self.cfg.bat_capacity_mah
            m.battery_status_send(0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 2500, cells,
                                  int(current * 100), int(used), -1, pct, 0, self._charge_state())
