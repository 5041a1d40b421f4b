"""Boustrophedon (lawnmower) survey planning over the arena or a polygon.

Lanes run along the area's longer side (of its minimum-area bounding rectangle for a polygon);
their spacing comes from the narrowest camera footprint across the lanes at the flight height
and the lane overlap, so every camera (colour for the markers, depth for the obstacles) sees the
whole floor. The UAV keeps one heading for the whole survey, body x along the lanes, so the
images' wide axis spans across the lanes. Lane ends are inset by half the along-track footprint
so the footprint's leading edge just reaches the boundary. The path starts and ends above the
take-off point; the duration assumes a stop at every waypoint with the acceleration limit.

A plan longer than one battery is split into sorties (`split_sorties`): consecutive lanes, each
sortie a whole flight from the take-off point (climb, transit, its lanes, the way home, landing)
whose estimated time fits the battery's endurance (`endurance_s`). `fit_hints` says what would
make the whole survey fit one battery (a higher flight, a faster one, a smaller area).

Frames: `map` ENU, metres; waypoints are (x, y, z) with z the height above the floor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import cast

import numpy as np
from scipy.spatial import ConvexHull

from pipeline.params import ParamError, param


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
    # the watch (issue 24): after the survey the UAV flies over the UGVs whose pose is least certain
    # during the exploration (pipeline/watch.py plans each look, app/mission/watch.py flies it)
    watch: bool = param(False, doc="keep watch during the exploration: take off again after the survey, hover "
                                   "over the least certain UGV, re-sight its marker and fuse the fix")
    watch_height_m: float = param(1.25, unit="m", lo=0.3, hi=10.0,
                                  doc="lowest look height; higher only as far as the 2-sigma ellipse needs to fit the "
                                      "colour camera's footprint")
    # a look high above the survey height sees its marker through a larger angular error (mount,
    # attitude bias): at 2.5 m the fixes of "field" realism were 8-9 cm off, at 1.25 m about 6
    watch_max_height_m: float = param(1.5, unit="m", lo=0.3, hi=10.0,
                                      doc="highest look height (the angular errors and the marker's pixels grow with it)")
    watch_hover_s: float = param(3.0, unit="s", lo=0.5, hi=120.0, doc="hover over a UGV per look, for its readings")
    watch_reserve_pct: float = param(30.0, unit="%", lo=5.0, hi=95.0,
                                     doc="battery kept for the way home: no look whose flight and return would cross "
                                         "it; the UAV lands at home instead (PX4's BAT_LOW_THR failsafe still acts)")
    # the survey's own 1-sigma (fusion.initial_sigma_m): a UGV is worth a look once its belief is any
    # less certain than the survey left it. At 3 cm, with the fitted fusion alphas, the first fix came
    # 5.5 s later and the mean error over the exploration was 0.90x the unwatched one, not 0.84x
    # (bench/watch.py, 20 arenas)
    watch_min_sigma_m: float = param(0.02, unit="m", lo=0.0, hi=5.0,
                                     doc="a UGV is worth a look only when its position's 1-sigma (major axis) reaches this")
    watch_fix_period_s: float = param(0.5, unit="s", lo=0.0, hi=60.0,
                                      doc="least time between two fixes of one UGV: successive frames share the "
                                          "attitude error, fusing each would be overconfident")
    watch_fix_sigma_m: float = param(0.02, unit="m", lo=0.001, hi=1.0,
                                     doc="floor of a fix's position 1-sigma (the survey's spread hides the biases)")
    watch_fix_sigma_deg: float = param(2.0, unit="deg", lo=0.01, hi=45.0, doc="floor of a fix's yaw 1-sigma")

    def __post_init__(self):
        if self.watch and self.survey_mode == "mission":
            raise ParamError("uav.watch", self.watch, "needs uav.survey_mode = 'offboard' (a PX4 mission ends "
                                                      "in its landing: no hover to take the next look from)")
        if self.watch_max_height_m < self.watch_height_m:
            raise ParamError("uav.watch_max_height_m", self.watch_max_height_m,
                             f"must be at least uav.watch_height_m = {self.watch_height_m}")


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
class FlightLimits:
    """The vehicle's limits the duration estimate uses (PX4's MPC_ACC_HOR, MPC_Z_VEL_MAX_UP,
    MPC_LAND_SPEED)."""

    accel_mps2: float = 2.0
    climb_speed_mps: float = 1.0
    descent_speed_mps: float = 0.5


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
    limits: FlightLimits = FlightLimits()  # what duration_s was estimated with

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


def leg_time(d: float, v: float, a: float) -> float:
    """Rest-to-rest time [s] over `d` [m] with speed limit `v` and acceleration `a` (trapezoid)."""
    if d <= 0:
        return 0.0
    if d >= v * v / a:
        return d / v + v / a
    return 2 * math.sqrt(d / a)


def _flight_time(start: np.ndarray, xy: np.ndarray, speeds, height_m: float,
                 limits: FlightLimits) -> tuple[float, float]:
    """(horizontal length [m], duration [s]) of a flight: climb at `start`, rest-to-rest legs
    through `xy` at `speeds`, descent where the last leg ends."""
    dists = np.linalg.norm(np.diff(np.vstack([start, xy]), axis=0), axis=1)
    t = sum(leg_time(float(d), float(v), limits.accel_mps2) for d, v in zip(dists, speeds))
    t += leg_time(height_m, limits.climb_speed_mps, limits.accel_mps2) + height_m / limits.descent_speed_mps
    return float(dists.sum()), float(t)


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

    limits = FlightLimits(accel_mps2, climb_speed_mps, descent_speed_mps)
    horizontal, t = _flight_time(start, xy, speeds, h, limits)
    return SurveyPlan(waypoints=waypoints, lane=np.asarray(lane_ids, dtype=int),
                      speed=np.asarray(speeds, dtype=float),
                      start=np.array([start[0], start[1], 0.0]), yaw_rad=float(axis),
                      n_lanes=len(lanes), spacing_m=spacing, footprint_m=(across, along),
                      length_m=horizontal + 2 * h, duration_s=t, limits=limits)


# --- the battery: sorties and what would make a survey fit one ------------------------------------

THESIS_MAX_HEIGHT_M = 2.5  # the thesis measured localization up to 2.5 m (under 10 cm there, Fig. 4.4)


@dataclass(frozen=True)
class Sortie:
    """One flight of a survey split by the battery: from the take-off point over `lanes` (the
    whole plan's lane indices, from 0) and home again; `plan` is that flight (its `lane` keeps
    the whole plan's indices)."""

    number: int  # from 1
    lanes: tuple[int, ...]
    plan: SurveyPlan


class SortieError(ValueError):
    """No split into sorties exists: a lane alone needs more than a battery gives."""


def endurance_s(charge_pct: float, drain_pct_s: float, reserve_pct: float) -> float:
    """Flight time [s] from `charge_pct` down to `reserve_pct` at `drain_pct_s` [%/s] (0 when the
    charge is at or under the reserve)."""
    if not drain_pct_s > 0:
        raise ValueError(f"drain_pct_s = {drain_pct_s}: must be > 0")
    return max(0.0, (charge_pct - reserve_pct) / drain_pct_s)


def _lane_order(plan: SurveyPlan) -> list[int]:
    """The plan's lane indices in the order they are flown."""
    seen: list[int] = []
    for k in plan.lane.tolist():
        if k >= 0 and (not seen or seen[-1] != k):
            seen.append(int(k))
    return seen


def sortie_plan(plan: SurveyPlan, lanes: list[int]) -> SurveyPlan:
    """The flight from the take-off point over `lanes` of `plan` (consecutive, in flight order)
    and back above the take-off point, with its own length and duration estimate."""
    keep = np.isin(plan.lane, lanes)
    if not keep.any():
        raise ValueError(f"lanes {lanes}: none is in the plan (lanes 0..{plan.n_lanes - 1})")
    transit = float(plan.speed[0])  # every lane is reached at the transit speed
    start = plan.start[:2]
    xy = np.vstack([plan.waypoints[keep, :2], start])
    speeds = np.append(plan.speed[keep], transit)
    h = plan.height_m
    horizontal, t = _flight_time(start, xy, speeds, h, plan.limits)
    return SurveyPlan(waypoints=np.column_stack([xy, np.full(len(xy), h)]),
                      lane=np.append(plan.lane[keep], -1), speed=speeds, start=plan.start.copy(),
                      yaw_rad=plan.yaw_rad, n_lanes=len(lanes), spacing_m=plan.spacing_m,
                      footprint_m=plan.footprint_m, length_m=horizontal + 2 * h, duration_s=t,
                      limits=plan.limits)


def split_sorties(plan: SurveyPlan, first_s: float, full_s: float) -> list[Sortie]:
    """The plan as sorties of consecutive lanes, each estimated to fit its battery: `first_s`
    [s] of flight for the first (the pack in the vehicle now), `full_s` for each after a swap
    (a full pack). The whole plan unchanged as one sortie when it fits `first_s`. Greedy: each
    sortie takes as many lanes as fit, which for lanes flown in order gives the fewest sorties.
    SortieError naming the lane and the times when a lane alone does not fit."""
    order = _lane_order(plan)
    if plan.duration_s <= first_s:
        return [Sortie(1, tuple(order), plan)]
    out: list[Sortie] = []
    i, budget = 0, first_s
    while i < len(order):
        alone = sortie_plan(plan, order[i:i + 1])
        if alone.duration_s > budget:
            which = "the battery in the vehicle" if not out else "a full battery"
            raise SortieError(f"lane {order[i] + 1} alone needs {alone.duration_s:.0f} s of flight, "
                              f"{which} gives {budget:.0f} s")
        j, best = i + 1, alone
        while j < len(order):
            longer = sortie_plan(plan, order[i:j + 1])
            if longer.duration_s > budget:
                break
            j, best = j + 1, longer
        out.append(Sortie(len(out) + 1, tuple(order[i:j]), best))
        i, budget = j, full_s
    return out


@dataclass(frozen=True)
class FitHint:
    """One change that would make the survey fit one battery."""

    kind: str  # height | speed | area
    value: float  # the height [m], the lane speed [m/s] or the share of the area (0..1)
    text: str


def fit_hints(area, params: SurveyParams, *, cameras: list[CameraFov], start_xy, budget_s: float,
              min_readings: int, min_seconds: float, limits: FlightLimits = FlightLimits()) -> list[FitHint]:
    """What would make the survey of `area` fit `budget_s` [s] of flight, each change alone: the
    lowest flight height up to THESIS_MAX_HEIGHT_M that fits (fewer, wider lanes; the pose error
    grows with height), the slowest lane speed that fits while a marker still stays `min_seconds`
    in the colour camera's view (with the colour rate that gives it `min_readings` readings), and
    the share of the area one battery covers. `cameras[0]` is the colour camera."""
    def duration(p: SurveyParams) -> float:
        return plan_survey(area, p, cameras=cameras, start_xy=start_xy, accel_mps2=limits.accel_mps2,
                           climb_speed_mps=limits.climb_speed_mps,
                           descent_speed_mps=limits.descent_speed_mps).duration_s

    hints: list[FitHint] = []
    for h in np.arange(params.height_m + 0.05, THESIS_MAX_HEIGHT_M + 1e-9, 0.05):
        if duration(replace(params, height_m=float(h))) <= budget_s:
            hints.append(FitHint("height", round(float(h), 2),
                                 f"fly at {h:.2f} m (the pose error grows with the height)"))
            break
    along = cameras[0].footprint(params.height_m)[1]
    v_max = along / min_seconds  # faster and a marker leaves the view before the gate's time
    for v in np.arange(params.speed_mps + 0.01, v_max + 1e-9, 0.01):
        if duration(replace(params, speed_mps=float(v))) <= budget_s:
            rate = min_readings * v / along
            hints.append(FitHint("speed", round(float(v), 2),
                                 f"fly the lanes at {v:.2f} m/s (a marker stays {along / v:.1f} s in view: the "
                                 f"colour frames must be processed at {rate:.1f} Hz or more for {min_readings} "
                                 "readings)"))
            break
    plan = plan_survey(area, params, cameras=cameras, start_xy=start_xy, accel_mps2=limits.accel_mps2,
                       climb_speed_mps=limits.climb_speed_mps, descent_speed_mps=limits.descent_speed_mps)
    try:
        first = split_sorties(plan, budget_s, budget_s)[0]
    except SortieError:
        return hints
    if len(first.lanes) < plan.n_lanes:
        share = len(first.lanes) / plan.n_lanes
        hints.append(FitHint("area", round(share, 3),
                             f"survey {share:.0%} of the area: one battery flies {len(first.lanes)} of "
                             f"{plan.n_lanes} lanes"))
    return hints
