"""Merging UGV grids into `map` from initial poses: rotated starts, odd origins and resolutions."""

import numpy as np
import pytest

from pipeline.frames import GridMap, invert, pose2d, wrap_angle, yaw_of
from pipeline.merge import MergeFailed, estimate_relative_pose, merge_maps, resample
from pipeline.occupancy import LogOddsGrid, MappingParams, OccupancyGrid
from pipeline.params import updated
from tests import ugv_synth

WALLS = [((1.5, 0.0), (1.5, 1.2)), ((2.6, 3.0), (2.6, 1.8)), ((2.6, 1.8), (3.2, 1.8))]
WORLD = np.vstack([ugv_synth.arena(4.0, 3.0, WALLS),
                   np.array(ugv_synth.box_segments((0.5, 2.0), (0.9, 2.3))),
                   np.array(ugv_synth.box_segments((3.2, 0.5), (3.5, 0.7)))])
# Starting poses in `map` (x, y, yaw): yaw 90 and 180 deg and an odd one.
STARTS = [(0.6, 0.5, np.pi / 2), (3.4, 2.5, np.pi), (2.2, 1.0, np.radians(-135))]
# Where each robot goes while mapping (map frame).
TOURS = [[(0.6, 0.5), (0.6, 1.5), (1.2, 2.6), (2.2, 2.6)],
         [(3.4, 2.5), (3.5, 1.4), (2.2, 1.5), (2.0, 0.4)],
         [(2.2, 1.0), (3.0, 0.3), (3.7, 1.3), (1.0, 1.4)]]


def robot_grid(start, tour, resolution: float) -> OccupancyGrid:
    """Robot's own grid in its odom frame (identity at its start), with a non-zero origin."""
    T_map_odom = pose2d(*start)
    grid = LogOddsGrid(GridMap((-1.3, -0.7), resolution, 40, 30),
                       params=updated(MappingParams(), {"resolution_m": resolution}))
    for (ax, ay), (bx, by) in zip(tour[:-1], tour[1:]):
        for k in np.linspace(0, 1, 6):
            x, y = ax + k * (bx - ax), ay + k * (by - ay)
            yaw = np.arctan2(by - ay, bx - ax) if k > 0 else start[2]
            T_odom_base = invert(T_map_odom) @ pose2d(x, y, yaw)
            grid.update(ugv_synth.lidar(WORLD, x, y, yaw), ugv_synth.ANGLES, T_odom_base)
    occ = grid.to_msg()
    assert occ.grid.origin != (0.0, 0.0)
    return occ


@pytest.fixture(scope="module")
def robot_maps():
    return [robot_grid(s, t, r) for s, t, r in zip(STARTS, TOURS, (0.05, 0.04, 0.05))]


OUT = GridMap((-0.35, -0.2), 0.05, 90, 68)


def wall_and_free_scores(merged: OccupancyGrid):
    centres = merged.grid.cell_centers()
    occ = merged.occupied()
    wall_err = ugv_synth.clearance(WORLD, centres[occ])
    inside = (centres[..., 0] > 0.03) & (centres[..., 0] < 3.97) & (centres[..., 1] > 0.03) & (centres[..., 1] < 2.97)
    truth_free = inside & (ugv_synth.clearance(WORLD, centres.reshape(-1, 2)).reshape(merged.grid.shape) > 0.05)
    free = merged.free()
    iou = (free & truth_free).sum() / (free | truth_free).sum()
    return wall_err, iou


def test_merge_with_rotated_initial_poses_matches_ground_truth(robot_maps):
    merged = merge_maps(robot_maps, STARTS, OUT)
    assert merged.grid == OUT and merged.data.dtype == np.int8
    wall_err, iou = wall_and_free_scores(merged)
    assert merged.occupied().sum() > 400
    assert np.quantile(wall_err, 0.95) < 0.06  # walls within about a cell of the truth
    assert iou > 0.85
    # Every robot's contribution lands: cells seen only by the 180-deg robot are known.
    alone = merge_maps([robot_maps[1]], [STARTS[1]], OUT)
    assert ((alone.data >= 0) <= (merged.data >= 0)).all()


