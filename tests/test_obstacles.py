"""pipeline/obstacles.py on synthetic depth frames with known answers (tests/obstacle_synth.py)."""

from __future__ import annotations

import math
import time

import numpy as np
import open3d as o3d
import pytest

from obstacle_synth import (T_UAV_CAMERA, Scene, Thing, build_raycaster, intrinsics, render_depth,
                            straight_poses, uav_pose)
from pipeline.frames import PoseBuffer
from pipeline.obstacle_map import ObstacleMapper
from pipeline.obstacles import (DepthFrame, NoPose, ObstacleParams, UgvFootprint, _block_mean,
                                _fit_ground_plane, deproject, depth_to_metres, segment)
from pipeline.params import ParamError

K = intrinsics()
THESIS = ObstacleParams(mode="thesis")
DEFAULT = ObstacleParams(mode="default")


def hover(x: float, y: float, **kw) -> PoseBuffer:
    buf = PoseBuffer(max_age_s=1e6)
    for t in np.arange(0.0, 2.0, 0.01):
        buf.insert(float(t), uav_pose(x, y, **kw))
    return buf


def frame(rs, poses: PoseBuffer, t: float, seed: int, **noise) -> DepthFrame:
    depth = render_depth(rs, poses.at(t), K, rng=np.random.default_rng(seed), **{"s": 0.08, **noise})
    return DepthFrame(depth, K, T_UAV_CAMERA, t)


def nearest(clusters, xy):
    return min(clusters, key=lambda c: math.dist(c.center, xy))


@pytest.fixture(autouse=True)
def _seed_open3d():
    o3d.utility.random.seed(7)  # Open3D's RANSAC samples at random


BOXES = [Thing((0.9, 1.0), (0.05, 0.05), 0.05), Thing((1.3, 1.0), (0.10, 0.10), 0.10),
         Thing((1.6, 1.35), (0.05, 0.05), 0.15)]
HOLE = Thing((1.0, 1.5), (0.20, 0.20), -0.10)


@pytest.fixture(scope="module")
def flat_world():
    return build_raycaster(Scene(size=(2.4, 2.4), things=BOXES + [HOLE]))


# --- stages ----------------------------------------------------------------------------------

def test_depth_units_and_invalid_pixels():
    mm = np.array([[1250, 0], [65535, 1]], dtype=np.uint16)
    np.testing.assert_allclose(depth_to_metres(mm), [[1.25, 0], [65.535, 0.001]], rtol=1e-6)
    m = np.array([[1.25, np.nan], [np.inf, -1.0], [0.0, 20.0]], dtype=np.float32)
    np.testing.assert_allclose(depth_to_metres(m), [[1.25, 0], [0, 0], [0, 0]])
    with pytest.raises(ValueError, match="depth dtype"):
        depth_to_metres(np.ones((2, 2), dtype=np.int32))
    with pytest.raises(ValueError, match="shape"):
        depth_to_metres(np.ones(4, dtype=np.float32))


def test_deproject_pinhole():
    Kp = np.array([[100.0, 0, 2.0], [0, 200.0, 1.0], [0, 0, 1]])
    d = np.zeros((3, 5), dtype=np.float32)
    d[1, 2] = 2.0  # on the principal point
    d[2, 4] = 1.0  # two pixels right, one down
    pts = deproject(d, Kp)
    np.testing.assert_allclose(pts, [[0, 0, 2.0], [0.02, 0.005, 1.0]])


def test_block_mean_ignores_invalid_pixels():
    d = np.full((4, 4), 2.0, dtype=np.float32)
    d[0, 0] = 0.0  # one of four invalid: mean of the other three
    d[2:, 2:] = [[1.0, 3.0], [0.0, 0.0]]  # half invalid: still a block
    d[2:, :2] = [[5.0, 0.0], [0.0, 0.0]]  # three of four invalid: no data
    mean, count = _block_mean(d, 2, 1.0)
    np.testing.assert_allclose(mean, [[2.0, 2.0], [0.0, 2.0]])
    np.testing.assert_allclose(count, [[3, 4], [0, 2]])


def test_block_straddling_a_depth_edge_is_dropped():
    d = np.full((2, 6), 1.25, dtype=np.float32)
    d[0, 0] = 1.19  # one pixel 6 cm up: spread 2.6 cm, under 0.02 * 1.235^2 = 3.05 cm: kept
    d[:, 2] = 1.05  # half the block on a box 20 cm tall (spread 10 cm): a flying pixel, dropped
    d[0, 4] = 1.253  # noise
    mean, count = _block_mean(d, 2, 0.02)
    np.testing.assert_allclose(mean, [[1.235, 0.0, 1.25075]], rtol=1e-6)
    np.testing.assert_allclose(count, [[4, 0, 4]])


