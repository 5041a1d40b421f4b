"""Log-odds occupancy grids from 2D LiDAR scans, with ICP scan matching against odometry drift.

Each UGV maps in its own `robot_k/odom` frame as it was at start (the frame gmapping calls the
robot's map): odometry gives `T_odom_base`, :class:`ScanMatcher` corrects its drift by matching
each scan against the grid built so far, and :class:`LogOddsGrid` integrates the scan along
rays (free cells traced Bresenham-style up to the hit, the hit cell occupied).

The published form is nav_msgs/OccupancyGrid (:class:`OccupancyGrid`): int8 data, -1 unknown,
0..100 occupancy probability in percent, `data[row, col]` with row along +y from the origin cell
at the lower-left (:class:`pipeline.frames.GridMap`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from pipeline.frames import GridMap, apply, invert, pose2d, wrap_angle, yaw_of
from pipeline.params import param

log = logging.getLogger(__name__)

UNKNOWN = -1  # nav_msgs/OccupancyGrid value of a cell never observed
# map_server's reading of occupancy [%] (free_thresh 0.25, occupied_thresh 0.65), used for
# exports and ground-truth comparisons; planning and frontiers take their own thresholds.
FREE_THRESHOLD = 25
OCCUPIED_THRESHOLD = 65


def trinary(data: np.ndarray) -> np.ndarray:
    """(H, W) int8 -1 / 0 / 100 by those thresholds: what map_server loads from a PGM export
    (its trinary mode), and what a live /map publishes."""
    d = np.asarray(data, np.int16)
    return np.where(d >= OCCUPIED_THRESHOLD, 100, np.where((d >= 0) & (d <= FREE_THRESHOLD), 0, -1)).astype(np.int8)


@dataclass(frozen=True)
class MappingParams:
    resolution_m: float = param(0.05, unit="m/cell", lo=0.01, hi=0.5, doc="occupancy grid resolution")
    range_min_m: float = param(0.12, unit="m", lo=0.0, hi=10.0, doc="shorter returns are dropped (LDS-01)")
    range_max_m: float = param(3.5, unit="m", lo=0.1, hi=100.0, doc="longer returns are dropped (LDS-01)")
    clear_no_return: bool = param(True, doc="a beam with no return clears free space up to range_max_m")
    log_odds_hit: float = param(0.85, lo=0.0, hi=10.0, doc="log-odds added to a hit cell (p 0.7)")
    log_odds_miss: float = param(0.6, lo=0.0, hi=10.0,
                                 doc="log-odds removed from a traversed cell (p 0.35: free by map_saver after two)")
    log_odds_min: float = param(-2.0, lo=-20.0, hi=0.0, doc="clamp: how sure a cell can be of free")
    log_odds_max: float = param(3.5, lo=0.0, hi=20.0, doc="clamp: how sure a cell can be of occupied")
    occupied_threshold: int = param(65, unit="%", lo=1, hi=100,
                                    doc="scan matching targets cells at or above (map_server occupied_thresh)")
    grow_margin_m: float = param(2.0, unit="m", lo=0.1, hi=50.0, doc="extra room when a grid grows")
    scan_matching: bool = param(True, doc="correct odometry drift by ICP against the grid")
    icp_method: str = param("point_to_plane", choices=("point_to_plane", "point_to_point"),
                            doc="ICP error metric (plane: map normals from the wall points)")
    icp_max_distance_m: float = param(0.15, unit="m", lo=0.01, hi=2.0, doc="ICP correspondence gate")
    icp_min_fitness: float = param(0.6, lo=0.0, hi=1.0, doc="a match with fewer inliers is rejected")
    icp_max_rmse_m: float = param(0.04, unit="m", lo=0.001, hi=1.0, doc="a match with larger RMSE is rejected")
    icp_max_correction_m: float = param(0.15, unit="m", lo=0.0, hi=5.0,
                                        doc="a match moving the odometry pose farther is rejected")
    icp_max_correction_deg: float = param(8.0, unit="deg", lo=0.0, hi=180.0,
                                          doc="a match turning the odometry pose more is rejected")
    icp_min_points: int = param(40, lo=3, hi=100000, doc="fewer scan or map points: odometry only")
    icp_degeneracy_ratio: float = param(
        0.04, lo=0.0, hi=0.5,
        doc="a match whose weakest position direction holds less than this share of the inliers' "
            "point-to-plane information (0.5 all round, 0 between two parallel walls) is degenerate "
            "there and keeps the odometry along it (Zhang & Singh's solution remapping; 0: never)")
    icp_degenerate_sigma_m: float = param(1.0, unit="m", lo=0.01, hi=100.0,
                                          doc="the match's position sigma along a degenerate direction "
                                              "(the scan says nothing there)")
    icp_degenerate_var_per_m: float = param(
        0.01, unit="m^2/m", lo=0.0, hi=10.0,
        doc="position variance a robot's belief gains along a degenerate direction per metre driven "
            "along it (its odometry's alone there: the field's wheel slip is about 0.01)")


@dataclass(frozen=True)
class OccupancyGrid:
    """nav_msgs/OccupancyGrid: `data` (height, width) int8, -1 unknown, 0..100 [%], on `grid`."""

    data: np.ndarray
    grid: GridMap

    def __post_init__(self):
        if self.data.shape != self.grid.shape or self.data.dtype != np.int8:
            raise ValueError(f"OccupancyGrid data must be int8 of shape {self.grid.shape}, "
                             f"got {self.data.dtype} {self.data.shape}")

    def free(self, threshold: int = FREE_THRESHOLD) -> np.ndarray:
        """(height, width) bool: known cells with occupancy <= `threshold` [%]."""
        return (self.data >= 0) & (self.data <= threshold)

    def occupied(self, threshold: int = OCCUPIED_THRESHOLD) -> np.ndarray:
        """(height, width) bool: cells with occupancy >= `threshold` [%]."""
        return self.data >= threshold

    def unknown(self) -> np.ndarray:
        return self.data < 0


def scan_points(ranges: np.ndarray, angles: np.ndarray, *, range_min: float, range_max: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Beam endpoints in the laser frame.

    ranges, angles: (N,) [m], [rad]. REP-117: +inf is no object within range (as is a finite
    range past `range_max`): a miss, which may clear; 0.0 (the LDS-01's no return), NaN, -inf and
    returns closer than `range_min` are no measurement at all: they neither mark nor clear.
    Returns (hits (H, 2) [m] of valid returns, misses (M, 2) [m] at `range_max` along beams that
    saw nothing within range).
    """
    ranges = np.asarray(ranges, dtype=float).ravel()
    angles = np.asarray(angles, dtype=float).ravel()
    if ranges.shape != angles.shape:
        raise ValueError(f"ranges {ranges.shape} and angles {angles.shape} must have the same shape")
    finite = np.isfinite(ranges)
    valid = finite & (ranges >= range_min) & (ranges <= range_max)
    # only a beam that says "nothing within range" is empty space; a beam that says nothing is not
    miss = np.isposinf(ranges) | (finite & (ranges > range_max))
    dirs = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return dirs[valid] * ranges[valid, None], dirs[miss] * range_max


