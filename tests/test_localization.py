"""UGV initial poses from marker readings: the chain of eq. 3.1, the thesis's Algorithm 1 with its
faults, and the default estimator, against the poses the readings were made from."""

import dataclasses

import cv2
import numpy as np
import pytest

from pipeline.frames import R_BODY_DOWNCAM, PoseBuffer, invert, pose2d, transform, wrap_angle
from pipeline.localization import LocalizationParams, NotLocalized, make_estimator
from pipeline.markers import MarkerDetector, camera_matrix, marker_object_points, render_markers, solve_marker_pose
from pipeline.params import ParamError, updated

W, H = 1280, 720
K = camera_matrix(W, H, 69.0)
P = LocalizationParams()
T_UAV_CAMERA = transform(R_BODY_DOWNCAM, (0.05, 0.0, -0.06))
TOP = 0.195  # marker height above the floor [m]


def marker_in_map(ugv, params=P):
    """The marker mounted as both estimators assume: +x along the UGV's, centre `offset` behind."""
    return pose2d(*ugv) @ pose2d(-params.marker_offset_m, 0.0, 0.0, z=TOP)


def reading(T_map_uav, T_map_marker, marker_id, rng, *, noise_px=0.1, params=P):
    """A detection as the camera at T_map_uav makes it: projected corners plus noise, through IPPE."""
    T_cm = invert(T_map_uav @ T_UAV_CAMERA) @ T_map_marker
    uv = (marker_object_points(params.marker_size_m) @ T_cm[:3, :3].T + T_cm[:3, 3]) @ K.T
    corners = uv[:, :2] / uv[:, 2:] + rng.normal(0, noise_px, (4, 2))
    d = solve_marker_pose(marker_id, corners, K=K, dist=None,
                          params=dataclasses.replace(params, min_ambiguity_ratio=1.0), image_size=(W, H))
    assert not hasattr(d, "reason"), d
    return d


def fly(est, ugvs, *, speed=0.10, latency=0.0, seconds=12.0, rate=15.0, seed=0, noise_px=0.1,
        height=1.25, start=(0.8, 0.9), poses=None):
    """The UAV flies along +y; every frame is handed to `est` `latency` s after its capture."""
    rng = np.random.default_rng(seed)
    poses = PoseBuffer(max_age_s=120.0) if poses is None else poses

    def uav(t):
        return pose2d(start[0], start[1] + speed * t, 0.0, z=height)

    t = 0.0
    for k in range(int(seconds * 50) + 50):
        poses.insert(k * 0.02, uav(k * 0.02))
    while t <= seconds:
        dets = []
        for mid, ugv in ugvs.items():
            T_cm = invert(uav(t) @ T_UAV_CAMERA) @ marker_in_map(ugv)
            uv = T_cm[:3, 3] @ K.T
            u, v = uv[:2] / uv[2]
            if 100 < u < W - 100 and 100 < v < H - 100:
                dets.append(reading(uav(t), marker_in_map(ugv), mid, rng, noise_px=noise_px))
        est.add(dets, stamp_s=t, now_s=t + latency, poses=poses)
        t += 1.0 / rate
    return est


def hover(T_map_uav, seconds=30.0):
    """The pose history of a UAV holding still at T_map_uav."""
    poses = PoseBuffer(max_age_s=120.0)
    for k in range(int(seconds * 10) + 1):
        poses.insert(0.1 * k, T_map_uav)
    return poses


def errors(est, mid, ugv):
    r = est.result(mid)
    return float(np.hypot(r.x - ugv[0], r.y - ugv[1])), float(abs(np.degrees(wrap_angle(r.yaw - ugv[2]))))


def estimator(name, ids=(3,), **changes):
    return make_estimator(dataclasses.replace(P, estimator=name, **changes), T_UAV_CAMERA, ids)