def test_yaw_ignored_like_the_thesis_breaks_the_map(robot_maps):
    _, good_iou = wall_and_free_scores(merge_maps(robot_maps, STARTS, OUT))
    wall_err, iou = wall_and_free_scores(merge_maps(robot_maps, STARTS, OUT, ignore_yaw=True))
    assert np.quantile(wall_err, 0.5) > 0.15 and iou < good_iou - 0.2


def test_max_rule_and_logodds_rule_agree_on_clean_maps(robot_maps):
    a = merge_maps(robot_maps, STARTS, OUT)
    b = merge_maps(robot_maps, STARTS, OUT, rule="max")
    assert ((a.data >= 0) == (b.data >= 0)).all()  # known beats unknown in both
    assert (a.occupied() & b.free()).sum() < 0.02 * a.occupied().sum()
    with pytest.raises(ValueError, match="rule"):
        merge_maps(robot_maps, STARTS, OUT, rule="mean")
    with pytest.raises(ValueError, match="initial poses"):
        merge_maps(robot_maps, STARTS[:2], OUT)


def test_logodds_combination_of_evidence():
    g = GridMap((0.0, 0.0), 0.1, 4, 1)
    a = OccupancyGrid(np.array([[-1, 20, 90, 20]], np.int8), g)
    b = OccupancyGrid(np.array([[-1, -1, 20, 20]], np.int8), g)
    merged = merge_maps([a, b], [(0, 0, 0), (0, 0, 0)], g).data[0]
    assert merged[0] == -1  # nobody saw it
    assert merged[1] == 20  # known beats unknown
    assert merged[2] >= 65  # a confident hit outweighs a mild miss
    assert merged[3] < 20  # two free readings: more certain than one


def test_resample_puts_each_cell_where_the_transform_says():
    src_grid = GridMap((0.3, -0.2), 0.05, 13, 7)
    data = (np.arange(13 * 7).reshape(7, 13) % 100).astype(np.int8)
    src = OccupancyGrid(data, src_grid)
    for yaw in (np.pi / 2, np.pi, np.radians(-90)):
        T = pose2d(1.0, 0.5, yaw)
        out_grid = GridMap((-0.5, -0.5), 0.05, 60, 40)
        out = resample(src, T, out_grid)
        rc = np.argwhere(np.ones(src_grid.shape, bool))
        xy = src_grid.cell_to_world(rc)
        moved = xy @ T[:2, :2].T + T[:2, 3]
        orc = out_grid.world_to_cell(moved + 1e-6)  # cell centres land on centres: nudge off edges
        assert (out[orc[:, 0], orc[:, 1]] == data[rc[:, 0], rc[:, 1]]).all()
        assert (out >= 0).sum() == data.size


def test_feature_merge_baseline_finds_the_relative_pose_of_overlapping_maps():
    # Two robots that both see the whole (feature-rich) arena from different starts.
    tour = [(1.0, 0.6), (2.2, 0.6), (3.5, 1.2), (3.0, 2.5), (1.5, 2.6), (0.4, 1.5)]
    a_start, b_start = (1.0, 0.6, 0.0), (3.0, 2.5, np.radians(120))
    a = robot_grid(a_start, tour, 0.05)
    b = robot_grid(b_start, tour[3:] + tour[:4], 0.05)
    for detector in ("orb", "sift"):
        check_feature_match(estimate_relative_pose(a, b, detector=detector), a_start, b_start)


def check_feature_match(match, a_start, b_start):
    T_true = invert(pose2d(*a_start)) @ pose2d(*b_start)
    err = np.hypot(*(match.T_a_b[:2, 3] - T_true[:2, 3]))
    yaw_err = np.degrees(abs(wrap_angle(yaw_of(match.T_a_b) - yaw_of(T_true))))
    assert err < 0.10 and yaw_err < 5.0, (err, yaw_err, match)
    assert match.scale == pytest.approx(1.0, abs=0.05)


def test_feature_merge_refuses_featureless_maps():
    g = GridMap((0.0, 0.0), 0.05, 60, 40)
    blank = OccupancyGrid(np.zeros(g.shape, np.int8), g)
    with pytest.raises(MergeFailed):
        estimate_relative_pose(blank, blank)
