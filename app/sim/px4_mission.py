"""The MAVLink mission protocol as PX4 serves it (src/modules/mavlink/mavlink_mission.cpp;
https://mavlink.io/en/services/mission.html), for the simulated PX4.

Upload: MISSION_COUNT -> MISSION_REQUEST_INT for each seq (re-sent on timeout) -> MISSION_ITEM_INT
-> MISSION_ACK. Download: MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT ->
MISSION_ITEM_INT -> the ground's MISSION_ACK. MISSION_CLEAR_ALL and MISSION_SET_CURRENT. A bad
item ends the transfer with a MISSION_ACK naming the fault and leaves the stored mission as it
was. Only the plan (mission_type MISSION) holds items; fence and rally plans are empty and
accept only being cleared (PX4 has them; this vehicle does not fly them).
Executing the mission (AUTO.MISSION) is the vehicle's: :func:`item_target` gives each item's
local position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from app.mavlink.px4 import LocalProjection
from app.mavlink.transport import mavlink2 as mav

MAX_ITEMS = 500  # PX4's dataman holds far more; a bound keeps a hostile count from costing memory
_RETRY_S = 1.0  # vehicle time before a MISSION_REQUEST_INT is sent again
_RETRIES = 10

# the items this multicopter flies, and the DO_ items it accepts and skips (no camera, no gimbal)
NAV_COMMANDS = (mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_CMD_NAV_LOITER_TIME, mav.MAV_CMD_NAV_TAKEOFF,
                mav.MAV_CMD_NAV_LAND, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, mav.MAV_CMD_NAV_LOITER_UNLIM)
SKIPPED_COMMANDS = (mav.MAV_CMD_DO_CHANGE_SPEED, mav.MAV_CMD_NAV_DELAY, mav.MAV_CMD_DO_DIGICAM_CONTROL,
                    mav.MAV_CMD_DO_SET_CAM_TRIGG_DIST, mav.MAV_CMD_DO_MOUNT_CONTROL,
                    mav.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, mav.MAV_CMD_IMAGE_START_CAPTURE,
                    mav.MAV_CMD_IMAGE_STOP_CAPTURE, mav.MAV_CMD_VIDEO_START_CAPTURE, mav.MAV_CMD_VIDEO_STOP_CAPTURE,
                    mav.MAV_CMD_DO_SET_ROI_NONE, mav.MAV_CMD_DO_SET_ROI_LOCATION)
_GLOBAL_FRAMES = (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT)
_RELATIVE_FRAMES = (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)


@dataclass(frozen=True)
class MissionItem:
    command: int
    frame: int
    params: tuple[float, float, float, float]
    x: int  # latitude [deg * 1e7]
    y: int  # longitude [deg * 1e7]
    z: float  # altitude [m], AMSL or above home as `frame` says
    autocontinue: int = 1


def check_item(m) -> int:
    """MAV_MISSION_RESULT for one MISSION_ITEM_INT (ACCEPTED when this vehicle can fly it)."""
    if m.command not in NAV_COMMANDS + SKIPPED_COMMANDS:
        return mav.MAV_MISSION_UNSUPPORTED
    if m.command in SKIPPED_COMMANDS or m.command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        return mav.MAV_MISSION_ACCEPTED  # no position in them: any frame (MAVSDK sends MAV_FRAME_MISSION)
    if m.frame not in _GLOBAL_FRAMES + _RELATIVE_FRAMES:
        return mav.MAV_MISSION_UNSUPPORTED_FRAME  # PX4 flies no mission in a local frame
    if abs(m.x) > 900_000_000:
        return mav.MAV_MISSION_INVALID_PARAM5_X
    if abs(m.y) > 1_800_000_000:
        return mav.MAV_MISSION_INVALID_PARAM6_Y
    if not math.isfinite(m.z) and m.command != mav.MAV_CMD_NAV_LAND:
        return mav.MAV_MISSION_INVALID_PARAM7
    if any(math.isinf(p) for p in (m.param1, m.param2, m.param3, m.param4)):
        return mav.MAV_MISSION_INVALID_PARAM1
    return mav.MAV_MISSION_ACCEPTED


def item_target(item: MissionItem, proj: LocalProjection, *, origin_alt_m: float, home_enu, here_enu):
    """ENU target [m] (map frame) of a navigation item; lat = lon = 0 means "where the vehicle is"
    (PX4 takes off and lands in place then), a NaN altitude keeps the current one."""
    if item.x == 0 and item.y == 0:
        east, north = float(here_enu[0]), float(here_enu[1])
    else:
        north, east = proj.project(item.x * 1e-7, item.y * 1e-7)
    if not math.isfinite(item.z):
        up = float(here_enu[2])
    elif item.frame in _RELATIVE_FRAMES:
        up = float(home_enu[2]) + item.z
    else:
        up = item.z - origin_alt_m
    return east, north, up


class MissionServer:
    """The vehicle's side of the mission protocol on `px4.end`; `items` is the stored plan."""

    def __init__(self, px4):
        self.px4 = px4
        self.items: list[MissionItem] = []
        self.current = 0
        self._rx: list[MissionItem] | None = None  # an upload in progress
        self._rx_count = 0
        self._rx_peer = (0, 0)
        self._rx_sent = 0.0
        self._rx_tries = 0
        self.changed = 0  # counts stored plans, so that the vehicle notices a new one

    def handle(self, m) -> bool:
        """Serve one message if it is part of the mission protocol; True if it was."""
        kind = m.get_type()
        handler = {"MISSION_COUNT": self._count, "MISSION_ITEM_INT": self._item,
                   "MISSION_REQUEST_LIST": self._request_list, "MISSION_REQUEST_INT": self._request,
                   "MISSION_REQUEST": self._request, "MISSION_CLEAR_ALL": self._clear,
                   "MISSION_SET_CURRENT": self._set_current, "MISSION_ACK": lambda _m: None}.get(kind)
        if handler is None:
            return False
        if m.target_system in (0, self.px4.cfg.sys_id):
            handler(m)
        return True

    def tick(self, now_s: float) -> None:
        """Ask again for the item an upload waits for; give up after _RETRIES."""
        if self._rx is None or now_s - self._rx_sent < _RETRY_S:
            return
        if self._rx_tries >= _RETRIES:
            self._ack(self._rx_peer, mav.MAV_MISSION_OPERATION_CANCELLED)
            self._rx = None
            return
        self._ask(len(self._rx))

    def set_current(self, seq: int) -> bool:
        if not 0 <= seq < max(1, len(self.items)):
            return False
        self.current = seq
        self.px4.send_mission_current()
        return True

    # --- protocol ----------------------------------------------------------------------------

    def _peer(self, m) -> tuple[int, int]:
        return m.get_srcSystem(), m.get_srcComponent()

    def _ack(self, peer, result: int, mission_type: int = mav.MAV_MISSION_TYPE_MISSION) -> None:
        self.px4.end.mav.mission_ack_send(peer[0], peer[1], result, mission_type)

    def _ask(self, seq: int) -> None:
        self._rx_sent, self._rx_tries = self.px4.now_s, self._rx_tries + 1
        self.px4.end.mav.mission_request_int_send(*self._rx_peer, seq, mav.MAV_MISSION_TYPE_MISSION)

    def _count(self, m) -> None:
        peer, kind = self._peer(m), m.mission_type
        if kind != mav.MAV_MISSION_TYPE_MISSION:
            ok = kind in (mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY) and m.count == 0
            self._ack(peer, mav.MAV_MISSION_ACCEPTED if ok else mav.MAV_MISSION_UNSUPPORTED, kind)
            return
        if m.count == 0:
            self._store([])
            self._ack(peer, mav.MAV_MISSION_ACCEPTED)
            return
        if m.count > MAX_ITEMS:
            self._ack(peer, mav.MAV_MISSION_NO_SPACE)
            return
        self._rx, self._rx_count, self._rx_peer, self._rx_tries = [], int(m.count), peer, 0
        self._ask(0)

    def _item(self, m) -> None:
        peer = self._peer(m)
        if self._rx is None or peer != self._rx_peer or m.mission_type != mav.MAV_MISSION_TYPE_MISSION:
            self._ack(peer, mav.MAV_MISSION_ERROR, m.mission_type)  # no upload of ours in progress
            return
        if m.seq != len(self._rx):
            if m.seq > len(self._rx):
                self._ask(len(self._rx))  # PX4 asks again for the item it wants
            return  # a duplicate of an item we have
        result = check_item(m)
        if result != mav.MAV_MISSION_ACCEPTED:
            self._rx = None  # the stored plan stays as it was
            self.px4.statustext(mav.MAV_SEVERITY_ERROR, f"Mission item {m.seq}: command {m.command} "
                                                        f"frame {m.frame} refused ({result})")
            self._ack(peer, result)
            return
        self._rx.append(MissionItem(int(m.command), int(m.frame), (m.param1, m.param2, m.param3, m.param4),
                                    int(m.x), int(m.y), float(m.z), int(m.autocontinue)))
        self._rx_tries = 0
        if len(self._rx) < self._rx_count:
            self._ask(len(self._rx))
            return
        self._store(self._rx)
        self._rx = None
        self._ack(peer, mav.MAV_MISSION_ACCEPTED)

    def _store(self, items: list[MissionItem]) -> None:
        self.items = list(items)
        self.current = 0
        self.changed += 1
        self.px4.send_mission_current()

    def _request_list(self, m) -> None:
        count = len(self.items) if m.mission_type == mav.MAV_MISSION_TYPE_MISSION else 0
        self.px4.end.mav.mission_count_send(*self._peer(m), count, m.mission_type)

    def _request(self, m) -> None:
        if m.mission_type != mav.MAV_MISSION_TYPE_MISSION or not 0 <= m.seq < len(self.items):
            self._ack(self._peer(m), mav.MAV_MISSION_INVALID_SEQUENCE, m.mission_type)
            return
        it = self.items[m.seq]
        self.px4.end.mav.mission_item_int_send(*self._peer(m), m.seq, it.frame, it.command,
                                               int(m.seq == self.current), it.autocontinue, *it.params,
                                               it.x, it.y, it.z, mav.MAV_MISSION_TYPE_MISSION)

    def _clear(self, m) -> None:
        if m.mission_type == mav.MAV_MISSION_TYPE_MISSION or m.mission_type == mav.MAV_MISSION_TYPE_ALL:
            self._store([])
        self._ack(self._peer(m), mav.MAV_MISSION_ACCEPTED, m.mission_type)

    def _set_current(self, m) -> None:
        if not self.set_current(m.seq):
            self.px4.statustext(mav.MAV_SEVERITY_ERROR, f"Mission: item {m.seq} does not exist")
