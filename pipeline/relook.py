"""Re-look patterns: a short survey over where a UGV's marker should be, flown when the survey
ended with that UGV short of marker readings (app/mission/relook.py decides when and over what).

A target is a rectangle of the floor: a square centred on the marker's last sighting, the site's
expected area for a UGV never seen, or the part of the area no processed colour frame covered.
Each is flown as a small lawnmower (pipeline/survey.py's planner on that rectangle, with at least
`lanes` lanes so that the marker passes under the camera more than once), one after the other
from where the UAV is, then back above the take-off point. Where the colour camera looked is kept
as a coarse grid of the area (`Coverage`): a marker can have been missed only where no frame
looked.

Frames: `map` ENU, metres; the floor is z = 0.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from pipeline.params import param
from pipeline.survey import CameraFov, SurveyParams, SurveyPlan, plan_survey
from pipeline.survey import leg_time  # the survey's own rest-to-rest leg model

Box = tuple[float, float, float, float]  # x0, y0, x1, y1 [m] in map


@dataclass(frozen=True)
class RelookParams:
    max_flights: int = param(2, lo=0, hi=10,
                             doc="re-look flights after a survey that left a UGV short of marker readings, "
                                 "before the mission fails (0: it fails at once)")
    min_battery_pct: float = param(35.0, unit="%", lo=0.0, hi=100.0,
                                   doc="a re-look is flown only if the battery is predicted to hold at least this "
                                       "at its end (from the drain measured during the flights so far)")
    box_m: float = param(1.2, unit="m", lo=0.2, hi=20.0,
                         doc="side of the square flown over a marker's last sighting")
    lanes: int = param(2, lo=1, hi=20, doc="fewest lanes over each re-look square")
    cell_m: float = param(0.5, unit="m", lo=0.1, hi=10.0,
                          doc="cells of the colour camera's coverage: a marker never seen (and no expected area "
                              "in the site file) is looked for over the cells no processed frame covered")


@dataclass(frozen=True)
class RelookTarget:
    """One rectangle to look at again, for whom and why there."""

    ugv: str  # the UGV (or UGVs, comma-separated) it is flown for
    box: Box
    why: str  # "last seen at (x, y)", "the site's expected area", "the cells no frame covered"


def square_at(xy, side_m: float, area: tuple[float, float], margin_m: float) -> Box:
    """The square of `side_m` centred on `xy`, moved (not shrunk) to lie inside the area less
    `margin_m`; clipped only where the area itself is narrower."""
    lo = np.array([margin_m, margin_m])
    hi = np.asarray(area, float) - margin_m
    half = np.minimum(side_m / 2, (hi - lo) / 2)
    c = np.clip(np.asarray(xy, float), lo + half, hi - half)
    return (float(c[0] - half[0]), float(c[1] - half[1]), float(c[0] + half[0]), float(c[1] + half[1]))


def clipped(box: Box, area: tuple[float, float], margin_m: float) -> Box | None:
    """`box` inside the area less `margin_m` (None when nothing of it is)."""
    x0, y0 = max(box[0], margin_m), max(box[1], margin_m)
    x1, y1 = min(box[2], area[0] - margin_m), min(box[3], area[1] - margin_m)
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


def plan_relook(targets: list[RelookTarget], params: SurveyParams, *, lanes: int, cameras: list[CameraFov],
                start_xy, home_xy, accel_mps2: float = 2.0, climb_speed_mps: float = 1.0,
                descent_speed_mps: float = 0.5) -> SurveyPlan:
    """One flight over every target at the survey height and speeds, from `start_xy` (where the
    UAV takes off) and back above `home_xy`, each next target the nearest to where the last one
    ended (the transits cost more than the squares). Lane numbers run on across targets."""
    if not targets:
        raise ValueError("targets: at least one rectangle to look at")
    # lanes out to the rectangle's edge: it is not a wall, and its edge is already inside the area's margin
    sub = dataclasses.replace(params, min_lanes=lanes, return_to_start=False, margin_m=0.0)
    here = np.asarray(start_xy, float)[:2]
    xy: list[np.ndarray] = []
    lane: list[np.ndarray] = []
    speed: list[np.ndarray] = []
    yaw = None
    left = list(targets)
    while left:
        t = min(left, key=lambda b: math.hypot((b.box[0] + b.box[2]) / 2 - here[0], (b.box[1] + b.box[3]) / 2 - here[1]))
        left.remove(t)
        x0, y0, x1, y1 = t.box
        p = plan_survey([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], sub, cameras=cameras, start_xy=here)
        yaw = p.yaw_rad if yaw is None else yaw
        xy.append(p.waypoints[:, :2])
        lane.append(p.lane + (lane[-1].max() + 1 if lane else 0))
        speed.append(p.speed)
        here = p.waypoints[-1, :2]
    home = np.asarray(home_xy, float)[:2]
    xy.append(home[None])
    lane.append(np.array([-1]))
    speed.append(np.array([params.transit_speed_mps]))
    path = np.vstack(xy)
    speeds = np.concatenate(speed)
    h = params.height_m
    start = np.asarray(start_xy, float)[:2]
    dists = np.linalg.norm(np.diff(np.vstack([start, path]), axis=0), axis=1)
    t_s = sum(leg_time(float(d), float(v), accel_mps2) for d, v in zip(dists, speeds))
    t_s += leg_time(h, climb_speed_mps, accel_mps2) + h / descent_speed_mps
    n_lanes = int(max(int(lane[-2].max()) + 1, 1))
    return SurveyPlan(waypoints=np.column_stack([path, np.full(len(path), h)]), lane=np.concatenate(lane),
                      speed=speeds, start=np.array([start[0], start[1], 0.0]), yaw_rad=float(yaw or 0.0),
                      n_lanes=n_lanes, spacing_m=0.0,
                      footprint_m=(min(c.footprint(h)[0] for c in cameras), min(c.footprint(h)[1] for c in cameras)),
                      length_m=float(dists.sum()) + 2 * h, duration_s=float(t_s))


def ground_footprint(T_map_camera: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray | None:
    """(4, 2) [m] the image's corners on the floor (z = 0) in map, or None when a corner's ray
    does not reach the floor (the camera tilted up to the horizon, or below the floor)."""
    corners = np.array([[0, 0, 1], [width, 0, 1], [width, height, 1], [0, height, 1]], float)
    rays = (T_map_camera[:3, :3] @ (np.linalg.inv(K) @ corners.T)).T
    origin = T_map_camera[:3, 3]
    if origin[2] <= 0 or np.any(rays[:, 2] >= -1e-9):
        return None
    s = -origin[2] / rays[:, 2]
    return origin[:2] + rays[:, :2] * s[:, None]


class Coverage:
    """Which cells of the area some processed colour frame covered wholly enough to read a marker
    in them: a cell counts when its centre lies inside the frame's floor footprint shrunk by
    `inset_m` (half a marker board, so that a marker there was wholly in the image)."""

    def __init__(self, area: tuple[float, float], cell_m: float, inset_m: float):
        self.cell_m = float(cell_m)
        self.shape = (max(1, math.ceil(area[1] / cell_m)), max(1, math.ceil(area[0] / cell_m)))  # rows along y
        self.area = (float(area[0]), float(area[1]))
        self.inset_m = float(inset_m)
        self.seen = np.zeros(self.shape, bool)
        ys = (np.arange(self.shape[0]) + 0.5) * cell_m
        xs = (np.arange(self.shape[1]) + 0.5) * cell_m
        gx, gy = np.meshgrid(xs, ys)
        self._centres = np.column_stack([gx.ravel(), gy.ravel()])

    def add(self, footprint: np.ndarray) -> None:
        """Mark the cells a frame's floor footprint (4, 2), convex, covered."""
        c = footprint.mean(axis=0)
        quad = c + (footprint - c) * _shrink(footprint, self.inset_m)
        r0, r1, c0, c1 = 0, self.shape[0], 0, self.shape[1]
        if _strictly_convex(quad):
            # then the cells inside are in its bounding box: only those (and one more each way)
            # are tested, not every cell of the area per frame (1.5 % of a headless mission);
            # each tested cell's arithmetic is as before. A degenerate quad (a footprint shrunk
            # to a point) is tested against every cell, as it always was
            cm = self.cell_m
            (x0, y0), (x1, y1) = quad.min(axis=0), quad.max(axis=0)
            c0, c1 = max(0, math.floor(x0 / cm - 0.5)), min(self.shape[1], math.ceil(x1 / cm - 0.5) + 1)
            r0, r1 = max(0, math.floor(y0 / cm - 0.5)), min(self.shape[0], math.ceil(y1 / cm - 0.5) + 1)
            if c0 >= c1 or r0 >= r1:
                return
        centres = self._centres.reshape(self.shape + (2,))[r0:r1, c0:c1]
        inside = np.ones(centres.shape[:2], bool)
        for a, b in zip(quad, np.roll(quad, -1, axis=0)):
            e = b - a
            cross = e[0] * (centres[..., 1] - a[1]) - e[1] * (centres[..., 0] - a[0])
            inside &= cross * _orientation(quad) >= 0
        self.seen[r0:r1, c0:c1] |= inside

    def unseen_box(self) -> Box | None:
        """The rectangle around every cell no frame covered (None: every cell was covered)."""
        rows, cols = np.nonzero(~self.seen)
        if not len(rows):
            return None
        cm = self.cell_m
        return (float(cols.min() * cm), float(rows.min() * cm), float(min((cols.max() + 1) * cm, self.area[0])),
                float(min((rows.max() + 1) * cm, self.area[1])))


def _strictly_convex(quad: np.ndarray) -> bool:
    """Every corner of the finite polygon turns the same way, none straight on or back."""
    if not np.all(np.isfinite(quad)):
        return False
    e = np.roll(quad, -1, axis=0) - quad
    turns = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
    return bool(np.all(turns > 0) or np.all(turns < 0))


def _orientation(quad: np.ndarray) -> float:
    """+1 for a counter-clockwise polygon, -1 for a clockwise one (the image flips the corners' order)."""
    x, y = quad[:, 0], quad[:, 1]
    return 1.0 if float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)) >= 0 else -1.0


def _shrink(quad: np.ndarray, inset_m: float) -> float:
    """Scale about the centre that moves the footprint's nearest edge in by about `inset_m`."""
    c = quad.mean(axis=0)
    d = []
    for a, b in zip(quad, np.roll(quad, -1, axis=0)):
        e = b - a
        d.append(abs(e[0] * (c[1] - a[1]) - e[1] * (c[0] - a[0])) / max(float(np.hypot(*e)), 1e-9))
    near = min(d)
    return max(0.0, (near - inset_m) / near) if near > 0 else 0.0