def test_ground_prior_fits_tilted_floor_despite_obstacles():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 2, 20000), rng.uniform(0, 1, 20000)
    z = 0.01 * x - 0.02 * y + 0.005 + rng.normal(0, 0.002, x.size)
    box = (np.abs(x - 1) < 0.2) & (np.abs(y - 0.5) < 0.2)
    z[box] += 0.04  # an obstacle inside the prior band
    z[:2000] = rng.uniform(0.1, 0.2, 2000)  # tall things outside it
    a, b, c = _fit_ground_plane(x, y, z, DEFAULT)
    assert abs(a - 0.01) < 1e-3 and abs(b + 0.02) < 1e-3 and abs(c - 0.005) < 1e-3


def test_ground_too_steep_or_missing_falls_back_to_z0():
    # no plane (the segmentation then takes z = 0, and the mount's self-calibration skips the frame)
    x, y = np.meshgrid(np.linspace(0, 1, 50), np.linspace(0, 1, 50))
    assert _fit_ground_plane(x.ravel(), y.ravel(), 0.5 * x.ravel() - 0.02, DEFAULT) is None
    assert _fit_ground_plane(x.ravel(), y.ravel(), np.full(x.size, 0.5), DEFAULT) is None
    tilted = _fit_ground_plane(x.ravel(), y.ravel(), 0.01 * x.ravel() - 0.005, DEFAULT)
    np.testing.assert_allclose(tilted, (0.01, 0.0, -0.005), atol=1e-6)


# --- whole pipelines -------------------------------------------------------------------------

@pytest.mark.parametrize("params", [THESIS, DEFAULT], ids=["thesis", "default"])
def test_boxes_and_hole_found_with_their_heights(flat_world, params):
    poses = hover(1.25, 1.2)
    res = segment(frame(flat_world, poses, 0.5, 1), poses, now_s=0.6, params=params, timer=time.perf_counter)
    for b in BOXES:
        c = nearest(res.clusters, b.center)
        assert math.dist(c.center, b.center) < 0.02, (b, c.center)
        if params.mode == "default":
            assert abs(c.height_m - b.height) < 0.012
    hole = nearest(res.clusters, HOLE.center)
    assert math.dist(hole.center, HOLE.center) < 0.05 and hole.height_m < -0.05
    if params.mode == "default":  # nothing else (the thesis's noise clusters are bench matter)
        things = BOXES + [HOLE]
        assert all(min(math.dist(c.center, t.center) for t in things) < 0.08 for c in res.clusters)
    assert res.points.shape[1] == 3 and len(res.labels) == len(res.points) == len(res.heights)
    assert set(res.timings) >= {"deproject", "total"} and res.timings["total"] > 0  # timed by the caller's clock


def test_default_reports_free_floor_but_not_obstacles(flat_world):
    poses = hover(1.25, 1.2)
    res = segment(frame(flat_world, poses, 0.5, 2), poses, now_s=0.5, params=DEFAULT)
    fl = res.floor
    rc = fl.grid.world_to_cell(np.array([[1.2, 0.6], [1.3, 1.0], [1.0, 1.5]]))
    assert fl.free[rc[0, 0], rc[0, 1]]  # plain floor
    assert not fl.free[rc[1, 0], rc[1, 1]]  # top of the 10 cm box
    assert not fl.free[rc[2, 0], rc[2, 1]]  # bottom of the hole
    assert fl.free.sum() > 0.5 * fl.seen.sum()


def test_latest_transform_misplaces_obstacles_and_the_stamp_does_not(flat_world):
    """UAV at 0.10 m/s, frame processed 0.2 s after capture: the thesis's 'latest' transform
    shifts the cloud by 2 cm along the flight; the pose at the stamp does not."""
    poses, _ = straight_poses((1.0, 1.2), (1.6, 1.2), speed=0.10)
    fr = frame(flat_world, poses, 2.0, 3)
    big = BOXES[1]
    cx = {p.mode: nearest(segment(fr, poses, now_s=2.2, params=p).clusters, big.center).center[0]
          for p in (THESIS, DEFAULT)}
    assert abs(cx["default"] - big.center[0]) < 0.005
    assert abs(cx["thesis"] - cx["default"] - 0.02) < 0.006