@pytest.mark.parametrize("name", ["thesis", "default"])
def test_chain_map_uav_camera_marker_gives_the_ugv_centre(name):
    """Hovering (no motion, so latest = at the stamp): both land on the true centre."""
    ugv = (1.3, 0.7, np.radians(-63.0))
    est = fly(estimator(name), {3: ugv}, speed=0.0, start=(1.2, 0.8), seconds=8.0)
    pos, yaw = errors(est, 3, ugv)
    assert pos < 0.002 and yaw < 0.3
    r = est.result(3)
    assert r.estimator == name
    assert np.allclose(r.T_map_base[:2, 3], r.pose[:2])
    assert r.marker_position[2] == pytest.approx(TOP, abs=0.01)
    assert r.covariance.shape == (3, 3) and np.all(np.linalg.eigvalsh(r.covariance) >= -1e-12)


def test_latest_pose_while_moving_is_the_thesis_error_and_the_stamp_removes_it():
    """0.10 m/s and frames 0.25 s late: the thesis lands 2.5 cm behind along the flight."""
    ugv = (0.8, 1.5, np.radians(40.0))
    th = fly(estimator("thesis"), {3: ugv}, latency=0.25)
    de = fly(estimator("default"), {3: ugv}, latency=0.25)
    r = th.result(3)
    assert r.y - ugv[1] == pytest.approx(0.025, abs=0.004)  # along y, the flight direction
    assert abs(r.x - ugv[0]) < 0.003
    assert errors(de, 3, ugv)[0] < 0.003


def test_thesis_gate_needs_more_than_ten_readings_and_more_than_five_seconds():
    est = estimator("thesis")
    poses = PoseBuffer()
    poses.insert(0.0, pose2d(0.8, 1.5, 0.0, z=1.25))
    rng = np.random.default_rng(1)
    ugv = (0.8, 1.5, 0.3)
    mk = lambda: [reading(pose2d(0.8, 1.5, 0.0, z=1.25), marker_in_map(ugv), 3, rng)]  # noqa: E731
    for k in range(10):  # 10 readings over 6 s: "length > 10" not yet
        est.add(mk(), stamp_s=0.6 * k, now_s=0.6 * k + 0.6, poses=poses)
    assert not est.ready(3)
    assert "10 readings, needs more than 10" in est.status(3).reason
    assert est.add(mk(), stamp_s=6.0, now_s=6.6, poses=poses) == [3]
    assert est.ready(3) and est.result(3).readings == 11

    est = estimator("thesis")
    for k in range(11):  # 11 readings within exactly 5 s: "timeElapsed > 5 s" not yet
        est.add(mk(), stamp_s=0.5 * k, now_s=0.5 * k, poses=poses)
    assert not est.ready(3)
    assert "seen for 5.0 s, needs more than 5.0 s" in est.status(3).reason
    est.add([], stamp_s=5.1, now_s=5.1, poses=poses)  # the timer runs on frames without the marker
    assert est.ready(3)


def test_thesis_keeps_a_reading_only_when_it_differs_and_freezes_when_published():
    est = estimator("thesis")
    poses = PoseBuffer()
    poses.insert(0.0, pose2d(0.8, 1.5, 0.0, z=1.25))
    rng = np.random.default_rng(2)
    d = reading(pose2d(0.8, 1.5, 0.0, z=1.25), marker_in_map((0.8, 1.5, 0.0)), 3, rng)
    for k in range(20):
        est.add([d], stamp_s=0.5 * k, now_s=0.5 * k, poses=poses)
    assert est.status(3).readings == 1  # the same reading over and over counts once
    fly(est, {3: (0.8, 1.5, 0.0)}, speed=0.0, start=(0.8, 1.5), seconds=8.0, poses=poses)
    first = est.result(3)
    fly(est, {3: (0.9, 1.5, 0.0)}, speed=0.0, start=(0.8, 1.5), seconds=3.0, poses=poses)
    assert est.result(3) == first  # Algorithm 1 publishes once