def trace_rays(grid: GridMap, origin_xy: np.ndarray, ends_xy: np.ndarray, *,
               blocked: np.ndarray | None = None) -> np.ndarray:
    """Cells crossed by segments from `origin_xy` (2,) to each of `ends_xy` (N, 2) [m].

    Bresenham-equivalent DDA over cell indices (one cell per step of the major axis, like
    costmap_2d's raytraceLine), vectorised over all rays; the end cells are excluded.
    blocked: optional (height, width) bool; a ray stops before its first blocked cell.
    Returns a (height, width) bool mask of the crossed cells inside `grid`.
    """
    mask = np.zeros(grid.shape, dtype=bool)
    o = grid.world_to_cell(np.asarray(origin_xy, dtype=float).reshape(1, 2))[0]
    e = grid.world_to_cell(ends_xy)
    if len(e) == 0:
        return mask
    d = e - o
    n = np.abs(d).max(axis=1)
    steps = np.arange(int(n.max()))
    t = steps[None, :] / np.maximum(n, 1)[:, None]
    keep = steps[None, :] < n[:, None]
    r = np.rint(o[0] + t * d[:, :1]).astype(np.int64)
    c = np.rint(o[1] + t * d[:, 1:]).astype(np.int64)
    inside = (r >= 0) & (r < grid.height) & (c >= 0) & (c < grid.width)
    if blocked is not None:
        hit = np.zeros(r.shape, dtype=bool)
        hit[inside] = blocked[r[inside], c[inside]]
        keep &= np.cumsum(hit, axis=1) == 0
    keep &= inside
    mask[r[keep], c[keep]] = True
    return mask


