"""Simulated camera sensors: real cv2.aruco finds and measures the rendered markers, and the
depth noise follows the D435i model it claims."""

import dataclasses
import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.config import CameraConfig, Config, SimCameraConfig, SimUgvConfig
from app.sim.camera import ColorCamera, DepthCamera
from app.sim.scenario import load_scenario, parse_scenario
from app.site import UGV_RADIUS_M
from app.sim.ugv import Ugv
from app.sim.world import MARKER_SIZE_M, World
from pipeline.frames import R_BODY_DOWNCAM, invert, pose2d, transform


def _detector(name: str) -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)), params)


@pytest.mark.parametrize("scenario", ["map_init_three", "full_three_ugvs_trapped"])
def test_aruco_finds_and_measures_every_marker_from_1_25_m(scenario):
    cfg = Config()
    world = World(load_scenario(scenario))
    cam = ColorCamera(world, cfg.camera, dictionary=cfg.localization.dictionary)
    detector = _detector(cfg.localization.dictionary)
    rng = np.random.default_rng(7)
    s = MARKER_SIZE_M / 2
    obj = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]], np.float32)  # ArUco corner order
    for k, (name, (x, y, yaw)) in enumerate(world.ugv_poses.items()):
        # the UAV over the robot, a little off and turned, at the survey height
        T_map_uav = pose2d(x + 0.15 * math.cos(k), y - 0.1 * math.sin(k), 0.5 * k - 0.4, z=1.25)
        frame = cam.frame(1.0, T_map_uav, rng)
        assert frame.image.shape == (720, 1280) and frame.image.dtype == np.uint8
        corners, ids, _ = detector.detectMarkers(frame.image)
        assert ids is not None and world.marker_ids[name] in ids.ravel(), name
        i = list(ids.ravel()).index(world.marker_ids[name])
        ok, rvec, tvec = cv2.solvePnP(obj, corners[i].reshape(4, 2), frame.K, frame.dist_coeffs,
                                      flags=cv2.SOLVEPNP_IPPE_SQUARE)
        assert ok
        T_cam_marker = transform(Rotation.from_rotvec(rvec.ravel()), tvec.ravel())
        truth = invert(cam.T_map_camera(T_map_uav)) @ world.T_map_marker(name)
        err = T_cam_marker[:3, 3] - truth[:3, 3]
        assert np.linalg.norm(err[:2]) < 0.01 and abs(err[2]) < 0.03  # [m] across, along the view
        dyaw = math.degrees(math.atan2(T_cam_marker[1, 0], T_cam_marker[0, 0]) - math.atan2(truth[1, 0], truth[0, 0]))
        assert abs((dyaw + 180) % 360 - 180) < 3.0


@pytest.mark.parametrize("height", [0.45, 2.5])  # the marker 480 px (over 32767 px of it) and 37 px wide
def test_aruco_finds_the_marker_close_up_and_from_high(height):
    world = World(load_scenario("map_init_three"))
    cam = ColorCamera(world, CameraConfig())
    # the colour optical centre straight over the marker, whatever the mount offsets
    T_map_marker = world.T_map_marker("robot_2")
    T_map_uav = pose2d(0.0, 0.0, 0.3, z=height)
    T_map_uav[:2, 3] = T_map_marker[:2, 3] - (T_map_uav[:3, :3] @ cam.T_uav_camera[:3, 3])[:2]
    assert "robot_2" in cam.markers_in_view(cam.T_map_camera(T_map_uav))
    corners, ids, _ = _detector("DICT_5X5_1000").detectMarkers(cam.render(cam.T_map_camera(T_map_uav),
                                                                           np.random.default_rng(1)))
    assert ids is not None and world.marker_ids["robot_2"] in ids.ravel()


def test_markers_out_of_view_are_not_reported():
    world = World(load_scenario("map_init_three"))
    cam = ColorCamera(world, CameraConfig())
    x, y, _ = world.ugv_poses["robot_1"]
    T = cam.T_map_camera(pose2d(x, y, 0.0, z=1.25))
    assert "robot_1" in cam.markers_in_view(T)
    T_far = cam.T_map_camera(pose2d(x + 1.2, y, 0.0, z=1.25))  # the image is 1.7 m across at 1.25 m
    assert "robot_1" not in cam.markers_in_view(T_far)


