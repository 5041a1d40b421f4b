"""Watch planning (issue 24): which UGV the UAV looks at next during the exploration, from where,
at what height, and whether the battery allows it; and a marker reading as a single-frame fix.

A look is a flight above the UGV's believed position at a height whose colour-camera footprint
holds the belief's 2-sigma ellipse (plus half a marker board), between `watch_height_m` and
`watch_max_height_m`, then a hover of `watch_hover_s`. The next look goes to the UGV with the
largest position variance per second the look costs (flight there + hover): the most uncertainty
removed per second of battery. No look is chosen when no UGV's 1-sigma (major axis) reaches
`watch_min_sigma_m`, or when the look and the way home after it would take the charge under
`watch_reserve_pct` at the drain measured in flight.

Frames: `map` ENU, metres, radians; covariances over (x, y, yaw).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from pipeline.survey import CameraFov, FlightLimits, SurveyParams


class Belief(Protocol):
    """What the planner reads of a UGV's fused pose (pipeline/pose_fusion.py's PoseBelief)."""

    @property
    def x(self) -> float: ...

    @property
    def y(self) -> float: ...

    @property
    def covariance(self) -> np.ndarray: ...  # (3, 3) over x [m], y [m], yaw [rad]


@dataclass(frozen=True)
class Look:
    """One planned look: hover at `hover_xyz` over `ugv` for `hover_s`."""

    ugv: str
    hover_xyz: tuple[float, float, float]  # [m] map
    sigma_m: float  # the belief's position 1-sigma, major axis [m]
    flight_s: float  # from where the UAV is to the hover point
    hover_s: float
    home_s: float  # from the hover point home and down
    needed_pct: float  # charge the look and the way home after it use [%]
    score: float  # variance removed per second of the look [m^2/s]


@dataclass(frozen=True)
class Choice:
    """The planner's answer: the look to fly, or None with why not."""

    look: Look | None
    why: str


def sigma_major(covariance: np.ndarray) -> float:
    """1-sigma of the position along the ellipse's major axis [m]."""
    return math.sqrt(max(float(np.linalg.eigvalsh(np.asarray(covariance, float)[:2, :2])[-1]), 0.0))


def ellipse(covariance: np.ndarray, k: float = 2.0) -> tuple[float, float, float]:
    """The k-sigma position ellipse: (semi-major [m], semi-minor [m], major axis direction [rad])."""
    w, v = np.linalg.eigh(np.asarray(covariance, float)[:2, :2])
    w = np.maximum(w, 0.0)
    return k * math.sqrt(w[1]), k * math.sqrt(w[0]), math.atan2(v[1, 1], v[0, 1])


def look_height(sigma_m: float, camera: CameraFov, params: SurveyParams, board_m: float) -> float:
    """The lowest height in [watch_height_m, watch_max_height_m] whose footprint's narrower half
    holds 2 sigma and half a board (the marker in view wherever the UGV likely is)."""
    half = 2.0 * sigma_m + board_m / 2.0
    half_angle = math.radians(min(camera.hfov_deg, camera.vfov_deg)) / 2.0
    return min(max(half / math.tan(half_angle), params.watch_height_m), params.watch_max_height_m)


def flight_s(a: np.ndarray, b: np.ndarray, speed_mps: float, limits: FlightLimits) -> float:
    """Time [s] from point a to b: horizontally at `speed_mps`, vertically at the climb or descent speed."""
    horizontal = float(np.linalg.norm(b[:2] - a[:2])) / speed_mps
    dz = float(b[2] - a[2])
    return horizontal + (dz / limits.climb_speed_mps if dz > 0 else -dz / limits.descent_speed_mps)


def choose_look(beliefs: Mapping[str, Belief], *, here_xyz, home_xy, area: tuple[float, float], battery_pct: float,
                drain_pct_s: float, params: SurveyParams, camera: CameraFov, board_m: float,
                limits: FlightLimits = FlightLimits()) -> Choice:
    """The next look for the UAV at `here_xyz`, or none with why (see the module docstring).
    `drain_pct_s`: charge used per second in flight [%/s], as measured."""
    if not math.isfinite(battery_pct):
        return Choice(None, "the vehicle reports no battery charge")
    here = np.asarray(here_xyz, float)
    home = np.array([home_xy[0], home_xy[1], 0.0])
    margin = params.margin_m
    worth: list[Look] = []
    for name, b in beliefs.items():
        sigma = sigma_major(b.covariance)
        if not (math.isfinite(b.x) and math.isfinite(b.y)) or sigma < params.watch_min_sigma_m:
            continue
        h = look_height(sigma, camera, params, board_m)
        at = np.array([min(max(b.x, margin), area[0] - margin), min(max(b.y, margin), area[1] - margin), h])
        there = flight_s(here, at, params.transit_speed_mps, limits)
        back = flight_s(at, home, params.transit_speed_mps, limits)
        needed = max(drain_pct_s, 0.0) * (there + params.watch_hover_s + back)
        worth.append(Look(name, (float(at[0]), float(at[1]), float(h)), sigma, there, params.watch_hover_s, back,
                          needed, sigma ** 2 / (there + params.watch_hover_s)))
    if not worth:
        return Choice(None, f"no UGV's position 1-sigma reaches uav.watch_min_sigma_m = {params.watch_min_sigma_m:g} m")
    worth.sort(key=lambda lk: -lk.score)
    for look in worth:
        if battery_pct - look.needed_pct >= params.watch_reserve_pct:
            return Choice(look, f"{look.ugv}: 1-sigma {100 * look.sigma_m:.1f} cm, {look.flight_s:.0f} s away")
    best = worth[0]
    return Choice(None, f"battery {battery_pct:.0f} % would end at about {battery_pct - best.needed_pct:.0f} % after "
                        f"a look at {best.ugv} and the way home, under uav.watch_reserve_pct = "
                        f"{params.watch_reserve_pct:g} %")


def home_needed_pct(here_xyz, home_xy, *, drain_pct_s: float, params: SurveyParams,
                    limits: FlightLimits = FlightLimits()) -> float:
    """Charge the way home and down from `here_xyz` uses [%]."""
    home = np.array([home_xy[0], home_xy[1], 0.0])
    return max(drain_pct_s, 0.0) * flight_s(np.asarray(here_xyz, float), home, params.transit_speed_mps, limits)


def fix_covariance(estimate_covariance: np.ndarray, readings: int, params: SurveyParams) -> np.ndarray:
    """A single reading's covariance: the survey estimate's times the readings it averaged (the
    per-reading spread the estimator measured), its diagonal floored by `watch_fix_sigma_m` and
    `watch_fix_sigma_deg` (the spread hides what every reading shares: mount and attitude biases)."""
    cov = np.asarray(estimate_covariance, float) * max(int(readings), 1)
    floor = np.array([params.watch_fix_sigma_m ** 2, params.watch_fix_sigma_m ** 2,
                      math.radians(params.watch_fix_sigma_deg) ** 2])
    d = np.sqrt(np.maximum(np.diag(cov), 1e-30))
    corr = cov / np.outer(d, d)
    d_new = np.sqrt(np.maximum(d ** 2, floor))
    out = corr * np.outer(d_new, d_new)
    return (out + out.T) / 2.0
