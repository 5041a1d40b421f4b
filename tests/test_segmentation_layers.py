"""The segmentation layers (pipeline/obstacles.py `SegmentationLayers`) and the preview of a
parameter change (pipeline/segmentation.py) on rendered depth frames with known things in them
(tests/obstacle_synth.py): every layer holds the points it says, from the same run as fusion."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
import pytest

from obstacle_synth import T_UAV_CAMERA, Scene, Thing, build_raycaster, intrinsics, render_depth, uav_pose
from pipeline.frames import PoseBuffer
from pipeline.obstacle_map import ObstacleMapper
from pipeline.obstacles import LAYERS, DepthFrame, ObstacleParams, UgvFootprint, segment
from pipeline.segmentation import LatestDepth, preview

K = intrinsics()
UGV = (1.45, 0.85)
BOX = Thing((0.95, 1.05), (0.10, 0.10), 0.08)  # kept
SPECK = Thing((1.25, 1.45), (0.015, 0.015), 0.05)  # ~3 cells, ~40 depth pixels, ~5 thesis voxels at 1.25 m
TOWER = Thing((0.80, 1.50), (0.12, 0.12), 0.35)  # its top is above max_height_m (0.2)


@pytest.fixture(autouse=True)
def _seed_open3d():
    o3d.utility.random.seed(7)


@pytest.fixture(scope="module")
def world():
    return build_raycaster(Scene(size=(2.4, 2.4), things=[BOX, SPECK, TOWER], ugvs=[UGV]))


def hover(x: float = 1.2, y: float = 1.2) -> PoseBuffer:
    buf = PoseBuffer(max_age_s=1e6)
    for t in np.arange(0.0, 1.0, 0.01):
        buf.insert(float(t), uav_pose(x, y))
    return buf


def frame(world, poses: PoseBuffer, seed: int = 1) -> DepthFrame:
    depth = render_depth(world, poses.at(0.5), K, rng=np.random.default_rng(seed), s=0.08)
    return DepthFrame(depth, K, T_UAV_CAMERA, 0.5)


def near(pts: np.ndarray, xy, r: float) -> np.ndarray:
    return np.hypot(pts[:, 0] - xy[0], pts[:, 1] - xy[1]) <= r


ESTIMATE = (UgvFootprint("robot_1", UGV[0] + 0.01, UGV[1] - 0.01),)  # 1.4 cm off, as a localized UGV


# min_cluster_points: the speck is under it, the box (~1300 depth pixels, ~140 voxels) over it
@pytest.mark.parametrize("mode, min_points", [("default", 150), ("thesis", 50)])
def test_each_layer_holds_what_it_names(world, mode, min_points):
    poses = hover()
    params = ObstacleParams(mode=mode, min_cluster_points=min_points)
    res = segment(frame(world, poses), poses, now_s=0.5, ugvs=ESTIMATE, params=params)
    L = res.layers
    assert all(getattr(L, k).dtype == np.float32 and getattr(L, k).shape[1:] == (3,) for k in LAYERS)
    # kept is exactly what goes to fusion
    np.testing.assert_allclose(L.kept, res.points, atol=1e-5)
    assert near(L.kept, BOX.center, 0.08).sum() > 20
    # ground: the floor, most of the frame, and not on the box's top
    assert len(L.ground) > 5 * len(L.kept)
    assert np.abs(L.ground[:, 2]).max() < 0.03
    assert not (near(L.ground, BOX.center, 0.03) & (L.ground[:, 2] > 0.04)).any()
    # too small: the speck, and it is not kept
    assert near(L.too_small, SPECK.center, 0.03).any()
    assert not near(L.kept, SPECK.center, 0.03).any()
    # on a UGV: the robot's top, and none of it kept
    assert near(L.on_ugv, UGV, 0.12).sum() > 20
    assert not near(L.kept, UGV, 0.10).any()
    # above the cap: the tower's top (and, per noisy thesis pixel, a little of the 19 cm UGV), nothing else
    assert (L.above_cap[:, 2] > params.max_height_m).all()
    assert near(L.above_cap, TOWER.center, 0.06).sum() > 20
    assert (near(L.above_cap, TOWER.center, 0.09) | near(L.above_cap, UGV, 0.13)).all()
    assert L.sizes() == {k: len(getattr(L, k)) for k in LAYERS}


def test_layers_come_from_the_run_that_feeds_fusion(world):
    """The mapper returns the result it fused: its layers' kept points are the fused frame's."""
    poses = hover()
    mapper = ObstacleMapper(ObstacleParams())
    res = mapper.process(frame(world, poses), poses, now_s=0.5, ugvs=ESTIMATE)
    assert len(res.layers.kept) == len(res.points) > 0


def test_a_threshold_change_previews_on_the_same_frame(world):
    """0.02 -> 0.012 m on the frame the mission kept: a fresh run on the same pose and footprints,
    as segmenting the frame anew with the pose buffer would give; same parameters: its own result."""
    poses = hover()
    fr = frame(world, poses, seed=3)
    old = ObstacleParams()
    res = segment(fr, poses, now_s=0.5, ugvs=ESTIMATE, params=old)
    latest = LatestDepth(fr, res, ESTIMATE, old, 0.5, seq=1)
    np.testing.assert_allclose(latest.T_map_uav, poses.at(0.5), atol=1e-9)
    assert preview(latest, old) is res
    assert preview(latest, ObstacleParams(fusion_hit=1.5)) is res  # fusion does not segment

    new = ObstacleParams(plane_threshold_m=0.012)
    o3d.utility.random.seed(11)
    shown = preview(latest, new)
    o3d.utility.random.seed(11)
    direct = segment(fr, poses, now_s=0.5, ugvs=ESTIMATE, params=new)
    assert shown.layers.sizes() == direct.layers.sizes()
    # a tighter threshold: fewer ground cells, more off the ground (kept or dropped as too small)
    before, after = res.layers.sizes(), shown.layers.sizes()
    assert after["ground"] < before["ground"]
    assert after["too_small"] + after["kept"] > before["too_small"] + before["kept"]


def test_thesis_preview_uses_the_pose_the_frame_was_placed_with(world):
    poses = hover()
    fr = frame(world, poses, seed=4)
    p = ObstacleParams(mode="thesis")
    res = segment(fr, poses, now_s=0.9, params=p)  # the latest pose (hovering: the same one)
    latest = LatestDepth(fr, res, (), p, 0.9, seq=1)
    shown = preview(latest, ObstacleParams(mode="thesis", min_cluster_points=5))
    assert math.isclose(float(np.median(shown.layers.ground[:, 2])), float(np.median(res.layers.ground[:, 2])),
                        abs_tol=0.002)
    assert len(shown.layers.too_small) < len(res.layers.too_small)


@pytest.mark.parametrize("mode", ["default", "thesis"])
def test_ground_heights_are_within_the_threshold_and_scale_with_it(world, mode):
    """Each ground point's height above the ground: what the 3D view shades, so that a threshold
    change shows on the ground layer even where no cell crosses it."""
    poses = hover()
    fr = frame(world, poses, seed=5)
    for thr in (0.02, 0.012):
        L = segment(fr, poses, now_s=0.5, ugvs=ESTIMATE, params=ObstacleParams(mode=mode, plane_threshold_m=thr)).layers
        assert L.ground_height.shape == (len(L.ground),)
        # thesis: Open3D refits its plane to the inliers after RANSAC, so a few lie a little beyond
        assert np.abs(L.ground_height).max() <= (1.0 if mode == "default" else 1.25) * thr + 1e-6
        assert 0.0005 < float(np.median(np.abs(L.ground_height))) < thr / 2  # noise, centred on the ground