def _flat_world() -> World:
    return World(parse_scenario({"scenario": {"name": "flat", "seed": 1}, "arena": {"size": [4.0, 3.0]},
                                 "ugv": [{"name": "robot_1", "marker_id": 3, "pose": [0.3, 0.3, 0.0]}]}))


def test_depth_noise_follows_the_model():
    world = _flat_world()
    cfg = SimCameraConfig()
    cam = DepthCamera(world, CameraConfig(), cfg)
    T_map_uav = pose2d(2.0, 1.5, 0.3, z=1.25)
    truth = cam.render_true(cam.T_map_camera(T_map_uav))
    assert np.isfinite(truth.z).all()  # all floor
    frame = cam.frame(2.0, T_map_uav, np.random.default_rng(3))
    d = frame.depth
    assert d.dtype == np.float32 and d.shape == (480, 848)
    valid = d > 0
    assert 1 - valid.mean() == pytest.approx(cfg.depth_dropout, rel=0.2)  # flat floor: no edges
    err = (d - truth.z)[valid]
    # per-pixel RMS against the model Z^2 s / (f B), at each pixel's own depth
    ratio = np.sqrt(np.mean(err ** 2) / np.mean(cam.noise_rms(truth.z[valid]) ** 2))
    assert ratio == pytest.approx(1.0, abs=0.1)
    q = d[valid] / cfg.depth_quantum_m
    np.testing.assert_allclose(q, np.round(q), atol=1e-3)  # 1 mm steps
    assert frame.delivered_s > frame.stamp_s
    np.testing.assert_allclose(frame.T_uav_camera[:3, :3], R_BODY_DOWNCAM)
    np.testing.assert_allclose(frame.T_uav_camera[:3, 3], CameraConfig().mount_xyz_m)


def test_depth_noise_is_spatially_correlated():
    world = _flat_world()
    cam = DepthCamera(world, CameraConfig())
    T_map_uav = pose2d(2.0, 1.5, 0.0, z=1.25)
    truth = cam.render_true(cam.T_map_camera(T_map_uav)).z
    d = cam.render(cam.T_map_camera(T_map_uav), np.random.default_rng(5))
    e = np.where(d > 0, d - truth, np.nan)
    # pixels 10 apart share the correlated part of the noise; far apart they do not
    near = np.nanmean(e[:, :-10] * e[:, 10:]) / np.nanmean(e ** 2)
    far = np.nanmean(e[:, :-400] * e[:, 400:]) / np.nanmean(e ** 2)
    share = SimCameraConfig().depth_correlated
    assert 0.5 * share < near < 1.2 * share
    assert abs(far) < 0.5 * share


def test_poor_stereo_matches_give_rare_large_depth_errors():
    cfg = dataclasses.replace(SimCameraConfig(), depth_correlated=0.0, depth_window_px=1, depth_quantum_m=0.0,
                              depth_outlier=0.05, depth_outlier_scale=4.0)
    cam = DepthCamera(_flat_world(), CameraConfig(), cfg)
    T = cam.T_map_camera(pose2d(2.0, 1.5, 0.0, z=1.25))
    truth = cam.render_true(T).z
    d = cam.render(T, np.random.default_rng(3))
    ok = d > 0
    e = (d[ok] - truth[ok]) / cam.noise_rms(truth[ok])
    # a core of unit RMS plus 5 % at 4x: |e| > 5 is ~1e-6 for the core alone, 5 % x 21 % here
    assert 0.007 < np.mean(np.abs(e) > 5.0) < 0.014
    assert 0.95 < np.median(np.abs(e)) / 0.674 < 1.1  # the core is still unit RMS


