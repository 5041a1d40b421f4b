"""Log-odds occupancy mapping against a ground-truth world, and scan matching against drift."""

import numpy as np
import open3d as o3d
import pytest

from app.mission.fleet import one_open3d_thread
from pipeline.frames import GridMap, invert, pose2d, wrap_angle, yaw_of
from pipeline.occupancy import LogOddsGrid, MappingParams, ScanMatcher, scan_points
from pipeline.params import updated
from tests import ugv_synth

# An arena with an interior wall and a box: enough structure to pin x, y and yaw.
WALLS = [((1.5, 0.0), (1.5, 1.2)), ((2.6, 2.0), (2.6, 1.3))]
WORLD = np.vstack([ugv_synth.arena(4.0, 3.0, WALLS),
                   np.array(ugv_synth.box_segments((0.6, 2.0), (0.9, 2.4)))])


def scan(x, y, yaw, rng=None):
    return ugv_synth.lidar(WORLD, x, y, yaw, noise_m=0.01 if rng is not None else 0.0, rng=rng)


def test_scan_points_clear_only_where_nothing_was_within_range_rep_117():
    ranges = np.array([1.0, np.inf, 0.0, 0.05, 9.0, np.nan, -np.inf])
    angles = np.arange(7.0) * 0.1
    hits, misses = scan_points(ranges, angles, range_min=0.12, range_max=3.5)
    assert np.allclose(hits, [[np.cos(0.0), np.sin(0.0)]])
    # +inf and a return past range_max saw nothing within range: misses at range_max, which clear
    assert np.allclose(misses, 3.5 * np.array([[np.cos(0.1), np.sin(0.1)], [np.cos(0.4), np.sin(0.4)]]))
    # 0.0 (the LDS-01's no return), too short, NaN and -inf measured nothing: neither hit nor miss


def test_a_scan_of_zeros_and_nans_clears_nothing():
    grid = LogOddsGrid(GridMap((-5.0, -5.0), 0.05, 200, 200), grow=False)
    before = grid.log_odds.copy()
    grid.update(np.array([0.0, np.nan, 0.0, np.nan]), np.linspace(0, 1, 4), np.eye(4))
    assert np.array_equal(grid.log_odds, before) and not grid.observed.any()
    grid.update(np.array([np.inf] * 4), np.linspace(0, 1, 4), np.eye(4))
    assert grid.observed.any() and (grid.log_odds < before.max()).any()  # +inf: free up to range_max
    with pytest.raises(ValueError, match="same shape"):
        scan_points(np.ones(3), np.zeros(4), range_min=0.1, range_max=3.5)


def test_map_from_known_poses_matches_ground_truth():
    # Map frame = odom frame here (the robot starts at the map origin with yaw 0).
    grid = LogOddsGrid(GridMap((-0.5, -0.5), 0.05, 100, 80), grow=False)
    rng = np.random.default_rng(1)
    for x, y, yaw in [(0.7, 0.6, 0.0), (1.0, 1.5, 1.0), (2.2, 0.6, 2.0), (3.3, 2.2, -2.5), (2.0, 2.5, 3.0)]:
        grid.update(scan(x, y, yaw, rng), ugv_synth.ANGLES, pose2d(x, y, yaw))
    occ = grid.to_msg()
    assert occ.data.dtype == np.int8 and occ.data.min() >= -1 and occ.data.max() <= 100
    truth_wall = ugv_synth.rasterize(WORLD, occ.grid)
    centres = occ.grid.cell_centers()
    inside = (centres[..., 0] > 0) & (centres[..., 0] < 4) & (centres[..., 1] > 0) & (centres[..., 1] < 3)
    truth_free = inside & ~truth_wall
    occupied = occ.occupied()
    free = occ.free()
    # Occupied cells lie on walls (within a cell), free cells off them.
    d_occ = ugv_synth.clearance(WORLD, centres[occupied])
    assert occupied.sum() > 300 and np.quantile(d_occ, 0.99) < 0.05
    assert (free & truth_wall).sum() <= 0.02 * free.sum()
    assert (free & ~inside).sum() == 0  # nothing free outside the arena
    assert (occ.data[~inside & ~truth_wall] == -1).mean() > 0.95  # outside stays unknown
    assert (free & truth_free).sum() / truth_free.sum() > 0.7  # five scans leave shadows