def test_ugv_removed_but_not_the_obstacle_beside_it():
    """A 5 cm box 4 cm from a UGV whose estimate is 1.5 cm off: the UGV goes, the box stays."""
    ugv = (1.2, 1.2)
    box = Thing((ugv[0] + 0.105 + 0.04 + 0.025, ugv[1]), (0.05, 0.05), 0.05)
    rs = build_raycaster(Scene(size=(2.4, 2.4), things=[box], ugvs=[ugv]))
    poses = hover(1.25, 1.25)
    fr = frame(rs, poses, 0.5, 4)
    est = (UgvFootprint("robot_1", ugv[0] - 0.01, ugv[1] + 0.011),)
    res = segment(fr, poses, now_s=0.5, ugvs=est, params=DEFAULT)
    assert len(res.clusters) == 1
    c = res.clusters[0]
    assert math.dist(c.center, box.center) < 0.015 and abs(c.height_m - 0.05) < 0.012
    # without the UGV estimate the UGV itself is an obstacle
    blind = segment(fr, poses, now_s=0.5, params=DEFAULT)
    assert np.hypot(*(blind.points[:, :2] - ugv).T).min() < 0.03


def test_ugv_remnant_beyond_the_margin_is_gated_away():
    """The estimate 4.5 cm off: the far rim of the UGV sticks out of the grown footprint, but it
    touches it and lies wholly within the gate, so it goes too; nothing is left."""
    ugv = (1.2, 1.2)
    rs = build_raycaster(Scene(size=(2.4, 2.4), ugvs=[ugv]))
    poses = hover(1.25, 1.25)
    fr = frame(rs, poses, 0.5, 9)
    est = (UgvFootprint("robot_1", ugv[0] + 0.045, ugv[1]),)
    assert segment(fr, poses, now_s=0.5, ugvs=est, params=DEFAULT).clusters == ()
    no_gate = segment(fr, poses, now_s=0.5, ugvs=est, params=ObstacleParams(ugv_gate_m=0.0))
    assert len(no_gate.clusters) >= 1 and all(c.center[0] < ugv[0] for c in no_gate.clusters)


def test_thesis_knn_deletes_a_real_obstacle_when_the_ugv_is_out_of_view(flat_world):
    poses = hover(1.25, 1.2)
    fr = frame(flat_world, poses, 0.5, 5)
    far = (UgvFootprint("robot_1", 2.3, 2.3),)  # out of view

    def run(params, ugvs):
        o3d.utility.random.seed(7)  # the same RANSAC planes with and without the UGV
        return segment(fr, poses, now_s=0.5, ugvs=ugvs, params=params).clusters

    alone, with_ugv = run(THESIS, ()), run(THESIS, far)
    nearest_to_ugv = min(alone, key=lambda c: np.hypot(*(c.xy - (2.3, 2.3)).T).min())
    assert len(with_ugv) == len(alone) - 1
    assert all(math.dist(c.center, nearest_to_ugv.center) > 1e-9 for c in with_ugv)
    assert min(math.dist(nearest_to_ugv.center, b.center) for b in BOXES) < 0.02  # a real box
    assert len(run(DEFAULT, far)) == len(run(DEFAULT, ())) == len(BOXES) + 1


@pytest.mark.parametrize("params", [THESIS, DEFAULT], ids=["thesis", "default"])
@pytest.mark.parametrize("depth", [
    np.zeros((480, 848), dtype=np.uint16),
    np.full((480, 848), np.nan, dtype=np.float32),
    np.zeros((0, 0), dtype=np.float32),
    np.full((4, 4), 1.25, dtype=np.float32),  # too few points for a plane
], ids=["all-invalid", "all-nan", "empty", "tiny"])
def test_frames_without_data_give_empty_results(params, depth):
    poses = hover(1.0, 1.0)
    res = segment(DepthFrame(depth, K, T_UAV_CAMERA, 0.5), poses, now_s=0.5, params=params)
    assert res.points.shape == (0, 3) and res.clusters == ()