class LogOddsGrid:
    """A growing log-odds occupancy grid in one UGV's odom frame.

    `grid` fixes the initial extent; with `grow=True` (default) the grid grows by
    `grow_margin_m` whenever a scan reaches past it, keeping its cell lattice (the origin moves
    by whole cells). With `grow=False` what falls outside is dropped.
    """

    def __init__(self, grid: GridMap | None = None, *, params: MappingParams = MappingParams(),
                 grow: bool = True):
        self.params = params
        self.grow = grow
        if grid is None:
            h = params.range_max_m + params.grow_margin_m
            grid = GridMap.covering((-h, -h), (h, h), params.resolution_m)
        self.grid = grid
        self.log_odds = np.zeros(grid.shape, dtype=np.float32)
        self.observed = np.zeros(grid.shape, dtype=bool)
        # Sum of hit positions and hit count per cell: the mean locates a wall inside its cell,
        # which scan matching needs (cell centres alone snap the scan to a 5 cm lattice).
        self.hit_sum = np.zeros(grid.shape + (2,), dtype=np.float64)
        self.hit_count = np.zeros(grid.shape, dtype=np.float32)
        occ = params.occupied_threshold / 100.0
        self._occupied_lo = float(np.log(occ / max(1.0 - occ, 1e-9)))

    def update(self, ranges: np.ndarray, angles: np.ndarray, T_odom_base: np.ndarray, *,
               T_base_laser: np.ndarray | None = None) -> None:
        """Integrate one scan.

        ranges, angles: (N,) [m], [rad] in the laser frame (REP-117, as `scan_points` reads them).
        T_odom_base: 4x4 pose of base_link in the grid's odom frame (corrected by the matcher).
        T_base_laser: 4x4 laser mount (identity by default; only its planar part is used).
        """
        p = self.params
        T_odom_laser = T_odom_base if T_base_laser is None else T_odom_base @ T_base_laser
        hits, misses = scan_points(ranges, angles, range_min=p.range_min_m, range_max=p.range_max_m)
        hits_xy = _to_plane(T_odom_laser, hits)
        miss_xy = _to_plane(T_odom_laser, misses) if p.clear_no_return else np.empty((0, 2))
        origin = T_odom_laser[:2, 3]
        if self.grow:
            self._grow_to(np.vstack([hits_xy, miss_xy, origin[None]]))
        g = self.grid
        free = trace_rays(g, origin, hits_xy)
        if len(miss_xy):
            # A beam without a return (out of range, or dropped) clears only up to the first
            # cell the grid holds occupied: a dropped beam must not punch through a known wall.
            free |= trace_rays(g, origin, miss_xy, blocked=self.log_odds >= self._occupied_lo)
        hit_rc = g.world_to_cell(hits_xy)
        inside = g.contains(hit_rc)
        r, c = hit_rc[inside, 0], hit_rc[inside, 1]
        hit = np.zeros(g.shape, dtype=bool)
        hit[r, c] = True
        free &= ~hit  # each cell updates once per scan, a hit winning over a pass
        np.add.at(self.hit_count, (r, c), 1.0)
        np.add.at(self.hit_sum, (r, c), hits_xy[inside])
        self.log_odds[free] -= p.log_odds_miss
        self.log_odds[hit] += p.log_odds_hit
        np.clip(self.log_odds, p.log_odds_min, p.log_odds_max, out=self.log_odds)
        self.observed |= free | hit

    def to_msg(self) -> OccupancyGrid:
        """The grid as nav_msgs/OccupancyGrid (int8, -1 unknown, 0..100)."""
        prob = 1.0 - 1.0 / (1.0 + np.exp(self.log_odds))
        data = np.rint(prob * 100).astype(np.int8)
        data[~self.observed] = UNKNOWN
        return OccupancyGrid(data, self.grid)

    def occupied_points(self, *, near_xy: np.ndarray | None = None, radius: float = np.inf
                        ) -> np.ndarray:
        """(N, 2) positions [m] of occupied cells (the mean of their hits), optionally only
        within `radius` of `near_xy`."""
        occupied = (self.log_odds >= self._occupied_lo) & (self.hit_count > 0)
        xy = self.hit_sum[occupied] / self.hit_count[occupied][:, None]
        if near_xy is not None and np.isfinite(radius):
            xy = xy[np.hypot(*(xy - np.asarray(near_xy)[None]).T) <= radius]
        return xy

    def _grow_to(self, xy: np.ndarray) -> None:
        g = self.grid
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        gx0, gy0 = g.origin
        gx1, gy1 = gx0 + g.width * g.resolution, gy0 + g.height * g.resolution
        if lo[0] >= gx0 and lo[1] >= gy0 and hi[0] < gx1 and hi[1] < gy1:
            return
        m = self.params.grow_margin_m
        res = g.resolution
        # Whole cells only, so every old cell lands on exactly one new cell.
        add_left = int(np.ceil((gx0 - lo[0] + m) / res)) if lo[0] < gx0 else 0
        add_down = int(np.ceil((gy0 - lo[1] + m) / res)) if lo[1] < gy0 else 0
        add_right = int(np.ceil((hi[0] - gx1 + m) / res)) if hi[0] >= gx1 else 0
        add_up = int(np.ceil((hi[1] - gy1 + m) / res)) if hi[1] >= gy1 else 0
        new = GridMap((gx0 - add_left * res, gy0 - add_down * res), res,
                      g.width + add_left + add_right, g.height + add_down + add_up)
        log_odds = np.zeros(new.shape, dtype=np.float32)
        observed = np.zeros(new.shape, dtype=bool)
        old = np.s_[add_down:add_down + g.height, add_left:add_left + g.width]
        log_odds[old] = self.log_odds
        observed[old] = self.observed
        hit_sum = np.zeros(new.shape + (2,), dtype=np.float64)
        hit_count = np.zeros(new.shape, dtype=np.float32)
        hit_sum[old] = self.hit_sum
        hit_count[old] = self.hit_count
        self.grid, self.log_odds, self.observed = new, log_odds, observed
        self.hit_sum, self.hit_count = hit_sum, hit_count
        log.debug("occupancy grid grew to %dx%d cells", new.width, new.height)


