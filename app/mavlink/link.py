"""The ground link to a PX4 multicopter over MAVLink 2 (pymavlink), and the survey flight.

A non-blocking state machine: `link.update(now_s)` reads every message that has arrived, sends
what is due (our HEARTBEAT, the offboard setpoint stream, command retransmissions) and advances
the survey. The headless runner steps the vehicle and the link in one thread with one clock;
:class:`RealtimeRunner` drives them from the wall clock in a thread (UDP, the console).

The survey follows PX4's offboard rules: setpoints (position + velocity feed-forward + yaw,
MAV_FRAME_LOCAL_NED) stream at `setpoint_rate_hz` for `offboard_warmup_s` (> 1 s) before
DO_SET_MODE OFFBOARD, then ARM, a climb to the survey height, each waypoint in turn (reached
when the *estimated* position is within `waypoint_tolerance_m`, never by a timer) along a
setpoint that moves at the lane speed, then NAV_LAND and the auto-disarm. Commands wait for
COMMAND_ACK, are retransmitted on timeout (with `confirmation` counting up) and repeated after
TEMPORARILY_REJECTED; every rejection is an event. When the link drops (nothing heard for
`heartbeat_timeout_s`) the survey freezes; when it returns and the vehicle has left OFFBOARD
because of it (PX4's offboard-loss hold or land), the link streams again, asks for OFFBOARD and
resumes the same waypoint of the same lane; if PX4's failsafe landing is already over, it takes
off again where the vehicle landed and carries on from that waypoint. A gap in our own setpoint
stream (this process or its clock stalled, `SETPOINT_GAP_S`) counts as such a loss: PX4 leaving
OFFBOARD for it is taken back the same way. A mode change we did not cause (the operator, a
battery failsafe, a return) interrupts the survey: the link reports it and does not fight it;
`continue_survey()` flies it on from the same waypoint when the operator says so.

Trust: the link believes only its vehicle. With `mavlink.signing_key` (or a key file) every
packet is MAVLink 2 signed and unsigned or forged ones are dropped; over UDP it answers one peer:
`mavlink.peer`, or the first address that sends a signed HEARTBEAT from target_system/component.
Neither signed nor pinned, nothing proves who speaks: the link follows the latest sender of such a
HEARTBEAT, as any unauthenticated ground station does, and says so (`trust_warning`, logged at
start and raised as an alarm by the mission). What passes is checked for plausibility
(app/mavlink/trust.py: monotone vehicle time, speeds within limits) and a COMMAND_ACK counts only
for the command in flight. A packet refused at any of these steps changes no state; `rx_stats()`
counts each kind of refusal.

Frames: NED/FRD exist only at the MAVLink boundary; the conversions are in app/mavlink/px4.py.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from collections import OrderedDict, deque
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from app.mavlink.px4 import attitude_ned_to_enu, enu_to_ned, length, ned_to_enu, px4_custom_mode, px4_mode_name, yaw_enu_to_ned
from app.mavlink.mission_client import MissionUpload, origin_from, survey_items
from app.mavlink.transport import Endpoint, UdpEndpoint, mavlink2 as mav, mavlink_endpoint, signing_key
from app.mavlink.timesync import TimeSync
from app.mavlink.trust import Plausibility
from pipeline.frames import PoseBuffer, transform
from pipeline.survey import SurveyPlan

log = logging.getLogger(__name__)


class Refused(RuntimeError):
    """The link refuses an operator's or the mission's request, saying why (the vehicle is not
    heard, not flying, a survey already runs, ...): a refusal to report, not a fault. Callers
    catch this, never a bare RuntimeError, so that a bug does not pass for a refusal."""

# --- telemetry and progress ---------------------------------------------------------------------

_LANDED = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}
_RESULT = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
           5: "IN_PROGRESS", 6: "CANCELLED"}
_TYPE_MASK_POS_VEL_YAW = 64 | 128 | 256 | 512 | 2048  # ignore acceleration, force, yaw rate
# Survey phases, in order: idle -> connect (wait for heartbeat and pose) -> warmup (setpoints
# stream) -> offboard (DO_SET_MODE) -> arming -> takeoff -> survey -> landing -> done.
# Off the straight path: recover / recover_wait (taking OFFBOARD back after a link loss),
# interrupted_wait (someone else flies; we wait for the landing). Final phases:
FINAL_PHASES = ("done", "aborted", "interrupted", "failed")
# [s of link time] a gap this long between two of our setpoints may have tripped PX4's offboard loss
# (COM_OF_LOSS_T, 1 s by default): half of PX4's default, so that a gap that trips it is always seen
SETPOINT_GAP_S = 0.5
# uav.survey_mode = "mission": connect -> upload (the plan as a PX4 mission) -> arming -> survey
# (PX4 flies it in AUTO.MISSION; MISSION_ITEM_REACHED moves us along) -> landing (its NAV_LAND).
_MISSION_PHASES = ("connect", "upload", "arming", "survey")
_ATT_MATCH_S = 0.05  # an attitude farther than this in time from a position is not paired with it
# the operator's guided commands, as QGroundControl sends them to PX4: Hold is AUTO.LOITER
_LOITER = (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *px4_custom_mode("AUTO.LOITER"), 0, 0, 0, 0)
_NAN4 = (float("nan"),) * 4
GUIDED = {"hold": (mav.MAV_CMD_DO_SET_MODE, _LOITER),
          "return": (mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0, 0, 0, 0, 0, 0, 0)),
          "land": (mav.MAV_CMD_NAV_LAND, (0, 0, 0, *_NAN4))}
GUIDED_ANSWERS_KEPT = 32  # the answers to the newest guided commands (one ground station's worth)
# PX4 parameters the survey's battery planning reads (PARAM_REQUEST_READ, as QGroundControl does):
# the failsafe thresholds (fractions of a full charge) and the pack's capacity [mAh] (-1: not set)
BATTERY_PARAMS = ("BAT_LOW_THR", "BAT_CRIT_THR", "BAT1_CAPACITY")


@dataclass
class Telemetry:
    """What the ground knows of the vehicle (ENU, map). Times: `last_heard_s` on our clock,
    `time_boot_s` on the vehicle's (the stamp of the newest pose estimate)."""

    connected: bool = False
    link_up: bool = False
    mode: str = "UNKNOWN"
    armed: bool = False
    landed_state: str = "UNDEFINED"
    battery_pct: float = float("nan")
    battery_charge_state: int = 0  # MAV_BATTERY_CHARGE_STATE (1 ok, 2 low, 3 critical, ...)
    system_status: int = 0
    position_enu: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    velocity_enu: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_rad: float = float("nan")
    time_boot_s: float = float("nan")
    last_heard_s: float = float("nan")
    heartbeat_heard_s: float = float("nan")  # our clock: the newest HEARTBEAT from the vehicle
    position_heard_s: float = float("nan")  # our clock: the newest LOCAL_POSITION_NED that passed the checks
    statustext: str = ""
    failsafe_text: str = ""  # the newest STATUSTEXT that names a failsafe (what the alarm shows)

    @property
    def failsafe(self) -> bool:
        """PX4 reports a failsafe: HEARTBEAT system_status CRITICAL or EMERGENCY (PX4's
        mavlink heartbeat sets it while vehicle_status.failsafe holds)."""
        return self.link_up and self.system_status in (mav.MAV_STATE_CRITICAL, mav.MAV_STATE_EMERGENCY)

    @property
    def heading_deg(self) -> float:
        """ENU yaw [deg] in (-180, 180] from ATTITUDE (NaN before the first)."""
        return math.degrees(self.yaw_rad) if math.isfinite(self.yaw_rad) else float("nan")

    @property
    def ground_speed_mps(self) -> float:
        """Horizontal speed [m/s] from LOCAL_POSITION_NED's velocity (NaN before the first)."""
        if not math.isfinite(self.position_heard_s):
            return float("nan")
        return float(math.hypot(self.velocity_enu[0], self.velocity_enu[1]))

    @property
    def altitude_m(self) -> float:
        return float(self.position_enu[2])

    @property
    def airborne(self) -> bool:
        return self.armed and self.landed_state in ("IN_AIR", "TAKEOFF", "LANDING")

    def as_dict(self) -> dict:
        d = asdict(self)
        d["position_enu"] = [float(x) for x in self.position_enu]
        d["velocity_enu"] = [float(x) for x in self.velocity_enu]
        d["altitude_m"] = self.altitude_m
        return d


