"""Scores against ground truth, as the report defines them (DESIGN section 6)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from pipeline.frames import GridMap, wrap_angle
from pipeline.obstacles import ObstacleCluster


def pose_errors(true_pose, estimated_pose) -> tuple[float, float]:
    """Planar distance [m] and absolute yaw difference [deg] wrapped to [0, 180] between
    [x, y, yaw_deg] poses."""
    d = float(np.hypot(estimated_pose[0] - true_pose[0], estimated_pose[1] - true_pose[1]))
    dyaw = abs(float(np.degrees(wrap_angle(np.radians(estimated_pose[2] - true_pose[2])))))
    return d, min(dyaw, 180.0)


@dataclass(frozen=True)
class MapScore:
    coverage: float  # share of the true reachable free cells the map knows as free
    map_iou: float  # IoU of the map's free cells and the true reachable free cells
    map_wall_error_m: float  # mean distance of occupied map cells to the nearest true surface


def score_map(truth_grid: GridMap, truth_occupied: np.ndarray, truth_free: np.ndarray,
              map_grid: GridMap, map_data: np.ndarray) -> MapScore:
    """Score a merged occupancy grid (nav_msgs int8) against the truth, on the merged map's grid.

    The truth is resampled by nearest cell centre onto the merged map's grid; cells of the map
    outside the truth grid count as not free in the truth.
    """
    centres = map_grid.cell_centers().reshape(-1, 2)
    rc = truth_grid.world_to_cell(centres)
    inside = truth_grid.contains(rc)
    t_free = np.zeros(len(centres), bool)
    t_free[inside] = truth_free[rc[inside, 0], rc[inside, 1]]
    m = np.asarray(map_data).reshape(-1)
    m_free = (m >= 0) & (m < 50)
    inter = np.count_nonzero(m_free & t_free)
    union = np.count_nonzero(m_free | t_free)
    coverage = inter / max(int(np.count_nonzero(t_free)), 1)
    iou = inter / max(int(union), 1)
    # distance from each occupied map cell to the nearest true occupied cell (truth grid metric)
    occ = m > 50
    if occ.any():
        dist = ndimage.distance_transform_edt(~truth_occupied) * truth_grid.resolution
        occ_rc = truth_grid.world_to_cell(centres[occ])
        ok = truth_grid.contains(occ_rc)
        d = np.full(len(occ_rc), np.nan)
        d[ok] = dist[occ_rc[ok, 0], occ_rc[ok, 1]]
        wall_err = float(np.nanmean(d)) if ok.any() else float("nan")
    else:
        wall_err = float("nan")
    return MapScore(float(coverage), float(iou), wall_err)


# --- obstacles -----------------------------------------------------------

@dataclass(frozen=True)
class TruthObstacle:
    """A true obstacle or hole: centre (x, y) [m], footprint polygon (K, 2) [m], height [m]
    (negative: hole depth), kind (box | cylinder | hole | mesh)."""
    center: tuple[float, float]
    polygon: np.ndarray
    height_m: float
    kind: str = "box"


@dataclass(frozen=True)
class TruthResult:
    index: int
    kind: str
    height_m: float
    detected: bool
    center_error_m: float | None
    center: tuple[float, float] | None = None  # the matched cluster's centre [m]


@dataclass(frozen=True)
class ObstacleEvaluation:
    truth: tuple[TruthResult, ...]
    detected_count: int
    false_detections: int
    mean_center_error_m: float | None
    false_clusters: tuple[int, ...]  # indices into the evaluated clusters


def distance_to_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(M,) planar distance [m] of (M, 2) points to a simple polygon (K, 2); 0 inside."""
    P = np.asarray(points, dtype=float).reshape(-1, 2)
    A = np.asarray(polygon, dtype=float)
    B = np.roll(A, -1, axis=0)
    d = distance_to_segments(P, A, B)
    # even-odd rule: a ray to +x crosses the boundary an odd number of times from inside
    py = P[:, 1:2]
    crosses = ((A[None, :, 1] > py) != (B[None, :, 1] > py))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # only rows that cross are used
        xint = A[None, :, 0] + (py - A[None, :, 1]) * (B[None, :, 0] - A[None, :, 0]) / (B[None, :, 1] - A[None, :, 1])
    inside = (np.sum(crosses & (P[:, 0:1] < xint), axis=1) % 2) == 1
    return np.where(inside, 0.0, d)