@dataclass(frozen=True)
class MatchResult:
    """Outcome of one scan match: the pose to map with and how good the match was."""

    T_odom_base: np.ndarray  # 4x4 corrected pose (the odometry prediction when rejected)
    accepted: bool
    fitness: float  # share of scan points with a map point within the gate
    rmse_m: float  # of the inliers
    reason: str  # why it was rejected ("" when accepted)
    # (3, 3) of (x [m], y [m], yaw [rad]) in the odom frame, position about the robot: the inliers'
    # point-to-plane information scaled by their RMSE, icp_degenerate_sigma_m along a degenerate
    # direction; None when there was no match to judge
    covariance: np.ndarray | None = None
    degenerate_axis: np.ndarray | None = None  # (2,) unit, odom frame: the direction the scan did not fix
    degeneracy: float = 0.5  # the weakest direction's share of the position information (0.5 all round)


class ScanMatcher:
    """Holds odometry drift down by ICP of each scan against the occupied cells of the grid.

    It keeps the drift estimate `T_fix` (grid frame <- raw odometry frame): each prediction is
    `T_fix @ T_odom_base(odometry)`, refined by Open3D ICP (point-to-plane by default) of the
    scan, lifted to 3D, against the grid's occupied cells near the robot (their mean hit points). A match with poor fitness, a large
    RMSE or an implausibly large correction is rejected and the prediction is used as is.

    Degeneracy (a featureless corridor: two parallel walls fix the robot across them and its
    heading, not along them): the matched scan's point-to-plane information over (x, y, yaw) is
    Zhang & Singh's degeneracy test. Where the weakest position direction holds less than
    `icp_degeneracy_ratio` of it, ICP's correction along that direction is dropped (their solution
    remapping): the odometry is kept there, as ICP would otherwise slide the pose back onto the map
    it already holds, scan after scan. The match's covariance says so (`icp_degenerate_sigma_m`).
    """

    def __init__(self, *, params: MappingParams = MappingParams()):
        self.params = params
        self.T_fix = np.eye(4)

    def correct(self, ranges: np.ndarray, angles: np.ndarray, T_odom_base: np.ndarray,
                grid: LogOddsGrid, *, T_base_laser: np.ndarray | None = None) -> MatchResult:
        """Corrected pose for a scan taken at odometry pose `T_odom_base` (4x4, raw odometry)."""
        p = self.params
        predicted = self.T_fix @ T_odom_base
        if not p.scan_matching:
            return MatchResult(predicted, False, 0.0, 0.0, "scan matching off")
        T_base_laser = np.eye(4) if T_base_laser is None else T_base_laser
        hits, _ = scan_points(ranges, angles, range_min=p.range_min_m, range_max=p.range_max_m)
        src = _to_plane(predicted @ T_base_laser, hits)
        dst = grid.occupied_points(near_xy=predicted[:2, 3], radius=p.range_max_m + 0.5)
        if len(src) < p.icp_min_points or len(dst) < p.icp_min_points:
            return MatchResult(predicted, False, 0.0, 0.0, "too few points")
        tree = cKDTree(dst)  # the map points' neighbours: their normals, then the match's correspondences
        normals = _normals(dst, tree)
        reg = _icp(src, dst, normals, p)
        # ICP solves in 3D; keep its planar part (the scan and the map lie in a plane).
        T = reg.transformation
        dT = pose2d(T[0, 3], T[1, 3], yaw_of(T))
        matched = dT @ predicted
        info = _information(_to_plane(dT, src), tree, normals, matched[:2, 3], p.icp_max_distance_m)
        corrected, axis, ratio = _remapped(predicted, matched, info, p.icp_degeneracy_ratio)
        d = invert(predicted) @ corrected
        shift = float(np.hypot(d[0, 3], d[1, 3]))
        turn = float(np.degrees(abs(wrap_angle(yaw_of(d)))))
        reason = ""
        if reg.fitness < p.icp_min_fitness:
            reason = f"fitness {reg.fitness:.2f} < {p.icp_min_fitness}"
        elif reg.inlier_rmse > p.icp_max_rmse_m:
            reason = f"rmse {reg.inlier_rmse:.3f} m > {p.icp_max_rmse_m}"
        elif shift > p.icp_max_correction_m or turn > p.icp_max_correction_deg:
            reason = f"correction {shift:.3f} m / {turn:.1f} deg too large"
        cov = _covariance(info, float(reg.inlier_rmse), axis, p.icp_degenerate_sigma_m)
        if reason:
            log.debug("scan match rejected: %s", reason)
            return MatchResult(predicted, False, float(reg.fitness), float(reg.inlier_rmse), reason, cov, axis, ratio)
        self.T_fix = corrected @ invert(T_odom_base)
        return MatchResult(corrected, True, float(reg.fitness), float(reg.inlier_rmse), "", cov, axis, ratio)


