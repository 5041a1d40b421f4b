"""Per-UGV costmaps with costmap_2d semantics (ROS navigation's layered costmap).

A :class:`Costmap` lives in `map` on one :class:`~pipeline.frames.GridMap` and combines, in
order, its layers into the master grid `costs` (uint8):

1. static layer (the merged occupancy grid): written over the master (overwrite rule);
2. LiDAR obstacle layer: marks returns within `obstacle_range_m`, clears cells along the beams
   by ray tracing up to `raytrace_range_m`; combined by max;
3. UAV obstacle layer: the UAV's obstacle cloud (N, 3) in `map`, points inside the height window
   [obstacle_min_z_m, obstacle_max_z_m] (holes lie below 0) marked lethal; marking only, never
   cleared by the LiDAR (thesis section 5.4); combined by max;
4. inflation around lethal cells: INSCRIBED within the inscribed radius, then
   `252 * exp(-cost_scaling_factor * (d - inscribed_radius))` out to the inflation radius.

The max rule is costmap_2d's `updateWithMax`: a layer's NO_INFORMATION never overwrites, and a
known layer value always replaces NO_INFORMATION in the master.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.frames import GridMap
from pipeline.merge import resample
from pipeline.occupancy import OccupancyGrid, scan_points, trace_rays
from pipeline.params import param

log = logging.getLogger(__name__)

# costmap_2d cost values (cost_values.h); the only place they are spelled out.
FREE_SPACE = 0
INSCRIBED_INFLATED_OBSTACLE = 253
LETHAL_OBSTACLE = 254
NO_INFORMATION = 255


@dataclass(frozen=True)
class CostmapParams:
    resolution_m: float = param(0.05, unit="m/cell", lo=0.01, hi=0.5, doc="grid resolution")
    inflation_radius_m: float = param(0.30, unit="m", lo=0.0, hi=2.0,
                                      doc="inflation radius (thesis 0.15: no room left to keep paths off walls)")
    cost_scaling_factor: float = param(10.0, unit="1/m", lo=0.0, hi=100.0,
                                       doc="exponential decay of inflated cost")
    inscribed_radius_m: float = param(0.105, unit="m", lo=0.0, hi=1.0,
                                      doc="robot footprint radius (TurtleBot3 Burger)")
    obstacle_min_z_m: float = param(-1.0, unit="m", lo=-10.0, hi=0.0,
                                    doc="lowest UAV obstacle point kept (holes lie below 0)")
    obstacle_max_z_m: float = param(0.192, unit="m", lo=0.0, hi=5.0,
                                    doc="highest UAV obstacle point kept (robot height)")
    track_unknown_space: bool = param(True, doc="unknown cells are NO_INFORMATION (else free)")
    lethal_threshold: int = param(65, unit="%", lo=1, hi=100,
                                  doc="static layer: occupancy at or above is lethal")
    free_threshold: int = param(40, unit="%", lo=0, hi=99,
                                doc="static layer: known occupancy at or below is free (between: scaled)")
    obstacle_range_m: float = param(3.0, unit="m", lo=0.0, hi=100.0,
                                    doc="LiDAR returns up to this range mark obstacles")
    raytrace_range_m: float = param(3.5, unit="m", lo=0.0, hi=100.0,
                                    doc="LiDAR beams clear free space up to this range")
    laser_range_min_m: float = param(0.12, unit="m", lo=0.0, hi=10.0, doc="LiDAR minimum range")


def combine_max(master: np.ndarray, layer: np.ndarray) -> None:
    """costmap_2d updateWithMax, in place: NO_INFORMATION in `layer` is skipped."""
    known = layer != NO_INFORMATION
    take = known & ((master == NO_INFORMATION) | (layer > master))
    master[take] = layer[take]


def inflation_lut(params: CostmapParams, resolution: float) -> np.ndarray:
    """Cost by squared cell distance (index d2 = dr^2 + dc^2), costmap_2d's computeCost.

    Distance 0 is LETHAL, up to the inscribed radius INSCRIBED, then
    `int(252 * exp(-cost_scaling_factor * (d - inscribed_radius)))` while
    d <= inflation radius (in cells, rounded up as cellDistance does), 0 beyond; the last entry
    (index len - 1) is the 0 that every farther cell takes.
    """
    r_cells = int(np.ceil(max(params.inflation_radius_m, 0.0) / resolution))
    d2 = np.arange(r_cells * r_cells + 2)
    d = np.sqrt(d2) * resolution
    factor = np.exp(-params.cost_scaling_factor * (d - params.inscribed_radius_m))
    lut = ((INSCRIBED_INFLATED_OBSTACLE - 1) * factor).astype(np.int64)
    lut[d <= params.inscribed_radius_m] = INSCRIBED_INFLATED_OBSTACLE
    lut[0] = LETHAL_OBSTACLE
    lut[np.sqrt(d2) > r_cells] = FREE_SPACE
    lut[-1] = FREE_SPACE
    return lut.astype(np.uint8)


class Costmap:
    """One UGV's layered costmap in `map`.

    Feed it with :meth:`update_static`, :meth:`update_scan` and :meth:`mark_uav_obstacles` (any
    order, any rate), then :meth:`update` to recompute `costs` (height, width) uint8.
    """

    def __init__(self, grid: GridMap, *, params: CostmapParams = CostmapParams()):
        self.grid = grid
        self.params = params
        self.static = np.full(grid.shape, NO_INFORMATION, dtype=np.uint8)
        self.lidar = np.full(grid.shape, NO_INFORMATION, dtype=np.uint8)
        self.uav = np.full(grid.shape, NO_INFORMATION, dtype=np.uint8)
        self.costs = np.full(grid.shape, NO_INFORMATION, dtype=np.uint8)
        self._lut = inflation_lut(params, grid.resolution)

    def set_params(self, params: CostmapParams) -> None:
        """New parameters (already validated); the inflation table is rebuilt only if it changed."""
        old = self.params
        self.params = params
        if (old.inflation_radius_m, old.inscribed_radius_m, old.cost_scaling_factor) != (
                params.inflation_radius_m, params.inscribed_radius_m, params.cost_scaling_factor):
            self._lut = inflation_lut(params, self.grid.resolution)

    def update_static(self, occ: OccupancyGrid) -> None:
        """Static layer from an occupancy grid in `map` (resampled when its geometry differs)."""
        if occ.grid != self.grid:
            data = resample(occ, np.eye(4), self.grid)
        else:
            data = occ.data
        p = self.params
        layer = np.full(self.grid.shape, NO_INFORMATION, dtype=np.uint8)
        known = data >= 0
        # Between the thresholds, occupancy scales linearly to just below INSCRIBED (like
        # costmap_2d's trinary_costmap = false) so that doubtful cells are avoided, not forbidden.
        span = max(p.lethal_threshold - p.free_threshold, 1)
        mid = (data.astype(np.float32) - p.free_threshold) / span * (INSCRIBED_INFLATED_OBSTACLE - 1)
        layer[known] = np.clip(mid[known], FREE_SPACE, INSCRIBED_INFLATED_OBSTACLE - 1).astype(np.uint8)
        layer[known & (data <= p.free_threshold)] = FREE_SPACE
        layer[data >= p.lethal_threshold] = LETHAL_OBSTACLE
        if not p.track_unknown_space:
            layer[~known] = FREE_SPACE
        self.static = layer

    def update_scan(self, ranges: np.ndarray, angles: np.ndarray, T_map_laser: np.ndarray) -> None:
        """LiDAR obstacle layer: clear along the beams, then mark the returns.

        ranges, angles: (N,) [m], [rad] in the laser frame (REP-117, as `scan_points` reads them).
        T_map_laser: 4x4 pose of the laser in `map`.
        """
        p = self.params
        hits, misses = scan_points(ranges, angles, range_min=p.laser_range_min_m,
                                   range_max=p.raytrace_range_m)
        R, t = T_map_laser[:2, :2], T_map_laser[:2, 3]
        hits_xy = hits @ R.T + t
        miss_xy = misses @ R.T + t
        free = trace_rays(self.grid, t, hits_xy)
        # Beams with no return clear up to the first cell this layer holds lethal, not through it.
        if len(miss_xy):
            free |= trace_rays(self.grid, t, miss_xy, blocked=self.lidar == LETHAL_OBSTACLE)
        self.lidar[free] = FREE_SPACE
        near = np.hypot(*(hits_xy - t).T) <= p.obstacle_range_m
        rc = self.grid.world_to_cell(hits_xy[near])
        rc = rc[self.grid.contains(rc)]
        self.lidar[rc[:, 0], rc[:, 1]] = LETHAL_OBSTACLE

    def mark_uav_obstacles(self, points_map: np.ndarray) -> int:
        """UAV obstacle layer: mark the cells of the points (N, 3) [m] in `map` inside the height
        window. Marking only: nothing here or in the LiDAR layer clears them. Returns the number
        of newly marked cells."""
        pts = np.asarray(points_map, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"UAV obstacle points must be (N, 3), got shape {pts.shape}")
        p = self.params
        pts = pts[(pts[:, 2] >= p.obstacle_min_z_m) & (pts[:, 2] <= p.obstacle_max_z_m)]
        rc = self.grid.world_to_cell(pts[:, :2])
        rc = rc[self.grid.contains(rc)]
        before = int((self.uav == LETHAL_OBSTACLE).sum())
        self.uav[rc[:, 0], rc[:, 1]] = LETHAL_OBSTACLE
        return int((self.uav == LETHAL_OBSTACLE).sum()) - before

    def uav_share(self, xy: np.ndarray) -> float:
        """Share of the planar points (M, 2) [m] in `map` whose cells the UAV layer marks lethal
        (points outside the grid count as unmarked); 1.0 for no points."""
        pts = np.asarray(xy, dtype=float).reshape(-1, 2)
        if len(pts) == 0:
            return 1.0
        rc = self.grid.world_to_cell(pts)
        inside = self.grid.contains(rc)
        marked = np.zeros(len(pts), bool)
        marked[inside] = self.uav[rc[inside, 0], rc[inside, 1]] == LETHAL_OBSTACLE
        return float(marked.mean())

    def reset_uav_layer(self) -> None:
        """Forget the UAV marks (e.g. to restamp from a rebuilt obstacle store)."""
        self.uav[:] = NO_INFORMATION

    def update(self) -> np.ndarray:
        """Recompute the master grid from the layers; returns `costs` (height, width) uint8."""
        master = self.static.copy()
        combine_max(master, self.lidar)
        combine_max(master, self.uav)
        self._inflate(master)
        self.costs = master
        return master

    def _inflate(self, master: np.ndarray) -> None:
        lethal = master == LETHAL_OBSTACLE
        if not lethal.any():
            return
        # Exact Euclidean distance in cells to the nearest lethal cell (cv2's precise mask is
        # the Felzenszwalb EDT, same values as scipy's distance_transform_edt, ~4x faster).
        d = cv2.distanceTransform((~lethal).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        d2 = np.rint(np.square(d, dtype=np.float32)).astype(np.int64)
        np.minimum(d2, len(self._lut) - 1, out=d2)
        cost = self._lut[d2]
        unknown = master == NO_INFORMATION
        # InflationLayer::updateCosts with inflate_unknown = false: unknown cells take the
        # inflated cost only when it is at least INSCRIBED; elsewhere the larger cost wins.
        np.maximum(master, cost, out=master, where=~unknown)
        take = unknown & (cost >= INSCRIBED_INFLATED_OBSTACLE)
        master[take] = cost[take]

    def cost_at(self, xy: np.ndarray) -> np.ndarray:
        """Costs (N,) at positions (N, 2) [m] in `map`; NO_INFORMATION outside the grid."""
        rc = self.grid.world_to_cell(xy)
        inside = self.grid.contains(rc)
        out = np.full(len(rc), NO_INFORMATION, dtype=np.uint8)
        out[inside] = self.costs[rc[inside, 0], rc[inside, 1]]
        return out
