"""Boustrophedon (lawnmower) survey planning over the arena or a polygon.

Lanes run along the area's longer side (of its minimum-area bounding rectangle for a polygon);
their spacing comes from the narrowest camera footprint across the lanes at the flight height
and the lane overlap, so every camera (colour for the markers, depth for the obstacles) sees the
whole floor. The UAV keeps one heading for the whole survey, body x along the lanes, so the
images' wide axis spans across the lanes. Lane ends are inset by half the along-track footprint
so the footprint's leading edge just reaches the boundary. The path starts and ends above the
take-off point; the duration assumes a stop at every waypoint with the acceleration limit.

Frames: `map` ENU, metres; waypoints are (x, y, z) with z the height above the floor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np
from scipy.spatial import ConvexHull

from pipeline.params import param


@dataclass(frozen=True)
class SurveyParams:
    height_m: float = param(1.25, unit="m", lo=0.3, hi=10.0, doc="survey flight height above the floor")
    speed_mps: float = param(0.10, unit="m/s", lo=0.01, hi=5.0, doc="speed along the survey lanes")
    lane_overlap: float = param(0.3, lo=0.0, hi=0.9, doc="fraction of the footprint shared by lanes")
    transit_speed_mps: float = param(0.20, unit="m/s", lo=0.01, hi=5.0,
                                     doc="speed between lanes and to/from the take-off point")
    waypoint_tolerance_m: float = param(0.05, unit="m", lo=0.005, hi=1.0,
                                        doc="a waypoint is reached within this distance (never by a timer)")
    margin_m: float = param(0.10, unit="m", lo=0.0, hi=5.0,
                            doc="least distance from any waypoint to the area boundary")
    min_lanes: int = param(1, lo=1, hi=100, doc="fewest survey lanes")
    return_to_start: bool = param(True, doc="fly back above the take-off point before landing")
    survey_mode: str = param("offboard", choices=("offboard", "mission"),
                             doc="offboard: the ground link streams setpoints; mission: it uploads the "
                                 "lanes as a PX4 mission and PX4 flies them (survives a lossy radio)")


@dataclass(frozen=True)
class CameraFov:
    """A downward camera: horizontal FOV across the image width, and the image size."""

    hfov_deg: float
    width_px: int
    height_px: int

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2 * math.atan(math.tan(math.radians(self.hfov_deg) / 2)
                                          * self.height_px / self.width_px))

    def footprint(self, height_m: float) -> tuple[float, float]:
        """Ground footprint [m] (across the lanes = image width, along the lanes = image height)."""
        return (2 * height_m * math.tan(math.radians(self.hfov_deg) / 2),
                2 * height_m * math.tan(math.radians(self.vfov_deg) / 2))


@dataclass(frozen=True)
class SurveyPlan:
    """A planned survey.

    waypoints: (N, 3) ENU in `map` [m]; lane: (N,) lane index of each waypoint, -1 for the
    return above the start; speed: (N,) speed [m/s] of the leg that ends at each waypoint.
    The flight starts with a vertical climb at `start` to `height_m` and ends with a landing.
    """

    waypoints: np.ndarray
    lane: np.ndarray
    speed: np.ndarray
    start: np.ndarray  # (3,) take-off point on the floor
    yaw_rad: float  # heading held during the survey (ENU, from +x)
    n_lanes: int
    spacing_m: float  # distance between lane centres
    footprint_m: tuple[float, float]  # narrowest footprint (across, along) [m]
    length_m: float  # climb + horizontal path + descent
    duration_s: float  # estimate, including climb and descent

    @property
    def height_m(self) -> float:
        return float(self.waypoints[0, 2]) if len(self.waypoints) else 0.0


def _as_polygon(area) -> np.ndarray:
    arr = np.asarray(area, dtype=float)
    if arr.shape == (2,):
        w, h = arr
        if w <= 0 or h <= 0:
            raise ValueError(f"area size {arr.tolist()}: must be positive")
        return np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
    if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < 3:
        raise ValueError(f"area of shape {arr.shape}: must be a size (2,) or a polygon (N>=3, 2)")
    return arr


def _lane_axis(poly: np.ndarray) -> float:
    """Angle [rad] of the longer side of the polygon's minimum-area bounding rectangle."""
    hull = poly[ConvexHull(poly).vertices]
    best: tuple[float, float] | None = None
    for i in range(len(hull)):
        e = hull[(i + 1) % len(hull)] - hull[i]
        a = math.atan2(e[1], e[0])
        c, s = math.cos(a), math.sin(a)
        u = hull @ np.array([c, s])
        v = hull @ np.array([-s, c])
        du, dv = np.ptp(u), np.ptp(v)
        area = du * dv
        if best is None or area < best[0] - 1e-9:
            best = (area, a if du >= dv else a + math.pi / 2)
    ang = cast(tuple[float, float], best)[1] % math.pi  # a hull has edges: best is set
    # prefer the map axes when the rectangle is axis-aligned (numerical ties)
    for axis in (0.0, math.pi / 2):
        if abs(ang - axis) < 1e-9:
            return axis
    return ang