def _information(scan_xy: np.ndarray, map_tree: cKDTree, normals: np.ndarray, centre: np.ndarray,
                 gate_m: float) -> np.ndarray:
    """(3, 3) point-to-plane information (J^T J) of the scan points `scan_xy` (N, 2), as matched,
    over the correction (x, y, yaw about `centre`): each inlier's residual is its offset along the
    nearest map point's normal (`map_tree` of the map points, `normals` theirs), so it constrains
    the pose along that normal only (two parallel walls leave the direction along them without any)."""
    dist, idx = map_tree.query(scan_xy, distance_upper_bound=gate_m)
    inlier = np.isfinite(dist)
    n = normals[idx[inlier]]
    r = scan_xy[inlier] - centre
    J = np.column_stack([n, n[:, 1] * r[:, 0] - n[:, 0] * r[:, 1]])
    return J.T @ J


def _position_information(info: np.ndarray) -> np.ndarray:
    """(2, 2) information on the position with the heading solved for too (the Schur complement)."""
    if info[2, 2] <= 0.0:
        return info[:2, :2]
    return info[:2, :2] - np.outer(info[:2, 2], info[:2, 2]) / info[2, 2]


def _remapped(predicted: np.ndarray, matched: np.ndarray, info: np.ndarray, min_ratio: float
              ) -> tuple[np.ndarray, np.ndarray | None, float]:
    """The matched pose with its position correction along a degenerate direction taken out
    (Zhang & Singh's solution remapping: the odometry's prediction stands there), that direction
    (None when there is none) and the weakest direction's share of the position information."""
    lam, vec = np.linalg.eigh(_position_information(info))
    total = float(np.trace(info[:2, :2]))  # the inliers' count: their normals are unit
    ratio = float(lam[0] / total) if total > 0 else 0.0
    if ratio >= min_ratio:
        return matched, None, ratio
    axis = vec[:, 0]
    step = matched[:2, 3] - predicted[:2, 3]
    step = step - (step @ axis) * axis
    x, y = predicted[:2, 3] + step
    return pose2d(float(x), float(y), yaw_of(matched)), axis, ratio