def distance_to_segments(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M,) planar distance [m] of (M, 2) points to the nearest of segments a[k] -> b[k] (K, 2)."""
    P = np.asarray(points, dtype=float).reshape(-1, 1, 2)
    a = np.asarray(a, dtype=float).reshape(1, -1, 2)
    b = np.asarray(b, dtype=float).reshape(1, -1, 2)
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=2), 1e-18)
    t = np.clip(np.sum((P - a) * ab, axis=2) / L2, 0.0, 1.0)
    q = a + t[..., None] * ab
    return np.sqrt(np.sum((P - q) ** 2, axis=2)).min(axis=1)


def arena_walls(size: tuple[float, float], interior: Sequence = ()) -> np.ndarray:
    """(K, 2, 2) wall segments: the arena's boundary (origin at its lower-left corner) + interior."""
    w, h = size
    walls = [((0, 0), (w, 0)), ((w, 0), (w, h)), ((w, h), (0, h)), ((0, h), (0, 0))]
    return np.array(walls + [tuple(map(tuple, s)) for s in interior], dtype=float)


def bbox(points: np.ndarray) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) [m] of (N, 2+) points, as ObstacleCluster.bbox."""
    P = np.asarray(points, dtype=float).reshape(len(points), -1)[:, :2]
    return (*P.min(axis=0), *P.max(axis=0))


def _candidate_pairs(cluster_boxes: Sequence[Sequence[float]] | np.ndarray,
                     truth_boxes: Sequence[Sequence[float]] | np.ndarray, grow_m: float):
    """(cluster, truth) index pairs that may lie within `grow_m` of each other: the bounding
    circles of their boxes, (N, 4) (xmin, ymin, xmax, ymax) each, do. The exact test is per pair;
    a 100 x 100 m arena's 400 obstacles against its hundreds of clusters would otherwise cost
    every report seconds."""
    if not len(cluster_boxes) or not len(truth_boxes):
        return []

    def circles(boxes):
        b = np.asarray(boxes, dtype=float).reshape(-1, 4)
        return (b[:, :2] + b[:, 2:]) / 2.0, np.hypot(*((b[:, 2:] - b[:, :2]) / 2.0).T)

    c_mid, c_r = circles(cluster_boxes)
    t_mid, t_r = circles(truth_boxes)
    near = cKDTree(t_mid).query_ball_point(c_mid, c_r + t_r.max() + grow_m)
    return [(i, int(j)) for i, js in enumerate(near) for j in js
            if np.hypot(*(c_mid[i] - t_mid[j])) <= c_r[i] + t_r[j] + grow_m]


def evaluate(clusters: Sequence[ObstacleCluster], truth: Sequence[TruthObstacle], walls: np.ndarray,
             ugv_poses: Sequence[Sequence[float]], *, grow_m: float = 0.05,
             ugv_radius_m: float = 0.105) -> ObstacleEvaluation:
    """DESIGN section 6: a true obstacle is detected when a cluster overlaps its footprint grown
    by `grow_m`; its centre error is the planar distance from that cluster's centre (the largest
    such cluster) to the true centre. A false detection is a cluster farther than `grow_m` from
    every true obstacle, hole and wall and not on a UGV (within `ugv_radius_m + grow_m` of a true
    UGV centre). walls: (K, 2, 2) segments; ugv_poses: true (x, y[, yaw]) per UGV."""
    walls = np.asarray(walls, dtype=float).reshape(-1, 2, 2)
    near_truth = np.zeros((len(clusters), len(truth)), dtype=bool)
    for i, j in _candidate_pairs([c.bbox for c in clusters], [bbox(t.polygon) for t in truth], grow_m):
        near_truth[i, j] = distance_to_polygon(clusters[i].xy, truth[j].polygon).min() <= grow_m
    results, errors = [], []
    for j, t in enumerate(truth):
        hits = np.flatnonzero(near_truth[:, j])
        err, centre = None, None
        if len(hits):
            centre = clusters[int(max(hits, key=lambda i: clusters[int(i)].n_points))].center
            err = float(np.hypot(centre[0] - t.center[0], centre[1] - t.center[1]))
            errors.append(err)
        results.append(TruthResult(index=j, kind=t.kind, height_m=float(t.height_m),
                                   detected=bool(len(hits)), center_error_m=err, center=centre))
    false = []
    for i, c in enumerate(clusters):
        if near_truth[i].any():
            continue
        if len(walls) and distance_to_segments(c.xy, walls[:, 0], walls[:, 1]).min() <= grow_m:
            continue
        if any(np.hypot(c.xy[:, 0] - p[0], c.xy[:, 1] - p[1]).min() <= ugv_radius_m + grow_m for p in ugv_poses):
            continue
        false.append(i)
    return ObstacleEvaluation(truth=tuple(results), detected_count=sum(r.detected for r in results),
                              false_detections=len(false),
                              mean_center_error_m=float(np.mean(errors)) if errors else None,
                              false_clusters=tuple(false))