@dataclass
class SurveyProgress:
    phase: str = "idle"
    lane: int = -1  # lane being flown (or flown to); -1 before the first and on the way back
    waypoint: int = 0  # index of the waypoint being flown to
    n_waypoints: int = 0
    n_lanes: int = 0
    fraction: float = 0.0  # of the planned horizontal path
    paused: bool = False


@dataclass
class _Command:
    name: str
    command: int
    params: tuple
    on_accept: Callable[[], None]
    ticket: int | None = None  # an operator's guided command: its answer is kept under this number
    attempts: int = 0  # transmissions of the current try (first + retransmissions)
    rejections: int = 0
    sent_at: float | None = None
    next_send: float = 0.0


class UavLink:
    """Ground link to one PX4 vehicle over an app.mavlink.transport Endpoint; see the module docstring.

    config: app.config.Config (uses `config.mavlink` and `config.uav` for the tolerance).
    """

    def __init__(self, config, transport_end: Endpoint, *, on_event: Callable[[dict], None] | None = None,
                 host_clock: Callable[[float], float] | None = None):
        self.cfg = config.mavlink
        self.survey_params = config.uav
        self.end = transport_end
        self.end.set_source(self.cfg.system_id, self.cfg.component_id)
        key = signing_key(self.cfg.signing_key, self.cfg.signing_key_file)
        if key is not None:
            self.end.enable_signing(key)
        if hasattr(self.end, "bind_when"):  # UDP: the peer is the vehicle that answers
            self.end.bind_when(self._is_our_vehicle)
        if self.trust_warning:
            log.warning("%s", self.trust_warning)
        self.trust = Plausibility(self.cfg)
        # TIMESYNC on the camera host's clock (ours unless given): maps frame stamps to vehicle time
        self.timesync = TimeSync(host_clock or (lambda t: t), lambda tc1, ts1: self.end.mav.timesync_send(tc1, ts1))
        self.rx_errors = 0  # messages whose handler raised (logged with the traceback)
        self.lock = threading.RLock()
        self.telemetry = Telemetry()
        self.pose_buffer = PoseBuffer(max_age_s=600.0)
        self.events: list[dict] = []
        self.on_event = on_event
        self.now_s = 0.0
        self._t0: float | None = None
        self._next_hb = 0.0
        self._next_sp = 0.0
        self._pos_q: deque = deque()  # (vehicle time [s], position ENU) waiting for an attitude
        self._att_q: deque = deque(maxlen=16)  # (vehicle time [s], R_map_uav)
        self._last_hb_rx = 0.0
        self._cmd: _Command | None = None
        self._cmd_queue: list[_Command] = []
        # the vehicle's answers to the operator's guided commands, by ticket (None: not yet)
        self._guided_answers: OrderedDict[int, str | None] = OrderedDict()
        self._guided_tickets = 0
        # the vehicle's parameters as it answered (PARAM_VALUE); asked for once the link is up
        self.params: dict[str, float] = {}
        self._param_asks: dict[str, list[float]] = {n: [0, 0.0] for n in BATTERY_PARAMS}  # [asks, next ask]
        self._reset_flight()

    @classmethod
    def from_config(cls, config, **kw) -> "UavLink":
        """A link on `config.mavlink.connection` (PX4 SITL: udpin:127.0.0.1:14540)."""
        end = mavlink_endpoint(config.mavlink.connection, source_system=config.mavlink.system_id,
                               source_component=config.mavlink.component_id, baud=config.mavlink.baud,
                               peer=config.mavlink.peer)
        return cls(config, end, **kw)

    # --- public API ----------------------------------------------------------------------

    def fly_survey(self, plan: SurveyPlan, *, hover: bool = False) -> None:
        """Start flying `plan` (take-off where the vehicle is, every waypoint, landing). With
        `hover` the flight ends in phase `hover` above its last waypoint instead of landing (the
        watch's looks, offboard only); during such a flight the next plan is flown on from where
        the vehicle is (from its hover or mid-leg, with no take-off; still taking off, after the climb)."""
        with self.lock:
            if hover and self._mission_mode:
                raise Refused("a flight that ends in a hover is for offboard flights: PX4 lands a mission")
            if self._hover_end and self.phase in ("hover", "survey"):  # on from where it is, no take-off
                self.plan, self.wp, self._hover_end = plan, 0, hover
                self._leg_time = np.linalg.norm(np.diff(np.vstack([self._pos(), plan.waypoints]), axis=0),
                                                axis=1) / plan.speed
                self._set_phase("survey")
                self._start_leg()
                self._event("leg_started", n_waypoints=len(plan.waypoints), hover=hover)
                return
            if self._hover_end and self.phase in ("connect", "warmup", "offboard", "arming", "takeoff"):
                self.plan, self._hover_end = plan, hover  # still taking off: the new plan after the climb
                self._leg_time = np.linalg.norm(np.diff(np.vstack([np.append(plan.start[:2], plan.height_m),
                                                                   plan.waypoints]), axis=0), axis=1) / plan.speed
                self._event("leg_started", n_waypoints=len(plan.waypoints), hover=hover)
                return
            if self.phase not in ("idle",) + FINAL_PHASES:
                raise Refused(f"a survey is already running (phase {self.phase})")
            self._reset_flight()
            self.plan = plan
            self._hover_end = hover
            start = np.append(plan.start[:2], plan.height_m)
            leg = np.diff(np.vstack([start, plan.waypoints]), axis=0)
            self._leg_time = np.linalg.norm(leg, axis=1) / plan.speed  # progress is measured in time
            self._set_phase("connect")
            self._event("survey_started", n_waypoints=len(plan.waypoints), n_lanes=plan.n_lanes)

    def pause(self) -> None:
        """Hold position (the setpoint stream keeps going); `resume()` carries on."""
        with self.lock:
            if self._mission_mode:
                raise Refused("pause is for offboard surveys: PX4 flies this one as a mission")
            if self.phase in ("takeoff", "survey") and not self.paused:
                self.paused = True
                self._hold_at = self._pos().copy()
                self._event("survey_paused", lane=self.lane, waypoint=self.wp)

    def resume(self) -> None:
        with self.lock:
            if self.paused:
                self.paused = False
                self._start_leg()
                self._event("survey_resumed", lane=self.lane, waypoint=self.wp, reason="operator")

    def why_not_continue(self) -> str | None:
        """Why `continue_survey()` would refuse now (None: it would fly on). One rule for the
        command and for the console offering it."""
        with self.lock:
            if self._mission_mode:
                return "continue is for offboard surveys: start the mission again"
            if self.phase not in ("interrupted_wait", "interrupted"):
                return f"no interrupted survey to continue (phase {self.phase})"
            tel = self.telemetry
            if tel.battery_charge_state >= mav.MAV_BATTERY_CHARGE_STATE_LOW:
                return f"battery low ({tel.battery_pct:.0f} %): change it before flying again"
            if not tel.link_up:
                return "the vehicle is not heard: wait for the link"
            if self.guided_action in ("return", "land") and tel.airborne:
                # the operator sent it home or down: taking OFFBOARD back mid-way would undo that
                return f"the vehicle is on its way down ({self.guided_action} by the operator): resume once it has landed"
            return None

    def guided(self, action: str) -> int:
        """An operator's command to the flying vehicle, as a ground station sends it: `hold`
        (DO_SET_MODE AUTO.LOITER), `return` (NAV_RETURN_TO_LAUNCH), `land` (NAV_LAND). A survey
        in flight sees the vehicle leave OFFBOARD and is interrupted (it does not fight the
        operator). Returns the ticket its answer is kept under (`guided_answer`). Refused
        when the vehicle is not heard or not flying, or when it lands already and the command is
        not `land`."""
        with self.lock:
            if action not in GUIDED:
                raise ValueError(f"guided action {action!r}: one of {', '.join(GUIDED)}")
            tel = self.telemetry
            if not tel.link_up:
                raise Refused("the vehicle is not heard: no command can reach it")
            if not tel.airborne:
                raise Refused(f"the vehicle is not flying ({'armed' if tel.armed else 'disarmed'}, "
                                   f"{tel.landed_state.lower()})")
            if self.phase == "landing" and action != "land":
                raise Refused("the vehicle is landing at the end of the survey (or an abort): only Land")
            command, params = GUIDED[action]
            self.guided_action = action
            self._guided_tickets += 1
            ticket = self._guided_tickets
            self._guided_answers[ticket] = None
            while len(self._guided_answers) > GUIDED_ANSWERS_KEPT:
                self._guided_answers.popitem(last=False)
            # ahead of whatever the survey queued: the operator's word comes first
            self._cmd_queue.insert(0, _Command(f"guided_{action}", command, params,
                                               lambda: self._answer(ticket, "ACCEPTED"), ticket))
            self._event("guided", action=action, phase=self.phase, ticket=ticket)
            return ticket

    def guided_answer(self, ticket: int) -> str | None:
        """The vehicle's answer to guided command `ticket`: "ACCEPTED", why it failed (PX4's
        result, e.g. "DENIED", or "no COMMAND_ACK" after the retries), or None while it is
        pending (or when the command was dropped unsent, by a reset)."""
        with self.lock:
            return self._guided_answers.get(ticket)

    def _answer(self, ticket: int, answer: str) -> None:
        if ticket in self._guided_answers:  # not yet dropped as one of the oldest
            self._guided_answers[ticket] = answer
            # in the event log too: an answer that comes after the operator's request has returned
            # (a slow simulated clock, retries) still reaches the page, which matches it by ticket
            self._event("guided_answer", ticket=ticket, answer=answer)

    def continue_survey(self) -> None:
        """Fly an interrupted survey on from the waypoint it stopped at: take the vehicle back in
        the air (OFFBOARD again), or take off again where it landed. Refused saying why
        (`why_not_continue`) when it cannot: no survey interrupted, the battery low (the
        interruption a new flight must not undo), no link, or the operator's return or landing
        still under way."""
        with self.lock:
            why = self.why_not_continue()
            if why is not None:
                raise Refused(why)
            tel = self.telemetry
            self.guided_action = None
            self._offboard_seen = False
            self._had_loss = False
            self._streaming = False  # a fresh warm-up: PX4 wants the stream before OFFBOARD
            self._take_back(airborne=self.phase == "interrupted_wait" and tel.airborne)
            self._event("survey_resumed", lane=self.lane, waypoint=self.wp, reason="operator")

    def land_now(self) -> bool:
        """Send NAV_LAND at once, from any thread, changing nothing else: the emergency path that
        must not wait for a mission step (app/mission/runner.py); `abort()` follows it with the
        bookkeeping. False when nothing flies (no survey, or it ended)."""
        with self.lock:
            if self.phase in ("idle",) + FINAL_PHASES:
                return False
            self.end.mav.command_long_send(self.cfg.target_system, self.cfg.target_component, mav.MAV_CMD_NAV_LAND,
                                           0, 0, 0, 0, float("nan"), float("nan"), float("nan"), float("nan"))
            return True

    def abort(self) -> None:
        """Stop the survey and land where the vehicle is (NAV_LAND)."""
        with self.lock:
            if self.phase in ("idle",) + FINAL_PHASES:
                return
            self._aborted = True
            self._event("survey_aborted", lane=self.lane, waypoint=self.wp)
            self._cmd_queue.clear()
            self._cmd = None
            if self.telemetry.airborne or self.phase in ("takeoff", "survey", "hover", "recover"):
                self._begin_landing()
            else:
                self._streaming = False
                if self.telemetry.armed:
                    self._command("disarm", mav.MAV_CMD_COMPONENT_ARM_DISARM, (0, 0, 0, 0, 0, 0, 0), lambda: None)
                self._set_phase("aborted")

    @property
    def progress(self) -> SurveyProgress:
        with self.lock:
            n = 0 if self.plan is None else len(self.plan.waypoints)
            frac = 0.0
            if self.plan is not None and self._leg_time.sum() > 0:
                done = self._leg_time[: min(self.wp, n)].sum()
                if self.phase == "survey" and self.wp < n:
                    done += min(self._leg_time[self.wp], self._leg_progress() / self.plan.speed[self.wp])
                frac = float(done / self._leg_time.sum()) if self.phase != "done" else 1.0
            return SurveyProgress(self.phase, self.lane, self.wp, n,
                                  0 if self.plan is None else self.plan.n_lanes, frac, self.paused)

    @property
    def lane(self) -> int:
        if self.plan is None or self.wp >= len(self.plan.waypoints):
            return -1
        return int(self.plan.lane[self.wp]) if self._on_path else -1

    @property
    def done(self) -> bool:
        return self.phase in FINAL_PHASES

    def update(self, now_s: float) -> None:
        """Poll bytes, track telemetry, advance the survey, send what is due. Never blocks."""
        with self.lock:
            now_s = float(now_s)
            if self._t0 is None and now_s > 0.0:  # a clock still at 0 has not started (ROS time before /clock)
                self._t0 = now_s
            dt = max(0.0, now_s - self.now_s) if self.now_s else 0.0
            self.now_s = now_s
            for msg in self.end.poll(now_s):
                try:
                    self._handle(msg)
                except Exception:  # noqa: BLE001 - one datagram must never stop the link
                    self.rx_errors += 1
                    log.exception("uav_link: %s not handled", msg.get_type())
            self._check_link()
            if self.telemetry.link_up:
                self.timesync.tick(now_s)
                self._ask_params()
            if now_s >= self._next_hb:
                self._next_hb = now_s + 1.0 / self.cfg.gcs_heartbeat_hz
                self.end.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
            self._tick_commands()
            self._check_stream_gap()  # before the flight: a mode change this update reports may be its doing
            self._tick_flight(dt)
            if self._streaming and now_s >= self._next_sp:
                period = 1.0 / self.cfg.setpoint_rate_hz
                self._next_sp = max(self._next_sp + period, now_s - period) if self._next_sp else now_s + period
                self._send_setpoint()
                self._last_sp_sent = now_s

    def close(self) -> None:
        self.end.close()

    @property
    def trust_warning(self) -> str | None:
        """Why anyone who can reach this link could speak for the vehicle, with the fix; None when
        it is signed or has exactly one possible peer (in process, `mavlink.peer`, udpout)."""
        if self.end.signed or self.end.pinned:
            return None
        what, fix = "unsigned", "mavlink.signing_key_file (the vehicle's key)"
        if isinstance(self.end, UdpEndpoint):  # a UDP peer can also be pinned by its address
            what, fix = what + " and has no mavlink.peer", fix + " or mavlink.peer (the vehicle's HOST:PORT)"
        return (f"MAVLink link {self.end.url} is {what}: anyone who can send to it can impersonate the vehicle "
                f"and command it; set {fix}")

    def rx_stats(self) -> dict[str, int]:
        """Refused packets by reason: the transport's (bad_signature, unsigned, bad_data,
        stray_datagrams), then ours (wrong_system, unexpected_ack, and the plausibility checks:
        not_finite, out_of_limits, time_not_monotone, time_jump, position_jump), handler errors
        and time-base changes accepted (reanchored)."""
        with self.lock:
            return {**self.end.rx_stats(), **self.trust.rejected, "rx_errors": self.rx_errors,
                    "reanchored": self.trust.reanchored}

    # --- telemetry ----------------------------------------------------------------------

    def _is_our_vehicle(self, msg) -> bool:
        return (msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == self.cfg.target_system
                and msg.get_srcComponent() == self.cfg.target_component and msg.type != mav.MAV_TYPE_GCS)

    def _plausible(self, msg, kind: str) -> bool:
        """The gate in front of every state change (app/mavlink/trust.py)."""
        tr = self.trust
        if kind == "HEARTBEAT":
            return (msg.get_srcComponent() == self.cfg.target_component and msg.type != mav.MAV_TYPE_GCS) \
                or tr.reject("wrong_system")
        if kind == "ATTITUDE":
            return tr.attitude(msg.time_boot_ms / 1000.0, (msg.roll, msg.pitch, msg.yaw, msg.rollspeed,
                                                          msg.pitchspeed, msg.yawspeed), self.now_s)
        if kind == "EXTENDED_SYS_STATE":
            return tr.landed_state(msg.landed_state)
        if kind in ("BATTERY_STATUS", "SYS_STATUS"):
            return tr.percent(msg.battery_remaining)
        if kind == "COMMAND_ACK":
            c = self._cmd
            mine = getattr(msg, "target_system", 0) in (0, self.cfg.system_id) and \
                getattr(msg, "target_component", 0) in (0, self.cfg.component_id)
            return (mine and c is not None and msg.command == c.command and c.sent_at is not None) \
                or tr.reject("unexpected_ack")
        return True

    def _handle(self, msg) -> None:
        tel = self.telemetry
        kind = msg.get_type()
        if msg.get_srcSystem() != self.cfg.target_system:
            self.trust.reject("wrong_system")
            return
        if kind == "LOCAL_POSITION_NED":
            self._on_position(msg)
            return
        if not self._plausible(msg, kind):
            return
        tel.last_heard_s = self.now_s
        if kind == "HEARTBEAT":
            self._last_hb_rx = tel.heartbeat_heard_s = self.now_s
            if not tel.connected:
                tel.connected = True
                self._event("connected", autopilot=int(msg.autopilot), vehicle_type=int(msg.type))
            tel.mode = px4_mode_name(msg.custom_mode)
            tel.armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            tel.system_status = int(msg.system_status)
        elif kind == "ATTITUDE":
            R = attitude_ned_to_enu(msg.roll, msg.pitch, msg.yaw)
            tel.yaw_rad = float(math.atan2(R[1, 0], R[0, 0]))
            self._att_q.append((msg.time_boot_ms / 1000.0, R))
            self._pair_poses()
        elif kind == "EXTENDED_SYS_STATE":
            tel.landed_state = _LANDED.get(int(msg.landed_state), "UNDEFINED")
        elif kind == "BATTERY_STATUS":
            if msg.battery_remaining >= 0:
                tel.battery_pct = float(msg.battery_remaining)
            tel.battery_charge_state = int(getattr(msg, "charge_state", 0))
        elif kind == "SYS_STATUS":
            if msg.battery_remaining >= 0:
                tel.battery_pct = float(msg.battery_remaining)
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            tel.statustext = text.rstrip("\x00")
            if "failsafe" in tel.statustext.lower() and msg.severity <= mav.MAV_SEVERITY_WARNING:
                tel.failsafe_text = tel.statustext
            self._event("statustext", severity=int(msg.severity), text=tel.statustext)
        elif kind == "COMMAND_ACK":
            self._on_ack(msg)
        elif kind == "PARAM_VALUE":
            self._on_param(msg)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:  # the vehicle syncing with us: our clock in tc1, its ts1 back
                self.end.mav.timesync_send(int(round(self.timesync.host_clock(self.now_s) * 1e9)), msg.ts1)
            elif not self.timesync.answer(msg.tc1, msg.ts1, self.now_s):
                self.trust.reject("unexpected_timesync")
        elif kind == "GPS_GLOBAL_ORIGIN":
            self._origin = origin_from(msg) or self._origin
        elif kind == "MISSION_ITEM_REACHED":
            self._on_item_reached(int(msg.seq))
        elif self._upload is not None:
            self._upload.handle(msg, self.now_s)

    def _on_position(self, msg) -> None:
        t = msg.time_boot_ms / 1000.0
        xyz, vxyz = [msg.x, msg.y, msg.z], [msg.vx, msg.vy, msg.vz]
        if all(map(math.isfinite, xyz + vxyz)):  # np.errstate on every message was 1 % of a headless mission
            p, v = ned_to_enu(xyz), ned_to_enu(vxyz)
        else:
            with np.errstate(invalid="ignore"):  # inf/NaN from a bad packet: the trust check refuses it
                p, v = ned_to_enu(xyz), ned_to_enu(vxyz)
        verdict = self.trust.pose(t, p, v, self.now_s)
        if verdict is None:
            return
        if verdict == "rebased":  # the vehicle rebooted (or its clock runs apart from ours)
            self._event("vehicle_time_rebased", time_boot_s=t)
            self.pose_buffer = PoseBuffer(max_age_s=self.pose_buffer.max_age_s)
            self._pos_q.clear()
            self._att_q.clear()
        tel = self.telemetry
        tel.last_heard_s = tel.position_heard_s = self.now_s
        tel.position_enu, tel.velocity_enu = p, v
        self._pos_q.append((t, p))
        self._pair_poses()

    def _pair_poses(self) -> None:
        """Join LOCAL_POSITION_NED with the ATTITUDE nearest in time into poses for the buffer.

        PX4 publishes the two from different modules, so their stamps differ by a few ms; a
        position waits until an attitude at or after its stamp has arrived (or is dropped when
        none comes within `_ATT_MATCH_S`).
        """
        while self._pos_q:
            t, p = self._pos_q[0]
            if not self._att_q or t > self._att_q[-1][0]:
                if len(self._pos_q) > 64:
                    self._pos_q.popleft()
                    continue
                return
            self._pos_q.popleft()
            t_att, R = min(self._att_q, key=lambda a: abs(a[0] - t))
            if abs(t_att - t) <= _ATT_MATCH_S:
                self.pose_buffer.insert(t, transform(R, p))
                self.telemetry.time_boot_s = t

    def _check_link(self) -> None:
        tel = self.telemetry
        up = tel.connected and self.now_s - tel.last_heard_s <= self.cfg.heartbeat_timeout_s
        if up == tel.link_up:
            return
        tel.link_up = up
        if up:
            if self._lost_at is None:
                return  # first contact, reported as `connected`
            self._event("link_restored", down_s=self.now_s - self._lost_at, phase=self.phase, lane=self.lane,
                        waypoint=self.wp)
            self._restored_at = self.now_s
            if self._cmd is not None and self._cmd.sent_at is not None:
                self._cmd.sent_at = None  # its ACK may have been lost with the link: send again now
                self._cmd.next_send = self.now_s
        elif tel.connected:
            self._lost_at = tel.last_heard_s
            self._had_loss = True
            self._event("link_lost", phase=self.phase, lane=self.lane, waypoint=self.wp,
                        silent_s=self.now_s - tel.last_heard_s)

    # --- parameters ---------------------------------------------------------------------

    def _ask_params(self) -> None:
        """PARAM_REQUEST_READ for each parameter not yet answered, again after the command
        timeout, at most `command_retries` + 1 times (a vehicle without it never answers)."""
        for name, ask in self._param_asks.items():
            if name in self.params or ask[0] < 0 or self.now_s < ask[1]:
                continue
            if ask[0] > self.cfg.command_retries:
                self._event("param_unanswered", name=name, asks=int(ask[0]))
                ask[0] = -1  # given up: said once
                continue
            ask[0] += 1
            ask[1] = self.now_s + self.cfg.command_timeout_s
            self.end.mav.param_request_read_send(self.cfg.target_system, self.cfg.target_component,
                                                 name.encode(), -1)

    def params_settled(self) -> bool:
        """Every parameter asked for answered, or given up on (the vehicle has none of that name)."""
        return all(name in self.params or ask[0] < 0 for name, ask in self._param_asks.items())

    def _on_param(self, msg) -> None:
        raw = msg.param_id
        name = (raw if isinstance(raw, str) else raw.decode(errors="replace")).rstrip("\x00")
        if name not in self._param_asks:
            return
        value = float(msg.param_value)
        if msg.param_type in (mav.MAV_PARAM_TYPE_INT32, mav.MAV_PARAM_TYPE_UINT32):  # byte-wise, as PX4 sends them
            value = float(struct.unpack("<i", struct.pack("<f", msg.param_value))[0])
        if not math.isfinite(value):
            self.trust.reject("not_finite")
            return
        if self.params.get(name) != value:
            self.params[name] = value
            self._event("param", name=name, value=value)

    # --- commands -----------------------------------------------------------------------

    def _command(self, name: str, command: int, params: tuple, on_accept: Callable[[], None]) -> None:
        self._cmd_queue.append(_Command(name, command, params, on_accept))

    def _tick_commands(self) -> None:
        if self._cmd is None and self._cmd_queue:
            self._cmd = self._cmd_queue.pop(0)
            self._cmd.next_send = self.now_s
        c = self._cmd
        if c is None or not self.telemetry.link_up:
            return  # nothing to do, or wait for the link before spending retries
        if c.sent_at is not None:  # waiting for its COMMAND_ACK
            if self.now_s - c.sent_at < self.cfg.command_timeout_s:
                return
            if c.attempts > self.cfg.command_retries:
                self._command_failed(c, "no COMMAND_ACK")
                return
            self._event("command_retry", command=c.name, attempt=c.attempts + 1)
        elif self.now_s < c.next_send:
            return
        # MAVLink command protocol: a retransmission counts up `confirmation`
        self.end.mav.command_long_send(self.cfg.target_system, self.cfg.target_component, c.command,
                                       c.attempts, *c.params)
        c.attempts += 1
        c.sent_at = self.now_s

    def _on_ack(self, msg) -> None:
        c = self._cmd  # _plausible made sure it is the command in flight
        result = int(msg.result)
        if result == mav.MAV_RESULT_IN_PROGRESS:
            c.sent_at = self.now_s  # keep waiting
            return
        if result == mav.MAV_RESULT_ACCEPTED:
            self._cmd = None
            self._event("command_accepted", command=c.name, attempts=c.attempts, rejections=c.rejections)
            c.on_accept()
            return
        self._event("command_rejected", command=c.name, result=_RESULT.get(result, str(result)),
                    rejections=c.rejections + 1, text=self.telemetry.statustext)
        if result == mav.MAV_RESULT_TEMPORARILY_REJECTED and c.rejections < self.cfg.rejected_retries:
            c.rejections += 1
            c.attempts = 0
            c.sent_at = None
            c.next_send = self.now_s + self.cfg.rejected_retry_s
            return
        self._command_failed(c, _RESULT.get(result, str(result)))

    def _command_failed(self, c: _Command, why: str) -> None:
        self._cmd = None
        self._event("command_failed", command=c.name, reason=why)
        if c.ticket is not None:
            self._answer(c.ticket, why)
            return  # the operator's command was refused: the survey goes on as the vehicle flies it
        if self.phase not in ("idle",) + FINAL_PHASES:
            self._fail(f"{c.name} failed: {why}")

    # --- the survey flight ----------------------------------------------------------------

    def _reset_flight(self) -> None:
        self.plan: SurveyPlan | None = None
        self.phase = "idle"
        self.wp = 0
        self.paused = False
        self._leg_time = np.zeros(0)
        self._streaming = False
        self._stream_since = 0.0
        self._sp = np.zeros(3)
        self._sp_vel = np.zeros(3)
        self._sp_yaw = float("nan")
        self._leg_start = np.zeros(3)
        self._carrot = 0.0
        self._hold_at = np.zeros(3)
        self._takeoff_xy = np.zeros(2)
        self._resume_phase = "survey"
        self._offboard_seen = False
        self._had_loss = False
        self._lost_at: float | None = None
        self._restored_at = 0.0
        self._aborted = False
        self._on_path = False  # set once the first take-off is over: `lane` then means something
        self._connect_started: float | None = None  # None: the survey began before the clock started
        self._last_sp_sent: float | None = None
        self._cmd_queue = []
        self._cmd = None
        self._mission_mode = self.survey_params.survey_mode == "mission"
        self._origin = None  # the vehicle's EKF origin (GPS_GLOBAL_ORIGIN), for mission items
        self._upload: MissionUpload | None = None
        self._wp_seq: list[int] = []  # mission seq of each plan waypoint
        self.guided_action: str | None = None  # the operator's last hold / return / land in this flight
        self._hover_end = False  # the plan ends in phase `hover` above its last waypoint, not in a landing

    def _event(self, kind: str, **data) -> None:
        ev = {"t": self.now_s, "type": kind, **data}
        self.events.append(ev)
        log.info("uav_link %s %s", kind, data)
        if self.on_event is not None:
            self.on_event(ev)

    def _set_phase(self, phase: str) -> None:
        if phase != self.phase:
            self._event("phase", phase=phase, previous=self.phase)
            self.phase = phase
            if phase == "connect":
                self._connect_started = self.now_s if self._t0 is not None else None

    def _connect_timed_out(self) -> bool:
        """The wait for the vehicle, measured from the link's first update on a running clock: a
        survey begun while the clock was still at 0 (ROS time before the first /clock, which may
        then be far past `connect_timeout_s`) waits from the first update after it started."""
        if self._t0 is None:
            return False
        if self._connect_started is None:
            self._connect_started = self.now_s
        return self.now_s - self._connect_started > self.cfg.connect_timeout_s

    def _check_stream_gap(self) -> None:
        """Our setpoints stopped for SETPOINT_GAP_S (this process or its clock stalled, the link
        itself up): PX4 may have left OFFBOARD for it, as after a link loss, and then it is ours to take back."""
        last = self._last_sp_sent
        if not self._streaming or last is None or self.now_s - last <= SETPOINT_GAP_S:
            return
        self._event("setpoints_stalled", gap_s=round(self.now_s - last, 3), phase=self.phase, lane=self.lane,
                    waypoint=self.wp)
        self._had_loss = True
        self._restored_at = self.now_s
        self._last_sp_sent = None  # said once per gap

    def _fail(self, reason: str) -> None:
        self._streaming = False
        self._event("survey_failed", reason=reason, lane=self.lane, waypoint=self.wp)
        self._set_phase("failed")

    def _pos(self) -> np.ndarray:
        return self.telemetry.position_enu

    def _start_stream(self, at: np.ndarray) -> None:
        self._sp = at.copy()
        self._sp_vel = np.zeros(3)
        if not self._streaming:
            self._streaming = True
            self._stream_since = self.now_s
            self._next_sp = 0.0
            self._last_sp_sent = None

    def _request_offboard(self, then: Callable[[], None]) -> None:
        main, sub = px4_custom_mode("OFFBOARD")
        self._command("offboard", mav.MAV_CMD_DO_SET_MODE,
                      (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0), then)

    def _begin_landing(self) -> None:
        self._set_phase("landing")
        self._command("land", mav.MAV_CMD_NAV_LAND, (0, 0, 0, float("nan"), float("nan"), float("nan"), float("nan")),
                      lambda: None)

    def _start_leg(self) -> None:
        self._leg_start = self._pos().copy()
        self._carrot = 0.0

    def _leg_progress(self) -> float:
        """Distance [m] covered along the current leg (the estimate projected on it)."""
        d = (self.plan.waypoints[self.wp] - self._leg_start).tolist()
        L = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        if L < 1e-9:
            return 0.0
        q = (self._pos() - self._leg_start).tolist()
        return min(max((q[0] * d[0] + q[1] * d[1] + q[2] * d[2]) / L, 0.0), L)

    def _tick_flight(self, dt: float) -> None:
        tel = self.telemetry
        ph = self.phase
        if ph in ("idle",) + FINAL_PHASES:
            return
        if self._mission_mode and ph in _MISSION_PHASES:
            self._tick_mission()
            return
        if ph == "connect":
            if tel.connected and tel.link_up and np.all(np.isfinite(self._pos())):
                self._takeoff_xy = self._pos()[:2].copy()
                self._sp_yaw = tel.yaw_rad
                self._start_stream(self._pos())
                self._set_phase("warmup")
            elif self._connect_timed_out():
                self._fail("no heartbeat and position from the vehicle")
            return
        if not tel.link_up:
            return  # freeze: the setpoint stays where it was; PX4's failsafes take care of the vehicle
        if ph == "warmup":
            if self.now_s - self._stream_since >= self.cfg.offboard_warmup_s:
                self._set_phase("offboard")
                self._request_offboard(self._after_offboard)
            return
        if ph in ("offboard", "arming"):
            return  # waiting for COMMAND_ACK
        if ph == "landing":
            if tel.mode in ("AUTO.LAND", "AUTO.RTL"):
                self._streaming = False
            if not tel.armed and tel.landed_state == "ON_GROUND" and self._cmd is None:
                self._streaming = False
                if self._aborted:
                    self._set_phase("aborted")
                else:
                    self._event("survey_complete", lanes=self.plan.n_lanes)
                    self._set_phase("done")
            return
        if ph == "interrupted_wait":
            # keep the stream alive (holding where the vehicle is) so that PX4 does not add an
            # offboard-loss failsafe to whatever it is doing; it ignores setpoints outside OFFBOARD
            self._sp, self._sp_vel = self._pos().copy(), np.zeros(3)
            if not tel.armed and tel.landed_state == "ON_GROUND":
                self._streaming = False
                self._set_phase("interrupted")
            return
        if ph == "recover":
            if self.now_s - self._stream_since >= self.cfg.offboard_warmup_s and self._cmd is None \
                    and not self._cmd_queue:
                self._request_offboard(self._after_recover)
                self._set_phase("recover_wait")
            return
        if ph == "recover_wait":
            return
        # takeoff / survey: we fly in OFFBOARD
        if tel.mode == "OFFBOARD":
            self._offboard_seen = True
            if self._had_loss and self._last_hb_rx > self._restored_at:
                self._had_loss = False  # the vehicle rode out the loss in OFFBOARD
        elif self._offboard_seen:
            self._vehicle_left_offboard()
            return
        if ph == "takeoff":
            target = np.array([self._takeoff_xy[0], self._takeoff_xy[1], self.plan.height_m])
            self._sp = self._hold_at if self.paused else target
            self._sp_vel = np.zeros(3)
            if not self.paused and np.linalg.norm(self._pos() - target) < self.survey_params.waypoint_tolerance_m:
                self._event("takeoff_complete", height_m=float(self._pos()[2]))
                self._on_path = True
                self._set_phase("survey")
                self._start_leg()
            return
        if ph == "survey":
            self._fly_leg(dt)
        # phase hover: the setpoint stays above the last waypoint until the next plan or a landing

    # --- survey as a PX4 mission (uav.survey_mode = "mission") ------------------------------

    def _tick_mission(self) -> None:
        tel, ph = self.telemetry, self.phase
        if ph == "connect":
            if tel.connected and tel.link_up and np.all(np.isfinite(self._pos())):
                self._command("origin", mav.MAV_CMD_REQUEST_MESSAGE, (mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0,
                                                                     0, 0, 0), lambda: None)
                self._set_phase("upload")
            elif self._connect_timed_out():
                self._fail("no heartbeat and position from the vehicle")
            return
        if ph == "upload":
            if self._upload is None and self._origin is not None:
                items, self._wp_seq = survey_items(self.plan, self._origin, home_z_m=float(self._pos()[2]),
                                                   tolerance_m=self.survey_params.waypoint_tolerance_m)
                self._upload = MissionUpload(self.end, items, self.cfg.target_system, self.cfg.target_component,
                                             timeout_s=self.cfg.command_timeout_s, retries=self.cfg.command_retries)
            if self._upload is None:
                if self._cmd is None and not self._cmd_queue:
                    self._fail("the vehicle sent no GPS_GLOBAL_ORIGIN")
                return
            self._upload.tick(self.now_s)
            if self._upload.result == "ACCEPTED":
                self._event("mission_uploaded", items=len(self._upload.items))
                self._set_phase("arming")
                self._command("arm", mav.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), lambda: self._command(
                    "mission", mav.MAV_CMD_MISSION_START, (0, 0, 0, 0, 0, 0, 0), self._after_mission_start))
            elif self._upload.result is not None:
                self._fail(f"mission upload: {self._upload.result}")
            return
        if ph == "survey" and tel.link_up:
            if tel.mode == "AUTO.MISSION":
                self._offboard_seen = True  # here: the vehicle is flying our mission
            elif self._offboard_seen:
                reason = ("battery" if tel.battery_charge_state >= mav.MAV_BATTERY_CHARGE_STATE_LOW
                          else f"operator {self.guided_action}" if self.guided_action
                          else "mode changed by someone else")
                self._event("survey_interrupted", mode=tel.mode, reason=reason, lane=self.lane, waypoint=self.wp,
                            text=tel.statustext)
                self._set_phase("interrupted_wait")

    def _after_mission_start(self) -> None:
        self._offboard_seen = False
        self._set_phase("survey")

    def _on_item_reached(self, seq: int) -> None:
        """MISSION_ITEM_REACHED: PX4 reached an item of our mission. A waypoint counts only where the
        estimate says it is (its acceptance radius is our tolerance), as in offboard."""
        if not (self._mission_mode and self.phase == "survey"):
            return
        if seq == 0 and not self._on_path:
            self._event("takeoff_complete", height_m=float(self._pos()[2]))
            self._on_path = True
            self._start_leg()
            return
        plan = self.plan
        if self.wp >= len(plan.waypoints) or seq != self._wp_seq[self.wp]:
            return
        if np.linalg.norm(self._pos() - plan.waypoints[self.wp]) > 2 * self.survey_params.waypoint_tolerance_m:
            self.trust.reject("out_of_limits")
            return
        self._mark_reached()
        self._start_leg()
        if self.wp >= len(plan.waypoints):
            self._set_phase("landing")  # the mission's NAV_LAND item lands the vehicle

    def _after_offboard(self) -> None:
        self._set_phase("arming")
        self._command("arm", mav.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), self._after_arm)

    def _after_arm(self) -> None:
        self._offboard_seen = False
        self._had_loss = False
        self._hold_at = self._pos().copy()
        self._set_phase("takeoff")

    def _after_recover(self) -> None:
        self._offboard_seen = False
        self._had_loss = False
        self._start_leg()
        self._set_phase(self._resume_phase)
        self._event("survey_resumed", lane=self.lane, waypoint=self.wp, reason="link restored")

    def _vehicle_left_offboard(self) -> None:
        tel = self.telemetry
        if self._had_loss and tel.battery_charge_state <= mav.MAV_BATTERY_CHARGE_STATE_OK \
                and tel.mode != "AUTO.RTL":
            # PX4 left OFFBOARD because our setpoints stopped arriving: take it back, same waypoint
            self._event("offboard_lost", mode=tel.mode, lane=self.lane, waypoint=self.wp, airborne=tel.airborne)
            if tel.airborne:
                self._resume_phase = self.phase
            else:  # its failsafe landing is over
                self._event("survey_resumed", lane=self.lane, waypoint=self.wp, reason="taking off again")
            self._take_back(airborne=tel.airborne)
            return
        reason = ("battery" if tel.battery_charge_state >= mav.MAV_BATTERY_CHARGE_STATE_LOW else
                  f"operator {self.guided_action}" if self.guided_action else
                  "failsafe" if self._had_loss else "mode changed by someone else")
        self._event("survey_interrupted", mode=tel.mode, reason=reason, lane=self.lane, waypoint=self.wp,
                    text=tel.statustext)
        self._resume_phase = self.phase  # where continue_survey() picks up
        self._set_phase("interrupted_wait")

    def _take_back(self, *, airborne: bool) -> None:
        """Stream setpoints again from where the vehicle is, then in the air ask for OFFBOARD
        (`recover`, then the same leg in `_resume_phase`); on the ground take off there first."""
        self._start_stream(self._pos())
        self._stream_since = self.now_s
        if airborne:
            self._set_phase("recover")
        else:
            self._takeoff_xy = self._pos()[:2].copy()
            self._set_phase("warmup")

    def _fly_leg(self, dt: float) -> None:
        plan = self.plan
        target = plan.waypoints[self.wp]
        if self.paused:
            self._sp, self._sp_vel = self._hold_at, np.zeros(3)
            return
        pos = self._pos()
        if length(pos - target) < self.survey_params.waypoint_tolerance_m:
            self._mark_reached()
            if self.wp >= len(plan.waypoints):
                self._sp, self._sp_vel = target.copy(), np.zeros(3)
                if self._hover_end:
                    self._set_phase("hover")
                else:
                    self._begin_landing()
                return
            self._start_leg()
            target = plan.waypoints[self.wp]
        d = target - self._leg_start
        L = length(d)
        u = d / L if L > 1e-9 else np.zeros(3)
        speed = float(plan.speed[self.wp])
        # the setpoint moves at the leg speed but never runs far ahead of the vehicle
        self._carrot = min(L, self._carrot + speed * dt, self._leg_progress() + self.cfg.setpoint_lead_m)
        self._sp = self._leg_start + u * self._carrot
        self._sp_vel = u * speed if self._carrot < L else np.zeros(3)

    def _mark_reached(self) -> None:
        """The waypoint being flown to is reached: its events (and its lane's), then the next."""
        plan = self.plan
        self._event("waypoint_reached", waypoint=self.wp, lane=int(plan.lane[self.wp]))
        if self.wp + 1 < len(plan.waypoints) and plan.lane[self.wp + 1] != plan.lane[self.wp] \
                and plan.lane[self.wp] >= 0:
            self._event("lane_complete", lane=int(plan.lane[self.wp]))
        self.wp += 1

    def _send_setpoint(self) -> None:
        x, y, z = enu_to_ned(self._sp)
        vx, vy, vz = enu_to_ned(self._sp_vel)
        yaw_enu = self.plan.yaw_rad if (self.plan is not None and self.phase != "warmup") else self._sp_yaw
        yaw = yaw_enu_to_ned(yaw_enu) if math.isfinite(yaw_enu) else float("nan")
        t_ms = int((self.now_s - (self._t0 or 0.0)) * 1000) & 0xFFFFFFFF
        self.end.mav.set_position_target_local_ned_send(
            t_ms, self.cfg.target_system, self.cfg.target_component, mav.MAV_FRAME_LOCAL_NED,
            _TYPE_MASK_POS_VEL_YAW, x, y, z, vx, vy, vz, 0.0, 0.0, 0.0, yaw, 0.0)


