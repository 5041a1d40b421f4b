"""Simulated sensors against geometry: a box where it is in the depth image and the LiDAR scan,
the LiDAR blind to short boxes and holes, and the tiled ray cast equal to the per-pixel one."""

import dataclasses
import math

import cv2
import numpy as np
import pytest

from app.config import CameraConfig, SimCameraConfig, SimUgvConfig
from app.sim.camera import DepthCamera, mount_transforms
from app.sim.lidar import Lidar
from app.sim.scenario import parse_scenario
from app.sim.world import World
from pipeline.frames import apply, invert, pose2d, transform

QUIET = dataclasses.replace(SimUgvConfig(), lidar_noise_m=0.0, lidar_dropout=0.0)


def world_with(obstacles=(), ugvs=(("robot_1", 3, (0.5, 0.5, 0.0)),)) -> World:
    return World(parse_scenario({
        "scenario": {"name": "geometry", "seed": 1}, "arena": {"size": [4.0, 3.0]},
        "ugv": [{"name": n, "marker_id": m, "pose": list(p)} for n, m, p in ugvs],
        "obstacle": [dict(o) for o in obstacles]}))


BOX = {"kind": "box", "center": [2.0, 1.5], "size": [0.2, 0.3, 0.1], "yaw_deg": 20.0}


def test_box_at_the_right_pixels_and_depths():
    world = world_with([BOX])
    cam = DepthCamera(world, CameraConfig())
    T_map_uav = pose2d(1.85, 1.4, math.radians(30), z=1.25)
    T_map_cam = cam.T_map_camera(T_map_uav)
    hits = cam.render_true(T_map_cam)
    # the box top's corners projected with K: pixels well inside see the top, well outside the floor
    hx, hy = 0.1, 0.15
    corners = np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]])
    top = apply(pose2d(2.0, 1.5, math.radians(20), z=0.1), corners)
    uv, z_top = cam.rays.project(invert(T_map_cam), top)
    inner = np.zeros((cam.height, cam.width), np.uint8)
    outer = np.zeros_like(inner)
    centre = uv.mean(0)
    cv2.fillPoly(inner, [np.round(centre + (uv - centre) * 0.9).astype(np.int32)], 1)
    cv2.fillPoly(outer, [np.round(centre + (uv - centre) * 1.15).astype(np.int32)], 1)
    # expected Z of the top plane / floor through each pixel, from the camera pose
    r, c = np.nonzero(inner)
    assert len(r) > 1000
    d_cam = np.stack([cam.rays.xn[c], cam.rays.yn[r], np.ones(len(r))], 1)
    d_map = d_cam @ T_map_cam[:3, :3].T
    z_expected = (0.1 - T_map_cam[2, 3]) / d_map[:, 2]  # depth Z at which the ray meets z = 0.1
    np.testing.assert_allclose(hits.z[r, c], z_expected, atol=1e-4)
    r, c = np.nonzero(outer == 0)
    d_map = np.stack([cam.rays.xn[c], cam.rays.yn[r], np.ones(len(r))], 1) @ T_map_cam[:3, :3].T
    floor = (0.0 - T_map_cam[2, 3]) / d_map[:, 2]
    np.testing.assert_allclose(hits.z[r, c], floor, atol=1e-4)
    # and the noisy frame agrees on average where it is valid
    depth = cam.frame(0.0, T_map_uav, np.random.default_rng(1)).depth
    r, c = np.nonzero(inner)
    v = depth[r, c] > 0
    assert abs(np.median(depth[r, c][v] - hits.z[r, c][v])) < 0.002


# straight down from 1.25 m, and looking level over the wall at the empty sky (misses)
LEVEL = transform(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), (2.0, 1.5, 0.5))


@pytest.mark.parametrize("T_map_cam", [pose2d(2.0, 1.5, 0.4, z=1.25) @ mount_transforms(CameraConfig())[1], LEVEL])
def test_tiled_cast_equals_per_pixel_cast(T_map_cam):
    world = world_with([BOX, {"kind": "cylinder", "center": [1.3, 1.2], "size": [0.1, 0.1, 0.05]},
                        {"kind": "hole", "center": [2.6, 1.8], "size": [0.2, 0.2, 0.1]}],
                       ugvs=(("robot_1", 3, (1.6, 1.8, 1.0)),))
    tiled = DepthCamera(world, CameraConfig())
    exact = DepthCamera(world, CameraConfig(), dataclasses.replace(SimCameraConfig(), render_tile_px=1))
    a = tiled.render_true(T_map_cam)
    b = exact.render_true(T_map_cam)
    assert a.cast_fraction < 0.3
    same = a.surface == b.surface
    assert same.mean() > 0.9999
    np.testing.assert_allclose(a.z[same], b.z[same], atol=2e-4)  # inf == inf for the misses
    np.testing.assert_allclose(a.cos_incidence[same], b.cos_incidence[same], atol=1e-3)
    if T_map_cam is LEVEL:
        assert (b.surface < 0).mean() > 0.3 and np.isposinf(a.z[b.surface < 0]).all()


def test_lidar_sees_a_tall_box_at_the_right_range():
    world = world_with([{"kind": "box", "center": [2.0, 1.5], "size": [0.2, 0.2, 0.3]}],
                       ugvs=(("robot_1", 3, (1.0, 1.5, 0.0)),))
    scan = Lidar(world, QUIET).scan(0.0, world.T_map_base("robot_1"), np.random.default_rng(0))
    assert scan.ranges.shape == (360,)
    x_scanner = 1.0 + QUIET.lidar_x_m
    assert scan.ranges[0] == pytest.approx(1.9 - x_scanner, abs=1e-3)
    assert scan.ranges[180] == pytest.approx(x_scanner - 0.01, abs=1e-3)  # wall face at x = 0.01
    # a beam at +90 deg meets the wall at y = 3 - 0.01
    assert scan.ranges[90] == pytest.approx(2.99 - 1.5, abs=1e-3)


def test_lidar_does_not_see_itself_and_sees_another_robot():
    world = world_with(ugvs=(("robot_1", 3, (1.0, 1.5, 0.0)), ("robot_2", 4, (1.6, 1.5, 0.0))))
    scan = Lidar(world, QUIET).scan(0.0, world.T_map_base("robot_1"), np.random.default_rng(0))
    assert np.isfinite(scan.ranges).all()  # a closed arena: every beam returns
    assert scan.ranges.min() > 0.3  # nothing of its own body
    assert 0.4 < scan.ranges[0] < 0.6 + 0.02  # robot_2's body, ~0.5 m ahead of the scanner


@pytest.mark.parametrize("thing", [
    {"kind": "box", "center": [2.0, 1.5], "size": [0.3, 0.3, 0.10]},
    {"kind": "hole", "center": [2.0, 1.5], "size": [0.3, 0.3, 0.10]},
])
def test_lidar_blind_to_a_short_box_and_a_hole(thing):
    ugv = (("robot_1", 3, (1.0, 1.5, 0.0)),)
    base = world_with(ugvs=ugv)
    with_thing = world_with([thing], ugvs=ugv)
    rng = np.random.default_rng(0)
    a = Lidar(base, QUIET).scan(0.0, base.T_map_base("robot_1"), rng)
    b = Lidar(with_thing, QUIET).scan(0.0, with_thing.T_map_base("robot_1"), rng)
    np.testing.assert_allclose(a.ranges, b.ranges, atol=1e-5)
    assert b.ranges[0] == pytest.approx(3.99 - (1.0 + QUIET.lidar_x_m), abs=1e-3)  # straight over it to the far wall