def test_grid_grows_keeping_what_it_knew():
    grid = LogOddsGrid(GridMap((-0.5, -0.5), 0.05, 20, 20))
    grid.update(scan(0.7, 0.6, 0.0), ugv_synth.ANGLES, pose2d(0.0, 0.0, 0.0))
    before = grid.to_msg()
    assert before.grid.width > 20 and before.grid.height > 20
    # Far end of the arena: it grows again and the old cells keep their values at the same places.
    grid.update(scan(3.5, 2.5, 0.0), ugv_synth.ANGLES, pose2d(2.8, 1.9, 0.0))
    after = grid.to_msg()
    xy = before.grid.cell_centers().reshape(-1, 2)
    rc = after.grid.world_to_cell(xy)
    assert after.grid.contains(rc).all()
    old = before.data.reshape(-1)
    new = after.data[rc[:, 0], rc[:, 1]]
    known_before = old >= 0
    assert ((new >= 0) | ~known_before).all()
    assert np.abs(new[known_before].astype(int) - old[known_before]).mean() < 15


def drive(matching: bool, rng_seed: int = 3):
    """Drive a loop with biased odometry; return (worst position error [m], final position error
    [m], final yaw error [rad], grid)."""
    params = updated(MappingParams(), {"scan_matching": matching})
    grid = LogOddsGrid(params=params)
    matcher = ScanMatcher(params=params)
    rng = np.random.default_rng(rng_seed)
    loop = np.array([(0.5, 0.5), (1.1, 0.6), (1.2, 1.6), (2.0, 1.6), (2.1, 0.5), (3.4, 0.6),
                     (3.4, 2.5), (1.8, 2.5), (0.5, 1.5), (0.5, 0.6)])
    T0 = pose2d(0.5, 0.5, 0.0)  # the robot's start: odom origin in the world
    true = [0.5, 0.5, 0.0]
    odom = np.eye(4)
    T_true_prev = T0
    errors = []
    for a, b in zip(loop[:-1], loop[1:]):
        heading = np.arctan2(*(b - a)[::-1])
        n = int(np.ceil(np.hypot(*(b - a)) / 0.04))
        poses = [(a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n, heading) for k in range(1, n + 1)]
        for x, y, yaw in poses:
            T_true = pose2d(x, y, yaw)
            d = invert(T_true_prev) @ T_true  # the true motion increment in the body frame
            step = np.hypot(d[0, 3], d[1, 3])
            dyaw = yaw_of(d)
            # Odometry: 3 % scale error, 0.05 rad/m heading drift, a little noise.
            noisy = pose2d(d[0, 3] * 1.03, d[1, 3] * 1.03, dyaw * 1.02 + 0.05 * step + rng.normal(0, 0.002))
            odom = odom @ noisy
            T_true_prev = T_true
            true = (x, y, yaw)
            ranges = scan(x, y, yaw, rng)
            res = matcher.correct(ranges, ugv_synth.ANGLES, odom, grid)
            grid.update(ranges, ugv_synth.ANGLES, res.T_odom_base)
            est = T0 @ res.T_odom_base
            errors.append(np.hypot(est[0, 3] - true[0], est[1, 3] - true[1]))
    est = T0 @ res.T_odom_base
    yaw_err = abs(float(wrap_angle(yaw_of(est) - true[2])))
    return max(errors), errors[-1], yaw_err, grid