def run_lockstep(*steppers: Callable[[float], None], stop: Callable[[], bool], dt_s: float = 0.01,
                 t0_s: float = 0.0, max_s: float = 3600.0) -> float:
    """Step every stepper with one simulated clock, as fast as the machine allows.

    Returns the simulated time [s] when `stop()` became true; raises TimeoutError after `max_s`.
    """
    t = t0_s
    while not stop():
        if t - t0_s > max_s:
            raise TimeoutError(f"not finished after {max_s:g} s of simulated time")
        for step in steppers:
            step(t)
        t += dt_s
    return t


class RealtimeRunner:
    """Calls `step(now_s)` of each stepper from the wall clock in a daemon thread.

    For UDP and the console: `RealtimeRunner(vehicle.step, link.update).start()`; `speed`
    scales the clock (2.0 = twice real time); `stop()` ends the thread.
    """

    def __init__(self, *steppers: Callable[[float], None], rate_hz: float = 200.0, speed: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        self.steppers = steppers
        self.period = 1.0 / rate_hz
        self.speed = speed
        self.clock = clock
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="uav-realtime", daemon=True)
        self.error: BaseException | None = None

    def start(self) -> "RealtimeRunner":
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._thread.join(timeout)

    def sim_time(self) -> float:
        return (self.clock() - self._t_start) * self.speed

    def _run(self) -> None:
        self._t_start = self.clock()
        try:
            while not self._stop.is_set():
                now = self.sim_time()
                for step in self.steppers:
                    step(now)
                self._stop.wait(self.period)
        except BaseException as exc:  # reported to whoever owns the runner
            self.error = exc
            log.exception("realtime runner stopped")