def test_bad_inputs_are_named():
    poses = hover(1.0, 1.0)
    d = np.ones((48, 84), dtype=np.float32)
    with pytest.raises(ValueError, match="K must be"):
        segment(DepthFrame(d, np.eye(2), T_UAV_CAMERA, 0.5), poses, now_s=0.5)
    with pytest.raises(ValueError, match="T_uav_camera"):
        segment(DepthFrame(d, K, np.eye(3), 0.5), poses, now_s=0.5)
    with pytest.raises(NoPose, match="outside the pose history"):
        segment(DepthFrame(d, K, T_UAV_CAMERA, 5.0), poses, now_s=5.0)
    with pytest.raises(NoPose, match="empty"):
        segment(DepthFrame(d, K, T_UAV_CAMERA, 0.5), PoseBuffer(), now_s=0.5, params=THESIS)


UNEVEN = [Thing((0.9, 1.4), (0.10, 0.10), 0.03), Thing((1.5, 0.9), (0.08, 0.08), 0.05)]


@pytest.fixture(scope="module")
def uneven_world():
    return build_raycaster(Scene(size=(2.4, 2.4), things=UNEVEN, uneven_amplitude_m=0.02))


@pytest.mark.parametrize("floor", ["uneven", "auto"])
def test_uneven_floor_default_finds_3cm_where_thesis_floods(uneven_world, floor):
    poses = hover(1.2, 1.2)
    fr = frame(uneven_world, poses, 0.5, 6)

    def false(res):
        return [c for c in res.clusters if min(math.dist(c.center, t.center) for t in UNEVEN) > 0.08]

    thesis = segment(fr, poses, now_s=0.5, params=THESIS)
    flat = segment(fr, poses, now_s=0.5, params=ObstacleParams(floor="flat"))
    default = segment(fr, poses, now_s=0.5, params=ObstacleParams(floor=floor))
    assert len(false(thesis)) >= 3 and len(false(flat)) >= 3  # one plane cannot fit it
    assert false(default) == []
    for t in UNEVEN:  # a box stands on the highest floor under it: its top is up to 1 cm higher
        c = nearest(default.clusters, t.center)
        assert math.dist(c.center, t.center) < 0.02 and -0.005 < c.height_m - t.height < 0.018


# --- live parameters -------------------------------------------------------------------------

def test_parameter_change_applies_to_the_next_frame(flat_world):
    poses = hover(1.25, 1.2)
    frames = [frame(flat_world, poses, t, 10 + i) for i, t in enumerate((0.5, 0.6))]
    mapper = ObstacleMapper(DEFAULT)
    first = mapper.process(frames[0], poses, now_s=0.5)
    assert len(first.clusters) == len(BOXES) + 1
    mapper.set_params({"plane_threshold_m": 0.08, "min_cluster_points": 200})
    second = mapper.process(frames[1], poses, now_s=0.6)
    # only the 10 and 15 cm boxes and the 10 cm deep hole clear 8 cm
    assert len(second.clusters) == 3
    assert mapper.params.plane_threshold_m == 0.08


def test_rejected_change_changes_nothing():
    mapper = ObstacleMapper(DEFAULT)
    store = mapper.store
    with pytest.raises(ParamError) as e:
        mapper.set_params({"voxel_m": 0.02, "dbscan_eps_m": -1.0})
    assert e.value.key == "obstacles.dbscan_eps_m" and "[0.002, 0.5]" in e.value.allowed
    with pytest.raises(ParamError, match="unknown key"):
        mapper.set_params({"plane_threshold": 0.01})
    with pytest.raises(ParamError, match="must be one of"):
        mapper.set_params({"floor": "bumpy"})
    assert mapper.params == DEFAULT and mapper.store is store
    mapper.set_params({"mode": "thesis"})
    assert type(mapper.store).__name__ == "PointAccumulator"


def test_auto_floor_keeps_one_plane_under_a_wide_low_platform():
    """A 60 x 60 x 5 cm platform fills several ground cells: a local ground would absorb it;
    `auto` sees a flat floor and keeps the plane, so the platform is one obstacle."""
    plat = Thing((1.2, 1.2), (0.6, 0.6), 0.05)
    rs = build_raycaster(Scene(size=(2.4, 2.4), things=[plat]))
    poses = hover(1.25, 1.2)
    res = segment(frame(rs, poses, 0.5, 8), poses, now_s=0.5, params=ObstacleParams(floor="auto"))
    assert len(res.clusters) == 1
    c = res.clusters[0]
    assert math.dist(c.center, plat.center) < 0.01 and abs(c.height_m - 0.05) < 0.012
    x0, y0, x1, y1 = c.bbox
    assert abs((x1 - x0) - 0.6) < 0.03 and abs((y1 - y0) - 0.6) < 0.03