def test_default_gate_is_configurable_and_keeps_refining():
    est = estimator("default", min_readings=5, min_seconds=2.0)
    poses = hover(pose2d(0.8, 1.5, 0.0, z=1.25))
    rng = np.random.default_rng(3)
    ugv = (0.8, 1.5, 2.0)
    mk = lambda: [reading(pose2d(0.8, 1.5, 0.0, z=1.25), marker_in_map(ugv), 3, rng)]  # noqa: E731
    for k in range(4):
        est.add(mk(), stamp_s=1.0 * k, now_s=1.0 * k, poses=poses)
    assert not est.ready(3) and "4 readings, needs at least 5" in est.status(3).reason
    est.add(mk(), stamp_s=4.0, now_s=4.0, poses=poses)
    assert est.ready(3) and est.result(3).readings == 5
    est.add(mk(), stamp_s=4.0, now_s=4.5, poses=poses)  # the same frame twice counts once
    for k in range(5, 9):
        est.add(mk(), stamp_s=1.0 * k, now_s=1.0 * k, poses=poses)
    assert est.result(3).readings == 9


@pytest.mark.parametrize("yaw_deg", [179.0, -179.0, 180.0])
def test_yaw_near_180_is_right_by_default(yaw_deg):
    ugv = (0.8, 1.5, np.radians(yaw_deg))
    est = fly(estimator("default"), {3: ugv}, noise_px=0.3, seed=4)
    pos, yaw = errors(est, 3, ugv)
    assert pos < 0.005 and yaw < 0.5


def test_thesis_quaternion_mean_flips_between_179_and_minus_179():
    """Readings at +179 and -179 deg (a UGV at 180 deg): the raw component mean cancels."""
    est = estimator("thesis")
    de = estimator("default")
    T_uav = pose2d(0.8, 1.5, 0.0, z=1.25)
    poses = hover(T_uav)
    rng = np.random.default_rng(5)
    for k in range(24):
        ugv = (0.8, 1.5, np.radians(179.0 if k % 2 else -179.0))
        d = [reading(T_uav, marker_in_map(ugv), 3, rng)]
        est.add(d, stamp_s=0.25 * k, now_s=0.25 * k, poses=poses)
        de.add(d, stamp_s=0.25 * k, now_s=0.25 * k, poses=poses)
    truth = (0.8, 1.5, np.pi)
    assert errors(est, 3, truth)[1] > 45.0  # the published yaw is far off
    assert errors(est, 3, truth)[0] > 0.05  # and eq. 3.2 then puts the centre on the wrong side
    pos, yaw = errors(de, 3, truth)
    assert pos < 0.005 and yaw < 0.3


def test_default_rejects_outliers_and_weights_the_views():
    ugv = (0.8, 1.5, 0.5)
    T_uav = pose2d(0.8, 1.5, 0.0, z=1.25)
    poses = hover(T_uav)
    rng = np.random.default_rng(6)
    de, th = estimator("default"), estimator("thesis")
    for k in range(40):
        bad = k % 10 == 3  # a misread frame: 25 cm and 20 deg off
        truth = (ugv[0] + (0.25 if bad else 0.0), ugv[1], ugv[2] + (0.35 if bad else 0.0))
        d = [reading(T_uav, marker_in_map(truth), 3, rng)]
        for e in (de, th):
            e.add(d, stamp_s=0.2 * k, now_s=0.2 * k, poses=poses)
    r = de.result(3)
    assert r.outliers == 4 and r.readings == 36
    assert errors(de, 3, ugv)[0] < 0.003 and errors(de, 3, ugv)[1] < 0.3
    assert errors(th, 3, ugv)[0] > 0.01  # the plain mean takes them in


