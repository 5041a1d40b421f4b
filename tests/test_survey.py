"""Boustrophedon survey planning: coverage by every camera footprint, lane layout, estimates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.config import CameraConfig
from app.sim.scenario import builtin_scenarios, load_scenario
from pipeline.params import ParamError, updated
from pipeline.survey import CameraFov, SurveyParams, plan_survey

CAM = CameraConfig()
COLOR = CameraFov(CAM.color_hfov_deg, CAM.color_width, CAM.color_height)
DEPTH = CameraFov(CAM.depth_hfov_deg, CAM.depth_width, CAM.depth_height)


def _covered(plan, points: np.ndarray, camera: CameraFov) -> np.ndarray:
    """Which floor points (N, 2) some lane's camera footprint sees (yaw held along the lanes)."""
    across, along = camera.footprint(plan.height_m)
    c, s = math.cos(plan.yaw_rad), math.sin(plan.yaw_rad)
    u_of = lambda p: p @ np.array([c, s])
    v_of = lambda p: p @ np.array([-s, c])
    seen = np.zeros(len(points), bool)
    wps = plan.waypoints[:, :2]
    for k in range(plan.n_lanes):
        a, b = wps[plan.lane == k]
        u0, u1 = sorted((u_of(a), u_of(b)))
        v = v_of(a)
        pu, pv = u_of(points), v_of(points)
        seen |= (np.abs(pv - v) <= across / 2 + 1e-9) & (pu >= u0 - along / 2 - 1e-9) & (pu <= u1 + along / 2 + 1e-9)
    return seen


def test_footprints_of_the_d435i_cameras():
    across, along = COLOR.footprint(1.25)
    assert math.isclose(across, 2 * 1.25 * math.tan(math.radians(34.5)))
    assert math.isclose(along / across, math.tan(math.radians(COLOR.vfov_deg / 2)) / math.tan(math.radians(34.5)))
    assert 41 < COLOR.vfov_deg < 43 and 56 < DEPTH.vfov_deg < 58
    assert DEPTH.footprint(1.25)[0] > across  # the depth camera sees wider


@pytest.mark.parametrize("name", builtin_scenarios())
def test_every_camera_sees_the_whole_floor_of_each_builtin_arena(name):
    sc = load_scenario(name)
    plan = plan_survey(sc.arena.size, SurveyParams(), cameras=[COLOR, DEPTH], start_xy=sc.uav.start)
    w, h = sc.arena.size
    g = np.stack(np.meshgrid(np.linspace(0, w, 81), np.linspace(0, h, 61)), -1).reshape(-1, 2)
    for cam in (COLOR, DEPTH):
        assert _covered(plan, g, cam).all(), (name, cam)
    # lanes along the longer side, spaced no wider than the overlap allows
    axis = np.array([math.cos(plan.yaw_rad), math.sin(plan.yaw_rad)])
    assert abs(axis[0]) > 0.99 if w >= h else abs(axis[1]) > 0.99
    assert plan.spacing_m <= COLOR.footprint(1.25)[0] * (1 - SurveyParams().lane_overlap) + 1e-9
    # every waypoint at the flight height and inside the arena with the margin
    assert np.allclose(plan.waypoints[:, 2], 1.25)
    m = SurveyParams().margin_m
    assert (plan.waypoints[:, 0] >= m - 1e-9).all() and (plan.waypoints[:, 0] <= w - m + 1e-9).all()
    assert (plan.waypoints[:, 1] >= m - 1e-9).all() and (plan.waypoints[:, 1] <= h - m + 1e-9).all()


