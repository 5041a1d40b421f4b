"""The ground's side of the MAVLink mission protocol (https://mavlink.io/en/services/mission.html),
and the survey plan as a PX4 mission.

:func:`survey_items` turns a :class:`pipeline.survey.SurveyPlan` into mission items: a take-off
to the survey height, then for each waypoint its speed (DO_CHANGE_SPEED) and a NAV_WAYPOINT
(acceptance radius = the waypoint tolerance, yaw = the plan's heading), then NAV_LAND. Positions
are WGS84 about the vehicle's EKF origin (GPS_GLOBAL_ORIGIN), PX4's own projection
(app/mavlink/px4.py LocalProjection), so the vehicle flies the same map points as in offboard.

:class:`MissionUpload` is the upload as a non-blocking step: MISSION_COUNT, then each item the
vehicle asks for with MISSION_REQUEST_INT, until its MISSION_ACK; MISSION_COUNT is sent again
when the vehicle stays silent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.mavlink.px4 import LocalProjection, enu_to_ned, yaw_enu_to_ned
from app.mavlink.transport import mavlink2 as mav

_RESULTS = {k: e.name.removeprefix("MAV_MISSION_") for k, e in mav.enums["MAV_MISSION_RESULT"].items()}


@dataclass(frozen=True)
class Item:
    command: int
    frame: int
    params: tuple[float, float, float, float]
    x: int = 0  # latitude [deg * 1e7]
    y: int = 0  # longitude [deg * 1e7]
    z: float = math.nan  # altitude above home [m]


def survey_items(plan, origin: LocalProjection, *, home_z_m: float, tolerance_m: float) -> tuple[list[Item], list[int]]:
    """Mission items for `plan` and, for each plan waypoint, the seq of its NAV_WAYPOINT."""
    rel = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    yaw_deg = math.degrees(yaw_enu_to_ned(plan.yaw_rad)) % 360.0
    items = [Item(mav.MAV_CMD_NAV_TAKEOFF, rel, (0.0, 0.0, 0.0, yaw_deg), z=plan.height_m)]
    seqs = []
    for p, speed in zip(plan.waypoints, plan.speed):
        items.append(Item(mav.MAV_CMD_DO_CHANGE_SPEED, mav.MAV_FRAME_MISSION, (1.0, float(speed), -1.0, 0.0)))
        north, east, _ = enu_to_ned(p)
        lat, lon = origin.reproject(north, east)
        seqs.append(len(items))
        items.append(Item(mav.MAV_CMD_NAV_WAYPOINT, rel, (0.0, tolerance_m, 0.0, yaw_deg),
                          int(round(lat * 1e7)), int(round(lon * 1e7)), float(p[2] - home_z_m)))
    items.append(Item(mav.MAV_CMD_NAV_LAND, rel, (0.0, 0.0, 0.0, yaw_deg)))  # where it is: the last waypoint
    return items, seqs


class MissionUpload:
    """One upload to (`system`, `component`) through `end`; `result` is None while in progress,
    then "ACCEPTED" or the vehicle's (or our) reason for failing."""

    def __init__(self, end, items: list[Item], system: int, component: int, *, timeout_s: float, retries: int):
        self.end, self.items, self.target = end, items, (system, component)
        self.timeout_s, self.retries = timeout_s, retries
        self.result: str | None = None
        self._sent_at = -math.inf
        self._tries = 0
        self._asked = False  # the vehicle has asked for an item: it got our MISSION_COUNT

    def tick(self, now_s: float) -> None:
        if self.result is not None or now_s - self._sent_at < self.timeout_s:
            return
        if self._tries > self.retries:
            self.result = "no answer to the upload"
            return
        if not self._asked:
            self.end.mav.mission_count_send(*self.target, len(self.items), mav.MAV_MISSION_TYPE_MISSION)
        self._tries += 1
        self._sent_at = now_s

    def handle(self, msg, now_s: float) -> bool:
        """Serve a MISSION_REQUEST(_INT) or take the MISSION_ACK; True if `msg` was for us."""
        kind = msg.get_type()
        if self.result is not None or kind not in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"):
            return False
        if getattr(msg, "mission_type", 0) != mav.MAV_MISSION_TYPE_MISSION:
            return False
        if kind == "MISSION_ACK":
            self.result = _RESULTS.get(msg.type, str(msg.type))
            return True
        if not 0 <= msg.seq < len(self.items):
            return False
        self._asked, self._sent_at, self._tries = True, now_s, 0
        it = self.items[msg.seq]
        self.end.mav.mission_item_int_send(*self.target, msg.seq, it.frame, it.command, int(msg.seq == 0), 1,
                                           *it.params, it.x, it.y, it.z, mav.MAV_MISSION_TYPE_MISSION)
        return True


def origin_from(msg) -> LocalProjection | None:
    """The EKF origin of a GPS_GLOBAL_ORIGIN, or None when it holds no valid position."""
    lat, lon = msg.latitude * 1e-7, msg.longitude * 1e-7
    if not (abs(lat) <= 90.0 and abs(lon) <= 180.0) or not np.isfinite([lat, lon]).all():
        return None
    return LocalProjection(lat, lon)
