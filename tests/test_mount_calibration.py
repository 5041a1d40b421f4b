"""The camera's tilt from the survey's floor (pipeline/mount_calibration.py) and every marker
reading placed again through the calibrated mount (pipeline/localization.py remount)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.frames import R_BODY_DOWNCAM, pose2d, transform
from pipeline.obstacle_map import ObstacleMapper
from pipeline.obstacles import ObstacleParams
from pipeline.mount_calibration import FloorTilts, MountTilt, calibrated_mount, estimate_tilt, floor_observation
from tests.test_localization import T_UAV_CAMERA, errors, estimator, fly


def _attitudes(rng, n):
    """UAV attitudes over a survey: any heading, a few degrees of roll and pitch."""
    return Rotation.from_euler("ZYX", np.column_stack([rng.uniform(-np.pi, np.pi, n),
                                                       np.radians(rng.normal(0, 2.0, (n, 2)))]))


def test_a_level_floor_under_a_level_uav_shows_no_tilt():
    g, m = floor_observation(pose2d(1.0, 2.0, 0.7, z=1.25), (0.0, 0.0, 0.01))
    assert np.allclose(g, [0, 0, 1]) and np.allclose(m, [0, 0, 1])


def test_the_tilt_is_recovered_through_noise_and_outliers_and_yaw_stays_out():
    rng = np.random.default_rng(4)
    C = Rotation.from_rotvec(np.radians([0.4, -0.3, 0.0]))
    R = _attitudes(rng, 400)
    g = R.inv().apply([0, 0, 1])
    noise = Rotation.from_rotvec(np.radians(rng.normal(0, 0.2, (400, 3))))
    m = noise.apply(C.apply(g))
    m[:40] = Rotation.from_rotvec(np.radians(rng.normal(0, 3.0, (40, 3)))).apply(m[:40])  # 10 % bad floor fits
    tilt = estimate_tilt(np.stack([g, m], axis=1))
    assert tilt.roll_deg == pytest.approx(0.4, abs=0.05) and tilt.pitch_deg == pytest.approx(-0.3, abs=0.05)
    assert 0 < tilt.roll_sigma_deg < 0.05 and tilt.frames == 400


def test_floor_planes_seen_through_a_tilted_mount_give_that_tilt_back():
    # the floor z = 0 seen by a camera whose true mount is turned by E but taken as nominal
    rng = np.random.default_rng(1)
    E = Rotation.from_rotvec(np.radians([0.5, 0.25, 0.0]))
    tilts = FloorTilts()
    for R in _attitudes(rng, 60):
        # the map's up through the true chain, then back through the estimate's nominal chain
        up_cam = (R * E).inv().apply([0, 0, 1])
        n_used = R.apply(up_cam)
        a, b = -n_used[0] / n_used[2], -n_used[1] / n_used[2]
        tilts.add(transform(R.as_matrix(), (0, 0, 1.25)), (a, b, 0.0))
    tilt = tilts.tilt()
    assert tilt.roll_deg == pytest.approx(-0.5, abs=0.01) and tilt.pitch_deg == pytest.approx(-0.25, abs=0.01)
    # the calibrated mount turns the nominal one by E
    T = calibrated_mount(transform(R_BODY_DOWNCAM, (0.05, 0, -0.06)), tilt)
    assert np.allclose(T[:3, :3], E.as_matrix() @ R_BODY_DOWNCAM, atol=1e-6)
    assert np.allclose(T[:3, 3], (0.05, 0, -0.06))


def test_too_few_floors_is_an_error_that_says_so():
    with pytest.raises(ValueError, match="2 floor observations"):
        estimate_tilt(np.zeros((2, 2, 3)))


@pytest.mark.parametrize("name", ["default", "thesis"])
def test_remount_places_every_reading_again_as_the_true_mount_would_have(name):
    ugv = (0.85, 1.4, np.radians(30.0))
    E = Rotation.from_rotvec(np.radians([0.6, -0.4, 0.0])).as_matrix()
    wrong = T_UAV_CAMERA.copy()
    wrong[:3, :3] = E.T @ wrong[:3, :3]  # what the estimator believes; the readings are taken through T_UAV_CAMERA
    est = estimator(name)
    est.T_uav_camera = wrong
    fly(est, {3: ugv}, seconds=10.0)
    before = errors(est, 3, ugv)[0]
    truth = fly(estimator(name), {3: ugv}, seconds=10.0)
    est.remount(T_UAV_CAMERA)
    assert before > 0.005  # 0.7 deg at 1.25 m
    r, t = est.result(3), truth.result(3)
    assert (r.x, r.y, r.yaw) == pytest.approx((t.x, t.y, t.yaw), abs=1e-6)
    assert r.readings == t.readings


def test_mount_tilt_reports_itself_rounded():
    d = MountTilt(0.123456, -0.2, 0.01, 0.02, 40, 0.25).as_dict()
    assert d["roll_deg"] == 0.1235 and d["frames"] == 40


def test_obstacle_points_are_placed_again_as_the_true_mount_would_have():
    # a box top 0.2 m up seen straight down from 1.19 m through a mount turned by E, the UAV on a
    # lane at heading 90 deg: placed through the nominal mount it is ~2 cm off; replaced, within 1 mm
    E = Rotation.from_rotvec(np.radians([0.8, -0.6, 0.0]))
    tilts = FloorTilts()
    R = Rotation.from_euler("z", 90, degrees=True)
    for y in np.linspace(0.5, 2.5, 40):
        up_cam = (R * E).inv().apply([0, 0, 1])
        n_used = R.apply(up_cam)
        tilts.add(transform(R.as_matrix(), (0.8, y, 1.25)), (-n_used[0] / n_used[2], -n_used[1] / n_used[2], 0.0),
                  camera_z_m=1.19)
    tilt = tilts.tilt()
    c, p_true = np.array([0.8, 1.5, 1.19]), np.array([0.8, 1.5, 0.2])
    # the ray to the true point, taken through the nominal mount
    v = (R * E).as_matrix().T @ (p_true - c)
    seen = c + R.as_matrix() @ v
    assert np.linalg.norm(seen - p_true) > 0.015
    back = tilts.replaced(seen[None], tilt)[0]
    assert np.linalg.norm(back[:2] - p_true[:2]) < 0.001


@pytest.mark.parametrize("mode", ["default", "thesis"])
def test_the_fused_obstacles_move_with_their_evidence(mode):
    params = ObstacleParams(mode=mode)
    mapper = ObstacleMapper(params)
    pts = np.array([[1.0 + 0.01 * i, 2.0 + 0.01 * j, 0.1] for i in range(10) for j in range(10)])
    mapper.store.seed(pts, np.full(len(pts), 0.1), params)
    before = mapper.clusters()
    mapper.moved(lambda p: p + np.array([0.03, -0.02, 0.0]))
    after = mapper.clusters()
    assert len(before) == len(after) == 1
    assert after[0].center == pytest.approx(np.asarray(before[0].center) + [0.03, -0.02], abs=1e-6)
