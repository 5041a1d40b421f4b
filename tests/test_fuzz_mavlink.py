"""No datagram can crash or stop either side: both MAVLink parsers fuzzed with Hypothesis.

For the simulated PX4 and for the ground link (mid-survey): random bytes; every message each
side handles, with random field values (NaN, inf, huge, negative, random ids, targets and
commands); valid frames cut short or with a flipped byte (bad CRC). After every input each
side still steps, its handlers raised nothing (`rx_errors == 0`), its state stays finite, and
at the end it still answers. Examples are derandomized, so a failure reproduces.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings, strategies as st

from app.config import load_config
from app.mavlink.link import UavLink
from app.mavlink.transport import mavlink2 as mav, memory_pipe
from app.sim.px4 import SimulatedPx4
from app.sim.scenario import load_scenario
from pipeline.survey import CameraFov, plan_survey

FUZZ = settings(max_examples=500, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
TRIED = {"vehicle": 0, "link": 0}  # inputs fed to each side (reported by the last test)

VEHICLE_MESSAGES = ["HEARTBEAT", "TIMESYNC", "COMMAND_LONG", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED",
                    "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "MISSION_COUNT", "MISSION_ITEM_INT",
                    "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_CLEAR_ALL",
                    "MISSION_SET_CURRENT", "MISSION_ACK"]
LINK_MESSAGES = ["HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "EXTENDED_SYS_STATE", "BATTERY_STATUS",
                 "SYS_STATUS", "STATUSTEXT", "COMMAND_ACK"]
COMMANDS = [mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_NAV_LAND,
            mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, mav.MAV_CMD_MISSION_START, mav.MAV_CMD_DO_SET_MISSION_CURRENT,
            mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
            mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_GET_MESSAGE_INTERVAL, mav.MAV_CMD_NAV_WAYPOINT]
_INT_RANGE = {"uint8_t": (0, 2**8 - 1), "int8_t": (-2**7, 2**7 - 1), "uint16_t": (0, 2**16 - 1),
              "int16_t": (-2**15, 2**15 - 1), "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1),
              "uint64_t": (0, 2**64 - 1), "int64_t": (-2**63, 2**63 - 1)}
_SPECIAL = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1.0, -1.0, 1e38, -1e38, 21196.0, 6.0, 4.0, 3.0]


def _field(name: str, kind: str, length: int):
    if kind == "char":
        return st.binary(max_size=length)
    if kind in ("float", "double"):
        width = 32 if kind == "float" else 64
        one = st.one_of(st.sampled_from(_SPECIAL), st.floats(width=width))
    else:
        lo, hi = _INT_RANGE[kind]
        one = st.integers(lo, hi)
        if name in ("target_system", "target_component"):
            one = st.one_of(st.just(1), st.just(1), st.just(0), one)  # mostly for us, to reach the handlers
        elif name == "command":
            one = st.one_of(st.sampled_from(COMMANDS), one)
        elif name in ("seq", "count", "mission_type", "landed_state", "param_index", "param_type"):
            one = st.one_of(st.integers(-2, 12).filter(lambda v: lo <= v <= hi), one)
    return st.lists(one, min_size=length, max_size=length) if length else one


def message(name: str):
    """A strategy for message `name` with every field drawn from its whole type range."""
    cls = mav.mavlink_map[getattr(mav, f"MAVLINK_MSG_ID_{name}")]
    fields = [_field(f, kind, cls.array_lengths[cls.ordered_fieldnames.index(f)])
              for f, kind in zip(cls.fieldnames, cls.fieldtypes)]
    return st.tuples(*fields).map(lambda values: cls(*values))


def _packed(msg, src: tuple[int, int]) -> bytes:
    enc = mav.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    return bytes(msg.pack(enc))


def messages(names: list[str], src):
    """Lists of whole, valid frames of the messages `names`, fields from their whole type range."""
    one = st.tuples(st.one_of(*[message(n) for n in names]), src).map(lambda a: _packed(*a))
    return st.lists(one, min_size=1, max_size=12)


def damaged(names: list[str], src):
    """Lists of random bytes and of valid frames cut short or with one byte flipped (bad CRC)."""
    whole = st.tuples(st.one_of(*[message(n) for n in names]), src).map(lambda a: _packed(*a))
    cut = st.tuples(whole, st.integers(1, 300)).map(lambda a: a[0][: len(a[0]) - 1 - a[1] % (len(a[0]) - 1)])
    flipped = st.tuples(whole, st.integers(0, 10_000), st.integers(1, 255)).map(
        lambda a: a[0][: a[1] % len(a[0])] + bytes([a[0][a[1] % len(a[0])] ^ a[2]]) + a[0][a[1] % len(a[0]) + 1:])
    return st.lists(st.one_of(st.binary(min_size=1, max_size=300), cut, flipped), min_size=1, max_size=12)


class _Vehicle:
    """One simulated PX4 for every example (state carries over, as on a long flight)."""

    def __init__(self):
        self.cfg = load_config("/dev/null")
        self.ground, vend = memory_pipe()
        self.px4 = SimulatedPx4(self.cfg, load_scenario("full_two_ugvs"), vend, seed=1)
        self.t = 0.0

    def feed(self, datagrams: list[bytes]) -> None:
        for d in datagrams:
            self.ground.mav.file.write(d)
            self.t += 0.02
            self.px4.step(self.t)
            TRIED["vehicle"] += 1
        self.ground.poll(self.t)  # what it answered, dropped


class _Link:
    """One ground link in the middle of a survey, fed by a vehicle that is only fuzz."""

    def __init__(self):
        cfg = load_config("/dev/null")
        self.vehicle, ground = memory_pipe()
        self.link = UavLink(cfg, ground)
        cam = CameraFov(cfg.camera.color_hfov_deg, cfg.camera.color_width, cfg.camera.color_height)
        self.link.fly_survey(plan_survey((2.0, 1.5), cfg.uav, cameras=[cam], start_xy=(0.2, 0.2)))
        self.t = 0.0

    def feed(self, datagrams: list[bytes]) -> None:
        for d in datagrams:
            self.vehicle.mav.file.write(d)
            self.t += 0.02
            self.link.update(self.t)
            TRIED["link"] += 1
        self.vehicle.poll(self.t)


_V: list[_Vehicle] = []
_L: list[_Link] = []


def _vehicle() -> _Vehicle:
    if not _V:
        _V.append(_Vehicle())
    return _V[0]


def _link() -> _Link:
    if not _L:
        _L.append(_Link())
    return _L[0]


_GCS = st.one_of(st.just((245, 190)), st.just((255, 0)), st.tuples(st.integers(0, 255), st.integers(0, 255)))
_VEHICLE_SRC = st.one_of(st.just((1, 1)), st.just((1, 1)), st.tuples(st.integers(0, 255), st.integers(0, 255)))


def _vehicle_sane(px4) -> None:
    assert px4.rx_errors == 0
    assert np.all(np.isfinite(px4.p)) and np.all(np.isfinite(px4.v)) and math.isfinite(px4.yaw)


def _link_sane(link) -> None:
    assert link.rx_errors == 0
    p = link.telemetry.position_enu
    assert np.all(np.isfinite(p)) or np.all(np.isnan(p))  # NaN only before any pose was believed
    assert np.all(np.isfinite(link.telemetry.velocity_enu))


@FUZZ
@given(messages(VEHICLE_MESSAGES, _GCS))
def test_vehicle_survives_any_message(datagrams):
    _vehicle().feed(datagrams)
    _vehicle_sane(_vehicle().px4)


@FUZZ
@given(damaged(VEHICLE_MESSAGES, _GCS))
def test_vehicle_survives_random_bytes_and_damaged_frames(datagrams):
    _vehicle().feed(datagrams)
    _vehicle_sane(_vehicle().px4)


@FUZZ
@given(messages(LINK_MESSAGES, _VEHICLE_SRC))
def test_ground_link_survives_any_message(datagrams):
    _link().feed(datagrams)
    _link_sane(_link().link)


@FUZZ
@given(damaged(LINK_MESSAGES, _VEHICLE_SRC))
def test_ground_link_survives_random_bytes_and_damaged_frames(datagrams):
    _link().feed(datagrams)
    _link_sane(_link().link)


def test_both_sides_still_answer_after_the_fuzz():
    v = _vehicle()
    v.ground.mav.command_long_send(0, 0, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                   0, 0, 0, 0, 0, 0)
    v.t += 0.05
    v.px4.step(v.t)
    assert "AUTOPILOT_VERSION" in {m.get_type() for m in v.ground.poll(v.t)}
    lk = _link()
    lk.t += 1.0
    lk.link.update(lk.t)
    assert "HEARTBEAT" in {m.get_type() for m in lk.vehicle.poll(lk.t)}  # the link still sends
    print(f"fuzz inputs: vehicle {TRIED['vehicle']}, ground link {TRIED['link']}; crashes 0")
    assert TRIED["vehicle"] > 3000 and TRIED["link"] > 3000
