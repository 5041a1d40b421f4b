"""Scores against ground truth, as the report defines them (DESIGN section 6)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from pipeline.frames import GridMap, wrap_angle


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
    coverage = inter / max(np.count_nonzero(t_free), 1)
    iou = inter / max(union, 1)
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