def _chord(poly_uv: np.ndarray, v: float) -> tuple[float, float] | None:
    """Extent along u of the polygon on the line v = const (min and max crossing)."""
    us = []
    n = len(poly_uv)
    for i in range(n):
        (u0, v0), (u1, v1) = poly_uv[i], poly_uv[(i + 1) % n]
        if (v0 - v) * (v1 - v) <= 0 and v0 != v1:
            us.append(u0 + (v - v0) * (u1 - u0) / (v1 - v0))
        elif v0 == v1 == v:
            us += [u0, u1]
    return (min(us), max(us)) if us else None


def _leg_time(d: float, v: float, a: float) -> float:
    """Rest-to-rest time [s] over `d` [m] with speed limit `v` and acceleration `a` (trapezoid)."""
    if d <= 0:
        return 0.0
    if d >= v * v / a:
        return d / v + v / a
    return 2 * math.sqrt(d / a)


def plan_survey(area, params: SurveyParams, *, cameras: list[CameraFov], start_xy=(0.0, 0.0),
                accel_mps2: float = 2.0, climb_speed_mps: float = 1.0,
                descent_speed_mps: float = 0.5) -> SurveyPlan:
    """Plan a boustrophedon survey.

    area: the arena size (width_x, height_y) [m] from the map origin, or a polygon (N, 2) in
    `map` (a concave polygon is flown over its extent on each lane line). cameras: every
    downward camera whose footprint must tile the floor. start_xy: take-off point [m].
    accel_mps2 / climb_speed_mps / descent_speed_mps: vehicle limits for the duration estimate.
    """
    if not cameras:
        raise ValueError("cameras: at least one camera footprint is needed to space the lanes")
    poly = _as_polygon(area)
    h = params.height_m
    prints = [c.footprint(h) for c in cameras]
    across = min(p[0] for p in prints)
    along = min(p[1] for p in prints)
    spacing_max = across * (1.0 - params.lane_overlap)

    axis = _lane_axis(poly)
    c, s = math.cos(axis), math.sin(axis)
    to_uv = np.array([[c, s], [-s, c]])  # map xy -> (u along lanes, v across)
    uv = poly @ to_uv.T
    v_lo, v_hi = float(uv[:, 1].min()), float(uv[:, 1].max())
    span = v_hi - v_lo
    # The outer lanes sit the overlap's share of a footprint inside the edge, not half a footprint:
    # a marker near a wall must pass well inside the image, not along its border, to be read.
    edge = min(max(across / 2 * (1.0 - params.lane_overlap), params.margin_m), span / 2)
    lo, hi = v_lo + edge, v_hi - edge
    if span <= across:  # one lane down the middle sees the whole width
        n = params.min_lanes
    else:
        n = max(params.min_lanes, 1 + math.ceil((hi - lo) / spacing_max - 1e-9)) if hi > lo else params.min_lanes
    if n == 1:
        vs = np.array([(v_lo + v_hi) / 2])
    else:
        if hi <= lo:  # more lanes were asked for than the width needs: spread them inside the margins
            lo, hi = v_lo + min(params.margin_m, span / 2), v_hi - min(params.margin_m, span / 2)
        vs = np.linspace(lo, hi, n)
    spacing = float(vs[1] - vs[0]) if n > 1 else 0.0

    start = np.array([float(start_xy[0]), float(start_xy[1])])
    start_uv = to_uv @ start
    if abs(start_uv[1] - vs[-1]) < abs(start_uv[1] - vs[0]):
        vs = vs[::-1]  # begin with the lane nearest the take-off point

    lanes = []
    for v in vs:
        ch = _chord(uv, float(v))
        if ch is None:
            continue
        u0, u1 = ch
        # lanes run out to the margin so the ends of the arena pass under the image centre too
        inset = min(params.margin_m, (u1 - u0) / 2)
        lanes.append((u0 + inset, u1 - inset, float(v)))
    if not lanes:
        raise ValueError("area: no survey lane fits inside it")
    # first lane starts at the end nearest the take-off point; then alternate
    forward = abs(start_uv[0] - lanes[0][0]) <= abs(start_uv[0] - lanes[0][1])
    pts_uv, lane_ids, speeds = [], [], []
    for k, (u0, u1, v) in enumerate(lanes):
        a, b = (u0, u1) if forward else (u1, u0)
        pts_uv += [(a, v), (b, v)]
        lane_ids += [k, k]
        speeds += [params.transit_speed_mps, params.speed_mps]
        forward = not forward
    xy = np.asarray(pts_uv) @ to_uv  # back to map (to_uv is orthonormal)
    if params.return_to_start:
        xy = np.vstack([xy, start])
        lane_ids.append(-1)
        speeds.append(params.transit_speed_mps)
    waypoints = np.column_stack([xy, np.full(len(xy), h)])

    legs = np.diff(np.vstack([start, xy]), axis=0)
    dists = np.linalg.norm(legs, axis=1)
    horizontal = float(dists.sum())
    t = sum(_leg_time(float(d), float(v), accel_mps2) for d, v in zip(dists, speeds))
    t += _leg_time(h, climb_speed_mps, accel_mps2) + h / descent_speed_mps
    return SurveyPlan(waypoints=waypoints, lane=np.asarray(lane_ids, dtype=int),
                      speed=np.asarray(speeds, dtype=float),
                      start=np.array([start[0], start[1], 0.0]), yaw_rad=float(axis),
                      n_lanes=len(lanes), spacing_m=spacing, footprint_m=(across, along),
                      length_m=horizontal + 2 * h,
                      duration_s=float(t))