def test_scan_matching_holds_injected_odometry_drift_down():
    worst_odom, _, yaw_odom, grid_odom = drive(matching=False)
    worst, final, yaw, grid = drive(matching=True)
    assert worst_odom > 0.3 and yaw_odom > np.radians(15)  # the drift is real
    # Scan-to-map matching drifts a little in new territory and recovers on closing the loop.
    assert worst < 0.06 and final < 0.02 and yaw < np.radians(1.5)
    # The corrected map is sharp: its walls are where the world's walls are (odom = world - start),
    # within a cell and a half; the odometry-only map is smeared.
    def wall_error(g):
        occ = g.to_msg()
        return ugv_synth.clearance(WORLD, occ.grid.cell_centers()[occ.occupied()] + np.array([0.5, 0.5]))
    assert np.quantile(wall_error(grid), 0.95) <= 0.0751
    assert np.quantile(wall_error(grid_odom), 0.95) > 0.2


def test_bad_match_is_rejected_and_odometry_kept():
    grid = LogOddsGrid()
    matcher = ScanMatcher()
    grid.update(scan(0.7, 0.6, 0.0), ugv_synth.ANGLES, np.eye(4))
    # A scan from elsewhere in the arena, claimed at the same odometry pose.
    res = matcher.correct(scan(3.3, 2.2, 2.0), ugv_synth.ANGLES, pose2d(0.01, 0.0, 0.0), grid)
    assert not res.accepted and res.reason
    assert np.allclose(res.T_odom_base, pose2d(0.01, 0.0, 0.0))
    assert np.allclose(matcher.T_fix, np.eye(4))
    # The true scan at a slightly wrong odometry pose is corrected back.
    res = matcher.correct(scan(0.7, 0.6, 0.0), ugv_synth.ANGLES, pose2d(0.05, -0.03, 0.03), grid)
    assert res.accepted and res.fitness > 0.9
    assert np.hypot(*res.T_odom_base[:2, 3]) < 0.02 and abs(yaw_of(res.T_odom_base)) < np.radians(1)


# A 3 x 3 m room and, off it, a featureless corridor 1 m wide and 14 m long, closed at x = 14:
# between x = 0.5 and 10.5 m the LDS-01 (3.5 m) sees only its two parallel walls.
CORRIDOR = np.array([((-3, -1), (0, -1)), ((-3, 2), (0, 2)), ((-3, -1), (-3, 2)), ((0, -1), (0, 0)),
                     ((0, 1), (0, 2)), ((0, 0), (14, 0)), ((0, 1), (14, 1)), ((14, 0), (14, 1))], dtype=float)


def corridor_scan(x, y, yaw, rng=None):
    return ugv_synth.lidar(CORRIDOR, x, y, yaw, noise_m=0.01 if rng is not None else 0.0, rng=rng)


def test_a_corridor_match_is_degenerate_along_it_and_keeps_the_odometry_there():
    rng = np.random.default_rng(5)
    grid = LogOddsGrid()
    for x in np.arange(4.0, 6.01, 0.1):  # the map of the corridor's middle from the true poses
        grid.update(corridor_scan(x, 0.5, 0.0, rng), ugv_synth.ANGLES, pose2d(x, 0.5, 0.0))
    matcher = ScanMatcher()
    # the odometry claims 0.12 m too far along, 4 cm across and 2 deg off
    res = matcher.correct(corridor_scan(5.0, 0.5, 0.0, rng), ugv_synth.ANGLES, pose2d(5.12, 0.54, np.radians(2)), grid)
    assert res.accepted and res.degeneracy < MappingParams().icp_degeneracy_ratio
    assert abs(abs(res.degenerate_axis[0]) - 1) < 1e-3  # the direction along the corridor
    x, y, yaw = res.T_odom_base[0, 3], res.T_odom_base[1, 3], yaw_of(res.T_odom_base)
    assert abs(x - 5.12) < 1e-3  # along it the odometry stands
    assert abs(y - 0.5) < 0.01 and abs(yaw) < np.radians(0.5)  # across it and in heading the scan corrects
    sigma = np.sqrt(np.diag(res.covariance))
    assert abs(sigma[0] - MappingParams().icp_degenerate_sigma_m) < 0.01 and sigma[1] < 0.01 and sigma[2] < 0.01
    # in the room every direction is held: no degenerate axis, a small covariance all round
    room = LogOddsGrid()
    room.update(scan(0.7, 0.6, 0.0), ugv_synth.ANGLES, np.eye(4))
    res = ScanMatcher().correct(scan(0.7, 0.6, 0.0), ugv_synth.ANGLES, pose2d(0.05, -0.03, 0.03), room)
    assert res.accepted and res.degenerate_axis is None and res.degeneracy > 0.1
    assert np.hypot(*res.T_odom_base[:2, 3]) < 0.02 and np.sqrt(np.diag(res.covariance)).max() < 0.01