def _covariance(info: np.ndarray, rmse_m: float, axis: np.ndarray | None, degenerate_sigma_m: float
                ) -> np.ndarray | None:
    """(3, 3) covariance of the match: its RMSE squared over the information; along a degenerate
    `axis` the little information there is (the walls' noisy normals, not geometry) is replaced by
    a prior of `degenerate_sigma_m`. None when the information is singular all the same (too few
    inliers)."""
    sigma2 = max(rmse_m, 1e-3) ** 2
    held = info
    if axis is not None:
        a = np.array([axis[0], axis[1], 0.0])
        out = np.eye(3) - np.outer(a, a)
        held = out @ info @ out + sigma2 / degenerate_sigma_m ** 2 * np.outer(a, a)
    if np.linalg.cond(held) > 1e12:
        return None
    cov = sigma2 * np.linalg.inv(held)
    return 0.5 * (cov + cov.T)


def _to_plane(T: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(N, 2) planar points through a 4x4 transform, back to (N, 2)."""
    if len(xy) == 0:
        return np.empty((0, 2))
    return apply(T, np.column_stack([xy, np.zeros(len(xy))]))[:, :2]


def _cloud(xy: np.ndarray, z=(0.0,), normals_xy: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    """Planar points lifted to 3D, one copy per height in `z`, with optional horizontal normals."""
    pts = np.vstack([np.column_stack([xy, np.full(len(xy), h)]) for h in z])
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if normals_xy is not None:
        n = np.column_stack([normals_xy, np.zeros(len(normals_xy))])
        cloud.normals = o3d.utility.Vector3dVector(np.vstack([n] * len(z)))
    return cloud


def _normals(xy: np.ndarray, tree: cKDTree) -> np.ndarray:
    """(N, 2) unit normals of the walls through map points `xy` (N, 2) (`tree`: theirs): PCA of 7 neighbours."""
    _, idx = tree.query(xy, k=min(7, len(xy)))
    nb = xy[idx] - xy[idx].mean(axis=1, keepdims=True)
    return np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))[1][:, :, 0]


def _icp(src: np.ndarray, dst: np.ndarray, normals: np.ndarray, p: MappingParams):
    """Open3D ICP of planar scan points `src` (N, 2) onto map points `dst` (M, 2).

    Point-to-plane uses the walls' 2D `normals` (M, 2) of `dst`; both clouds are extruded
    to two heights so that roll and pitch stay observable (the normals being horizontal, the
    solution keeps z, roll and pitch at 0 and only its planar part is used).
    """
    reg = o3d.pipelines.registration
    criteria = reg.ICPConvergenceCriteria(max_iteration=30)
    if p.icp_method == "point_to_point":
        return reg.registration_icp(_cloud(src), _cloud(dst), p.icp_max_distance_m, np.eye(4),
                                    reg.TransformationEstimationPointToPoint(), criteria)
    z = (-0.1, 0.1)
    return reg.registration_icp(_cloud(src, z), _cloud(dst, z, normals), p.icp_max_distance_m, np.eye(4),
                                reg.TransformationEstimationPointToPlane(), criteria)
