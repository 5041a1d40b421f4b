"""PX4 at the MAVLink boundary: its custom modes (px4_custom_mode.h) and the NED/FRD <-> ENU/FLU
conversions, shared by the ground link and the simulated PX4. NED/FRD exist only in app/mavlink
and app/sim/px4.py: LOCAL_POSITION_NED's origin is the map origin; NED x = ENU y, NED y = ENU x,
NED z = -ENU z; body FRD <-> FLU flips y and z.
"""

from __future__ import annotations

import math

import numpy as np

# --- PX4 custom modes (px4_custom_mode.h) ------------------------------------------------------

PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6,
            "STABILIZED": 7, "RATTITUDE": 8}
PX4_SUB_AUTO = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6,
                "FOLLOW_TARGET": 8, "PRECLAND": 9}
_MAIN_NAME = {v: k for k, v in PX4_MAIN.items()}
_SUB_NAME = {v: k for k, v in PX4_SUB_AUTO.items()}


def px4_custom_mode(name: str) -> tuple[int, int]:
    """(main_mode, sub_mode) of a PX4 mode name such as 'OFFBOARD' or 'AUTO.LAND'."""
    main, _, sub = name.partition(".")
    if main not in PX4_MAIN or (sub and (main != "AUTO" or sub not in PX4_SUB_AUTO)):
        raise ValueError(f"mode {name!r}: unknown PX4 mode")
    return PX4_MAIN[main], PX4_SUB_AUTO[sub] if sub else 0


def px4_mode_name(custom_mode: int) -> str:
    """Mode name from HEARTBEAT.custom_mode (main_mode in bits 16-23, sub_mode in 24-31)."""
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    name = _MAIN_NAME.get(main, f"MODE{main}")
    if main == PX4_MAIN["AUTO"]:
        return f"AUTO.{_SUB_NAME.get(sub, sub)}"
    return name


# --- NED/FRD <-> ENU/FLU -----------------------------------------------------------------------

_R_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # its own inverse
_R_FLU_FRD = np.diag([1.0, -1.0, -1.0])  # its own inverse


def enu_to_ned(v) -> np.ndarray:
    """Vector(s) (..., 3) from ENU (map) to NED (PX4 local frame, same origin)."""
    return np.asarray(v, dtype=float) @ _R_NED_ENU.T


def ned_to_enu(v) -> np.ndarray:
    """Vector(s) (..., 3) from NED (PX4 local frame) to ENU (map)."""
    return np.asarray(v, dtype=float) @ _R_NED_ENU  # _R_NED_ENU is symmetric and orthogonal


def length(v: np.ndarray) -> float:
    """Euclidean length of a 1-D float array: np.linalg.norm's own arithmetic (sqrt of v.dot(v)),
    bit for bit, without its argument handling, which cost more than the sum on 3-vectors
    checked every tick (the link's waypoint and plausibility checks)."""
    return math.sqrt(v.dot(v))


def yaw_enu_to_ned(yaw: float) -> float:
    """Heading [rad]: ENU (from +x/east, counter-clockwise) to NED (from north, clockwise)."""
    return float((math.pi / 2 - yaw + math.pi) % (2 * math.pi) - math.pi)


def yaw_ned_to_enu(yaw: float) -> float:
    return yaw_enu_to_ned(yaw)  # the map is an involution


def _euler_zyx_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rz(yaw) @ Ry(pitch) @ Rx(roll), written out (scipy's from_euler('ZYX') per message is slow)."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), \
        math.cos(yaw), math.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def attitude_ned_to_enu(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """3x3 R_map_uav (body FLU in ENU) from PX4 Euler angles (FRD in NED, ZYX) [rad]."""
    return _R_NED_ENU @ _euler_zyx_matrix(roll, pitch, yaw) @ _R_FLU_FRD


def attitude_enu_to_ned(R_map_uav: np.ndarray) -> tuple[float, float, float]:
    """PX4 (roll, pitch, yaw) [rad] of body FRD in NED from R_map_uav (FLU in ENU)."""
    R = _R_NED_ENU @ np.asarray(R_map_uav) @ _R_FLU_FRD
    pitch = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


# --- MAVLink command parameters ------------------------------------------------------------------

def command_int(value: float) -> int | None:
    """A COMMAND_LONG/COMMAND_INT float param holding an integer, or None when it holds none.

    The MAVLink command protocol lets a sender put NaN in a param it does not use (MAVSDK does,
    for every unused one); inf, or a value outside int32, is no integer either. A handler treats
    None as "not given" and answers the command, never raises.
    """
    if not math.isfinite(value) or abs(value) >= 2**31:
        return None
    return int(round(value))


# --- local NED <-> WGS84 (PX4 lib/geo: azimuthal equidistant projection about the EKF origin) ----

EARTH_RADIUS_M = 6371000.0  # CONSTANTS_RADIUS_OF_EARTH in PX4 lib/geo/geo.h


class LocalProjection:
    """PX4's map projection (src/lib/geo/geo.cpp MapProjection) about an origin (lat0, lon0) [deg].

    `project(lat, lon)` -> (north, east) [m]; `reproject(north, east)` -> (lat, lon) [deg]. The
    local frame's origin (LOCAL_POSITION_NED 0, 0) is the origin of the projection.
    """

    def __init__(self, lat0_deg: float, lon0_deg: float):
        self.lat0, self.lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
        self._sin0, self._cos0 = math.sin(self.lat0), math.cos(self.lat0)

    def project(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        lat, dlon = math.radians(lat_deg), math.radians(lon_deg) - self.lon0
        sin_lat, cos_lat, cos_dlon = math.sin(lat), math.cos(lat), math.cos(dlon)
        c = math.acos(max(-1.0, min(1.0, self._sin0 * sin_lat + self._cos0 * cos_lat * cos_dlon)))
        k = c / math.sin(c) if abs(c) > 1e-12 else 1.0
        north = k * (self._cos0 * sin_lat - self._sin0 * cos_lat * cos_dlon) * EARTH_RADIUS_M
        east = k * cos_lat * math.sin(dlon) * EARTH_RADIUS_M
        return north, east

    def reproject(self, north_m: float, east_m: float) -> tuple[float, float]:
        x, y = north_m / EARTH_RADIUS_M, east_m / EARTH_RADIUS_M
        c = math.hypot(x, y)
        if c < 1e-15:
            return math.degrees(self.lat0), math.degrees(self.lon0)
        sin_c, cos_c = math.sin(c), math.cos(c)
        lat = math.asin(cos_c * self._sin0 + x * sin_c * self._cos0 / c)
        lon = self.lon0 + math.atan2(y * sin_c, c * self._cos0 * cos_c - x * self._sin0 * sin_c)
        return math.degrees(lat), math.degrees(lon)