def test_poorer_views_weigh_less():
    """Half the readings from the image corner with a 4 mm bias: the estimate stays nearer the good half."""
    ugv = (0.8, 1.5, 0.5)
    centre = pose2d(0.7, 1.5, 0.0, z=1.25)  # marker near the image centre
    corner = pose2d(0.45, 1.95, 0.0, z=1.25)  # near the image corner
    poses = PoseBuffer()
    for k in range(20):
        poses.insert(float(k), corner if k % 2 else centre)
    rng = np.random.default_rng(7)
    est = estimator("default")
    for k in range(20):
        off = 0.004 if k % 2 else 0.0
        d = reading(corner if k % 2 else centre, marker_in_map((ugv[0] + off, ugv[1], ugv[2])), 3, rng,
                    noise_px=0.02)
        est.add([d], stamp_s=float(k), now_s=float(k), poses=poses)
    r = est.result(3)
    assert r.x - ugv[0] < 0.0015  # an unweighted mean would sit at +2 mm


def test_never_seen_and_unknown_say_which_and_why():
    ugv = (0.8, 1.5, 0.0)
    est = fly(estimator("default", ids=(3, 8)), {3: ugv}, seconds=8.0)
    assert est.ready(3) and not est.ready(8)
    with pytest.raises(NotLocalized, match="marker 8 never seen") as e:
        est.result(8)
    assert e.value.marker_id == 8
    assert est.status(8).state == "never_seen"
    assert set(est.results()) == {3}
    with pytest.raises(NotLocalized, match="marker 5 is not one of the expected ids"):
        est.result(5)


def test_frames_without_a_uav_pose_are_dropped_and_counted():
    est = estimator("default")
    poses = PoseBuffer()
    rng = np.random.default_rng(8)
    T_uav = pose2d(0.8, 1.5, 0.0, z=1.25)
    d = [reading(T_uav, marker_in_map((0.8, 1.5, 0.0)), 3, rng)]
    est.add(d, stamp_s=1.0, now_s=1.2, poses=poses)  # empty history
    poses.insert(2.0, T_uav)
    poses.insert(3.0, T_uav)
    est.add(d, stamp_s=1.5, now_s=3.2, poses=poses)  # before the history starts
    st = est.status(3)
    assert st.state == "never_seen" and "2 frames had no UAV pose" in st.reason


def test_two_ugvs_at_once():
    ugvs = {3: (0.7, 1.4, 1.0), 11: (1.0, 1.6, -2.5)}
    est = fly(estimator("default", ids=(3, 11)), ugvs, latency=0.25)
    for mid, ugv in ugvs.items():
        assert errors(est, mid, ugv)[0] < 0.004


def test_parameters_are_checked():
    with pytest.raises(ParamError, match="estimator"):
        updated(P, {"estimator": "median"})
    with pytest.raises(ParamError, match="min_readings"):
        updated(P, {"min_readings": 0})
    with pytest.raises(ValueError, match="T_uav_camera"):
        make_estimator(P, np.eye(3), [3])


@pytest.mark.slow
def test_rendered_flight_end_to_end():
    """Real cv2.aruco on rendered frames along a lane, frames 0.25 s late: default beats thesis."""
    ugv = (0.8, 1.5, np.radians(150.0))
    T_map_marker = marker_in_map(ugv)
    det = MarkerDetector(P, K, expected_ids=[3])
    th, de = estimator("thesis"), estimator("default")
    poses = PoseBuffer(max_age_s=60.0)
    uav = lambda t: pose2d(0.85, 1.0 + 0.1 * t, 0.0, z=1.25)  # noqa: E731
    for k in range(700):
        poses.insert(0.02 * k, uav(0.02 * k))
    rng = np.random.default_rng(9)
    for k in range(100):
        t = k / 10.0
        T_cm = invert(uav(t) @ T_UAV_CAMERA) @ T_map_marker
        img = render_markers(K, (W, H), [(3, T_cm)], dictionary_name=P.dictionary, marker_size_m=P.marker_size_m)
        img = np.clip(cv2.GaussianBlur(img, (0, 0), 0.8) + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
        fd = det.detect(img)
        for e in (th, de):
            e.add(fd, stamp_s=t, now_s=t + 0.25, poses=poses)
    assert errors(de, 3, ugv)[0] < 0.005 and errors(de, 3, ugv)[1] < 0.5
    assert 0.015 < errors(th, 3, ugv)[0] < 0.04