def test_boustrophedon_order_start_and_return():
    plan = plan_survey((4.0, 3.0), SurveyParams(), cameras=[COLOR], start_xy=(3.8, 2.8))
    lanes = plan.lane[plan.lane >= 0]
    assert list(lanes) == [k for k in range(plan.n_lanes) for _ in (0, 1)]
    wps = plan.waypoints
    # starts at the lane end nearest the take-off point and alternates direction
    assert np.linalg.norm(wps[0, :2] - [3.8, 2.8]) < np.linalg.norm(wps[1, :2] - [3.8, 2.8])
    dirs = [np.sign(wps[2 * k + 1, 0] - wps[2 * k, 0]) for k in range(plan.n_lanes)]
    assert all(d1 == -d0 for d0, d1 in zip(dirs, dirs[1:]))
    assert wps[0, 1] > wps[-2, 1]  # began on the lane nearest the start (top)
    assert np.allclose(wps[-1], [3.8, 2.8, 1.25]) and plan.lane[-1] == -1
    # lane legs at the survey speed, the others at the transit speed
    p = SurveyParams()
    assert np.allclose(plan.speed[1::2][: plan.n_lanes], p.speed_mps)
    assert np.allclose(plan.speed[0::2][: plan.n_lanes], p.transit_speed_mps)


def test_length_and_duration():
    p = updated(SurveyParams(), {"return_to_start": False, "speed_mps": 0.5, "transit_speed_mps": 0.5})
    plan = plan_survey((1.6, 3.0), p, cameras=[COLOR], start_xy=(0.8, 0.2), accel_mps2=1.0,
                       climb_speed_mps=1.0, descent_speed_mps=0.5)
    assert plan.n_lanes == 1  # the 1.72 m footprint spans the 1.6 m width
    legs = np.linalg.norm(np.diff(np.vstack([[0.8, 0.2], plan.waypoints[:, :2]]), axis=0), axis=1)
    assert math.isclose(plan.length_m, legs.sum() + 2 * 1.25)

    def trapezoid(d, v, a):
        return d / v + v / a if d >= v * v / a else 2 * math.sqrt(d / a)
    expect = sum(trapezoid(d, 0.5, 1.0) for d in legs) + trapezoid(1.25, 1.0, 1.0) + 1.25 / 0.5
    assert math.isclose(plan.duration_s, expect)
    slow = plan_survey((1.6, 3.0), updated(p, {"speed_mps": 0.1}), cameras=[COLOR], start_xy=(0.8, 0.2))
    assert slow.duration_s > plan.duration_s + 10


def test_more_overlap_or_lower_flight_means_more_lanes():
    base = plan_survey((4.0, 3.0), SurveyParams(), cameras=[COLOR, DEPTH])
    more = plan_survey((4.0, 3.0), updated(SurveyParams(), {"lane_overlap": 0.8}), cameras=[COLOR, DEPTH])
    low = plan_survey((4.0, 3.0), updated(SurveyParams(), {"height_m": 0.6}), cameras=[COLOR, DEPTH])
    assert more.n_lanes > base.n_lanes and low.n_lanes > base.n_lanes
    forced = plan_survey((4.0, 3.0), updated(SurveyParams(), {"min_lanes": 6}), cameras=[COLOR])
    assert forced.n_lanes == 6


def test_rotated_polygon_lanes_follow_its_long_side():
    ang = math.radians(30)
    R = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    rect = np.array([[0, 0], [5, 0], [5, 2.5], [0, 2.5]]) @ R.T + [1.0, 1.0]
    plan = plan_survey(rect, SurveyParams(), cameras=[COLOR], start_xy=(1.0, 1.0))
    assert math.isclose(plan.yaw_rad % math.pi, ang, abs_tol=1e-9)
    local = (plan.waypoints[:, :2] - [1.0, 1.0]) @ R  # back into the rectangle's own frame
    assert (local[:, 0] >= -1e-9).all() and (local[:, 0] <= 5 + 1e-9).all()
    assert (local[:, 1] >= -1e-9).all() and (local[:, 1] <= 2.5 + 1e-9).all()
    g = np.stack(np.meshgrid(np.linspace(0, 5, 51), np.linspace(0, 2.5, 26)), -1).reshape(-1, 2) @ R.T + [1, 1]
    assert _covered(plan, g, COLOR).all()


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="cameras"):
        plan_survey((4.0, 3.0), SurveyParams(), cameras=[])
    with pytest.raises(ValueError, match="area"):
        plan_survey((4.0, -3.0), SurveyParams(), cameras=[COLOR])
    with pytest.raises(ValueError, match="polygon"):
        plan_survey(np.zeros((2, 2)), SurveyParams(), cameras=[COLOR])
    with pytest.raises(ParamError, match="lane_overlap"):
        updated(SurveyParams(), {"lane_overlap": 0.95})
