"""The UAV's watch during the exploration (issue 24): the planner (pipeline/watch.py), the link's
flight that ends in a hover, and a whole headless mission with `uav.watch` on."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from pipeline.params import ParamError, from_mapping
from pipeline.survey import CameraFov, SurveyParams
from pipeline.watch import choose_look, ellipse, fix_covariance, look_height, sigma_major

CAMERA = CameraFov(69.0, 640, 480)
BOARD = 0.2
PARAMS = SurveyParams(watch=True)


@dataclass
class B:
    x: float
    y: float
    covariance: np.ndarray


def cov(sx, sy=None, syaw_deg=1.0):
    sy = sx if sy is None else sy
    return np.diag([sx ** 2, sy ** 2, math.radians(syaw_deg) ** 2])


def choose(beliefs, *, here=(1.0, 1.0, 1.25), battery=90.0, drain=0.05, params=PARAMS):
    return choose_look(beliefs, here_xyz=here, home_xy=(0.2, 0.2), area=(4.0, 4.0), battery_pct=battery,
                       drain_pct_s=drain, params=params, camera=CAMERA, board_m=BOARD)


def test_the_most_uncertain_ugv_is_looked_at_first():
    c = choose({"a": B(1.0, 1.0, cov(0.05)), "b": B(3.0, 3.0, cov(0.20))})
    assert c.look is not None and c.look.ugv == "b"
    assert c.look.hover_xyz[:2] == (3.0, 3.0)
    assert c.look.sigma_m == pytest.approx(0.20)


def test_flight_time_weighs_against_a_far_ugv():
    # equal uncertainty: the nearer one gives more per second
    c = choose({"far": B(3.8, 3.8, cov(0.1)), "near": B(1.1, 1.0, cov(0.1))})
    assert c.look is not None and c.look.ugv == "near"


def test_no_look_below_the_minimum_uncertainty():
    c = choose({"a": B(1.0, 1.0, cov(0.01))})
    assert c.look is None and "watch_min_sigma_m" in c.why


def test_no_look_when_the_reserve_would_be_crossed():
    c = choose({"a": B(3.0, 3.0, cov(0.2))}, battery=31.0, drain=0.5)
    assert c.look is None and "watch_reserve_pct" in c.why and c.why.startswith("battery")
    assert choose({"a": B(3.0, 3.0, cov(0.2))}, battery=31.0, drain=0.0).look is not None


def test_a_look_the_battery_refuses_gives_way_to_one_it_allows():
    # the best look is far; a near one still fits above the reserve
    c = choose({"far": B(3.8, 3.8, cov(0.3)), "near": B(1.0, 1.0, cov(0.1))}, battery=40.0, drain=0.3,
               here=(1.0, 1.0, 1.25))
    assert c.look is not None and c.look.ugv == "near"
    assert 40.0 - c.look.needed_pct >= PARAMS.watch_reserve_pct


def test_height_makes_the_ellipse_fit_the_colour_footprint():
    low = look_height(0.01, CAMERA, PARAMS, BOARD)
    assert low == PARAMS.watch_height_m
    h = look_height(0.3, CAMERA, PARAMS, BOARD)
    assert PARAMS.watch_height_m < h <= PARAMS.watch_max_height_m
    across, along = CAMERA.footprint(h)
    if h < PARAMS.watch_max_height_m:
        assert min(across, along) / 2 == pytest.approx(2 * 0.3 + BOARD / 2)
    assert look_height(5.0, CAMERA, PARAMS, BOARD) == PARAMS.watch_max_height_m


def test_hover_point_stays_inside_the_area():
    c = choose({"a": B(-0.5, 4.5, cov(0.2))})
    assert c.look is not None
    x, y, _ = c.look.hover_xyz
    assert x == PARAMS.margin_m and y == 4.0 - PARAMS.margin_m


def test_ellipse_and_sigma():
    c = np.array([[0.04, 0, 0], [0, 0.01, 0], [0, 0, 0.001]])
    a, b, ang = ellipse(c)
    assert (a, b) == (pytest.approx(0.4), pytest.approx(0.2))
    assert abs(math.sin(ang)) == pytest.approx(0.0, abs=1e-9)
    assert sigma_major(c) == pytest.approx(0.2)


def test_fix_covariance_is_the_per_reading_spread_with_floors():
    est = np.diag([1e-6, 4e-6, 1e-6])
    out = fix_covariance(est, 100, PARAMS)
    # 100 readings: per-reading variance 1e-4 (1 cm) -> floored to 2 cm; 4e-4 (2 cm) stays at the floor
    assert out[0, 0] == pytest.approx(PARAMS.watch_fix_sigma_m ** 2)
    assert out[1, 1] == pytest.approx(max(4e-4, PARAMS.watch_fix_sigma_m ** 2))
    assert out[2, 2] == pytest.approx(max(1e-4, math.radians(PARAMS.watch_fix_sigma_deg) ** 2))
    big = fix_covariance(np.diag([1e-4, 1e-4, 1e-4]), 100, PARAMS)
    assert big[0, 0] == pytest.approx(1e-2)
    assert np.allclose(big, big.T)


def test_watch_config_is_checked():
    with pytest.raises(ParamError, match="uav.watch"):
        from_mapping(SurveyParams, {"watch": True, "survey_mode": "mission"})
    with pytest.raises(ParamError, match="watch_max_height_m"):
        replace(PARAMS, watch_height_m=2.0, watch_max_height_m=1.0)
    with pytest.raises(ParamError, match="watch_reserve_pct"):
        from_mapping(SurveyParams, {"watch_reserve_pct": 1.0})