def test_matching_window_smooths_low_relief_and_keeps_depth_edges():
    world = World(parse_scenario({
        "scenario": {"name": "relief", "seed": 1}, "arena": {"size": [4.0, 3.0]},
        "ugv": [{"name": "robot_1", "marker_id": 3, "pose": [0.3, 0.3, 0.0]}],
        "obstacle": [{"kind": "box", "center": [1.7, 1.5], "size": [0.2, 0.2, 0.02]},
                     {"kind": "box", "center": [2.3, 1.5], "size": [0.2, 0.2, 0.20]}]}))
    cfg = dataclasses.replace(SimCameraConfig(), depth_subpixel=0.0, depth_quantum_m=0.0, depth_dropout=0.0,
                              depth_edge_dropout=0.0)
    cam = DepthCamera(world, CameraConfig(), cfg)
    T = cam.T_map_camera(pose2d(2.0, 1.5, 0.0, z=1.25))
    truth = cam.render_true(T).z
    d = cam.render(T, np.random.default_rng(3))
    ok = np.isfinite(truth) & (d > 0)
    floor = float(np.median(truth[ok]))  # nadir view: depth = camera height - surface height
    low = ok & (np.abs(truth - (floor - 0.02)) < 0.001)  # the 2 cm box top
    high = ok & (np.abs(truth - (floor - 0.20)) < 0.001)  # the 20 cm box top
    assert low.sum() > 1000 and high.sum() > 1000
    err = np.abs(d - truth)
    # the low box's rim (a few of its 70 px a side) is smoothed into the floor by up to half its height
    assert np.mean(err[low] > 0.002) > 0.05 and err[low].max() > 0.008
    # the tall box: its top keeps its depth, and no depth between it and the floor (a flying pixel)
    assert err[high].max() < 0.005
    between = ok & (d > floor - 0.20 + 0.01) & (d < floor - 0.02 - 0.01)
    assert not between.any()


def test_depth_noise_grows_with_the_square_of_range():
    cam = DepthCamera(_flat_world(), CameraConfig())
    assert cam.noise_rms(2.5) / cam.noise_rms(1.25) == pytest.approx(4.0)
    cfg = SimCameraConfig()
    assert cam.noise_rms(1.25) == pytest.approx(1.25 ** 2 * cfg.depth_subpixel / (cam.K[0, 0] * cfg.depth_baseline_m))


# --- the UGV: drive, odometry, contacts -------------------------------------------------------

def _ugv_world(obstacles=()) -> World:
    return World(parse_scenario({"scenario": {"name": "ugv", "seed": 1}, "arena": {"size": [4.0, 3.0]},
                                 "ugv": [{"name": "robot_1", "marker_id": 3, "pose": [1.0, 1.5, 0.0]}],
                                 "obstacle": [dict(o) for o in obstacles]}))


def _drive(ugv: Ugv, seconds: float, dt: float = 0.005, t0: float = 0.0) -> float:
    """Step for `seconds`, its command sent again at 10 Hz as a controller does (the robot drops
    a command older than `cmd_timeout_s`)."""
    for k in range(round(seconds / dt)):
        if k % round(0.1 / dt) == 0:
            v, w, braking = ugv.command
            if not braking:
                ugv.cmd_vel(v, w)
        ugv.step(t0 + (k + 1) * dt, dt)
    return t0 + seconds


def test_a_ugv_whose_commands_stop_comes_to_rest_after_the_command_timeout():
    cfg = SimUgvConfig()
    ugv = Ugv(_ugv_world(), "robot_1", cfg, np.random.default_rng(0))
    ugv.cmd_vel(0.2, 0.0)
    t = 0.0
    for k in range(round((cfg.cmd_timeout_s - 0.05) / 0.005)):  # the command is still fresh
        t = (k + 1) * 0.005
        ugv.step(t, 0.005)
    assert ugv.v == pytest.approx(0.2) and ugv.command[:2] == (0.2, 0.0)
    for k in range(round(1.0 / 0.005)):  # nothing more heard: dropped, the robot ramps to rest
        ugv.step(t + (k + 1) * 0.005, 0.005)
    assert ugv.v == 0.0 and ugv.command[:2] == (0.0, 0.0)


def test_ugv_respects_speed_and_acceleration_limits():
    cfg = SimUgvConfig()
    ugv = Ugv(_ugv_world(), "robot_1", cfg, np.random.default_rng(0))
    ugv.cmd_vel(1.0, 10.0)
    _drive(ugv, 0.05)
    assert ugv.v == pytest.approx(cfg.ugv_accel_mps2 * 0.05) and ugv.w == pytest.approx(cfg.ugv_ang_accel_rad_s2 * 0.05)
    _drive(ugv, 1.0)
    assert ugv.v == pytest.approx(cfg.ugv_max_v_mps) and ugv.w == pytest.approx(cfg.ugv_max_w_rad_s)
    with pytest.raises(ValueError, match="finite"):
        ugv.cmd_vel(float("nan"), 0.0)