def test_on_one_open3d_thread_a_degenerate_match_repeats_bit_for_bit():
    # Open3D's TBB reductions differ with the threads' interleaving and the corridor's
    # ill-conditioned match amplifies that: the fleet matches on one Open3D thread
    # (app/mission/fleet.py one_open3d_thread), where the same inputs give the same pose, bit for bit
    rng = np.random.default_rng(5)
    grid = LogOddsGrid()
    for x in np.arange(4.0, 6.01, 0.1):
        grid.update(corridor_scan(x, 0.5, 0.0, rng), ugv_synth.ANGLES, pose2d(x, 0.5, 0.0))
    ranges, odom = corridor_scan(5.0, 0.5, 0.0, rng), pose2d(5.12, 0.54, np.radians(2))
    before = o3d.utility.get_max_threads()
    with one_open3d_thread():
        poses = {ScanMatcher().correct(ranges, ugv_synth.ANGLES, odom, grid).T_odom_base.tobytes() for _ in range(30)}
    assert len(poses) == 1 and o3d.utility.get_max_threads() == before  # the limit ends with the block


def drive_corridor(ratio: float) -> tuple[float, float, float]:
    """Drive from the room to x = 12 with odometry over-reporting the distance by 5 %; return
    (the worst along-corridor error of the matched pose, of the odometry alone, the worst
    across-corridor error of the matched pose) [m]."""
    params = updated(MappingParams(), {"icp_degeneracy_ratio": ratio})
    grid, matcher = LogOddsGrid(params=params), ScanMatcher(params=params)
    rng = np.random.default_rng(2)
    T0 = pose2d(-2.0, 0.5, 0.0)
    odom, along, raw, across = np.eye(4), [], [], []
    for k in range(1, 351):
        x = -2.0 + 0.04 * k
        odom = odom @ pose2d(0.04 * 1.05, 0.0, rng.normal(0, 0.002))
        res = matcher.correct(corridor_scan(x, 0.5, 0.0, rng), ugv_synth.ANGLES, odom, grid)
        grid.update(corridor_scan(x, 0.5, 0.0, rng), ugv_synth.ANGLES, res.T_odom_base)
        est = T0 @ res.T_odom_base
        along.append(abs(est[0, 3] - x))
        raw.append(abs((T0 @ odom)[0, 3] - x))
        across.append(abs(est[1, 3] - 0.5))
    return max(along), max(raw), max(across)


def test_in_a_featureless_corridor_icp_slides_back_onto_its_map_unless_degeneracy_keeps_the_odometry():
    slid, raw, _ = drive_corridor(0.0)
    held, raw_on, across = drive_corridor(MappingParams().icp_degeneracy_ratio)
    assert raw == raw_on and 0.5 < raw < 0.8  # 5 % of 14 m
    assert slid > 2.0  # plain ICP drags the pose back, scan after scan: worse than no matching
    assert held <= raw + 0.02 and across < 0.03  # along it no worse than the odometry, across it held