def test_ugv_drives_the_commanded_distance_and_odometry_drifts():
    cfg = SimUgvConfig()
    along, heading = [], []
    for seed in range(12):
        world = _ugv_world()
        ugv = Ugv(world, "robot_1", cfg, np.random.default_rng(seed))
        ugv.cmd_vel(0.2, 0.0)
        _drive(ugv, 5.0)
        x, y, yaw = ugv.pose
        ramp = 0.2 ** 2 / (2 * cfg.ugv_accel_mps2)  # distance lost accelerating
        assert x - 1.0 == pytest.approx(0.2 * 5.0 - ramp, abs=1e-3) and y == pytest.approx(1.5)
        assert ugv.path_length_m == pytest.approx(x - 1.0)
        ox, oy, oyaw = ugv.odometry(5.0).pose  # odom = the start pose
        along.append(ox - (x - 1.0))
        heading.append(oyaw)
    # ~1 m driven: wheel-radius error (1 %) and the random walk (1 cm per metre)
    expected = math.hypot(cfg.odom_scale_sd, cfg.odom_noise)
    assert 0.4 * expected < np.std(along) < 2.5 * expected
    assert np.std(heading) > 0  # the heading bias makes odometry turn a little


def test_collision_stops_the_robot_once_per_contact():
    world = _ugv_world([{"kind": "box", "center": [1.6, 1.5], "size": [0.2, 0.2, 0.08]}])
    ugv = Ugv(world, "robot_1", SimUgvConfig(), np.random.default_rng(0))
    ugv.cmd_vel(0.2, 0.0)
    t = _drive(ugv, 4.0)  # keeps pushing against the box
    x = ugv.pose[0]
    assert 1.5 - UGV_RADIUS_M - 0.01 < x < 1.5 - UGV_RADIUS_M + 1e-9
    assert ugv.collisions == 1 and ugv.events[0].kind == "collision" and ugv.events[0].what == "obstacle 0"
    ugv.cmd_vel(-0.2, 0.0)
    _drive(ugv, 1.0, t0=t)
    assert ugv.pose[0] < x - 0.1 and ugv.collisions == 1


def test_short_box_is_driven_over_and_a_hole_swallows_the_robot():
    world = _ugv_world([{"kind": "box", "center": [1.4, 1.5], "size": [0.1, 0.4, 0.005]},
                        {"kind": "hole", "center": [2.2, 1.5], "size": [0.3, 0.4, 0.1]}])
    ugv = Ugv(world, "robot_1", SimUgvConfig(), np.random.default_rng(0))
    ugv.cmd_vel(0.2, 0.0)
    t = _drive(ugv, 8.0)
    assert ugv.collisions == 0 and ugv.stuck
    assert [e.kind for e in ugv.events] == ["hole_fall"]
    x = ugv.pose[0]
    assert 2.2 - 0.15 - 0.01 < x < 2.2 + 0.15
    ugv.cmd_vel(0.2, 1.0)
    _drive(ugv, 1.0, t0=t)
    assert ugv.pose[0] == x


def test_a_misaligned_mount_renders_through_the_true_mount_and_reports_the_nominal_one():
    cfg = Config()
    world = World(load_scenario("map_init_three"))
    cam = ColorCamera(world, cfg.camera, dataclasses.replace(cfg.sim.camera, mount_error_deg=(0.0, 2.0, 0.0)))
    x, y, _ = world.ugv_poses["robot_1"]
    T_map_uav = pose2d(x - 0.1, y, 0.2, z=1.25)
    frame = cam.frame(0.0, T_map_uav, np.random.default_rng(2))
    nominal = ColorCamera(world, cfg.camera).T_uav_camera
    np.testing.assert_allclose(frame.T_uav_camera, nominal)
    corners, ids, _ = _detector("DICT_5X5_1000").detectMarkers(frame.image)
    seen = corners[list(ids.ravel()).index(world.marker_ids["robot_1"])].reshape(4, 2).mean(0)
    centre = world.T_map_marker("robot_1")[:3, 3][None]
    through_true, _ = cam.rays.project(invert(cam.T_map_camera(T_map_uav)), centre)
    through_nominal, _ = cam.rays.project(invert(T_map_uav @ nominal), centre)
    assert np.linalg.norm(seen - through_true[0]) < 1.5  # [px]
    assert np.linalg.norm(seen - through_nominal[0]) > 20  # 2 deg at 1.2 m: ~40 px
