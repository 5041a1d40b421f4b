"""Frontier exploration with K-means assignment (thesis section 2.1; Goodwin and Nokleby).

Frontiers (Yamauchi 1997) are the free cells of the merged map next to unknown ones, grouped by
8-connectivity (scipy.ndimage.label) and kept from `min_frontier_cells` up. Each cycle:

- `kmeans`: the reachable frontier cells are clustered by K-means (scipy kmeans2, k-means++
  seeding, a fixed seed, the best of `kmeans_n_init` restarts; scikit-learn's KMeans measured
  ~140 ms a call here, mostly thread-pool set-up) into k clusters, k the number of UGVs that
  can reach any frontier; each cluster's goal for a robot
  is its reachable cell nearest the cluster centroid, and clusters go to robots by the
  assignment that minimises the total planned cost (scipy linear_sum_assignment over each
  robot's Dijkstra cost-to-go);
- `nearest` (the baseline): each robot independently takes its cheapest frontier cell.

Goals the app gave up on are blacklisted (`blacklist`, with `blacklist_radius_m`), and a robot
ignores frontier cells within `min_goal_distance_m` of itself; exploration is done when no robot
can reach a frontier cell that is left.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
from scipy import ndimage
from scipy.cluster.vq import kmeans2
from scipy.optimize import linear_sum_assignment

from pipeline.occupancy import OccupancyGrid
from pipeline.params import param
from pipeline.planning import CostToGo

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExplorationParams:
    strategy: str = param("kmeans", choices=("kmeans", "nearest"),
                          doc="frontier assignment: K-means clusters or nearest frontier")
    min_frontier_cells: int = param(5, lo=1, hi=10000, doc="smaller frontiers are ignored")
    free_threshold: int = param(40, unit="%", lo=0, hi=99,
                                doc="merged-map cells at or below are free (one clean LiDAR pass: 35)")
    blacklist_radius_m: float = param(0.25, unit="m", lo=0.0, hi=10.0,
                                      doc="frontier cells this close to a given-up goal are ignored")
    kmeans_seed: int = param(0, lo=0, hi=2**31 - 1, doc="K-means seed (deterministic runs)")
    kmeans_n_init: int = param(4, lo=1, hi=100, doc="K-means restarts")
    min_goal_distance_m: float = param(0.2, unit="m", lo=0.0, hi=5.0,
                                       doc="a robot ignores frontier cells this close (it stands on "
                                           "them; its LiDAR sees nothing within range_min)")
    reassign_period_s: float = param(2.0, unit="s", lo=0.1, hi=600.0,
                                     doc="the app reassigns frontiers this often (and on arrival)")


@dataclass(frozen=True)
class Frontier:
    """One connected frontier: `cells` (M, 2) (row, col) and `xy` (M, 2) [m] in the map frame."""

    cells: np.ndarray
    xy: np.ndarray

    @property
    def centroid(self) -> np.ndarray:
        return self.xy.mean(axis=0)

    @property
    def size(self) -> int:
        return len(self.cells)


def find_frontiers(merged: OccupancyGrid, *, min_cells: int = 5, free_threshold: int = 40,
                   blacklist: np.ndarray | None = None, blacklist_radius_m: float = 0.0
                   ) -> list[Frontier]:
    """Frontiers of `merged`: free cells 4-adjacent to unknown, 8-connected groups of at least
    `min_cells`; cells within `blacklist_radius_m` of a `blacklist` point (B, 2) [m] removed."""
    free = merged.free(free_threshold)
    near_unknown = ndimage.binary_dilation(merged.unknown(), structure=ndimage.generate_binary_structure(2, 1))
    mask = free & near_unknown
    if blacklist is not None and len(blacklist) and blacklist_radius_m > 0:
        centres = merged.grid.cell_centers()
        rc = np.argwhere(mask)
        xy = centres[rc[:, 0], rc[:, 1]]
        d = np.hypot(xy[:, None, 0] - blacklist[None, :, 0], xy[:, None, 1] - blacklist[None, :, 1])
        drop = rc[(d <= blacklist_radius_m).any(axis=1)]
        mask[drop[:, 0], drop[:, 1]] = False
    labels, n = ndimage.label(mask, structure=np.ones((3, 3)))
    if n == 0:
        return []
    rc = np.argwhere(labels > 0)
    lab = labels[rc[:, 0], rc[:, 1]]
    order = np.argsort(lab, kind="stable")
    rc, lab = rc[order], lab[order]
    splits = np.searchsorted(lab, np.arange(1, n + 1))
    out = []
    for cells in np.split(rc, splits[1:]):
        if len(cells) >= min_cells:
            out.append(Frontier(cells, merged.grid.cell_to_world(cells)))
    return out


@dataclass(frozen=True)
class Assignment:
    """Per robot: its goal (2,) [m] in `map` or None, the planned cost to it (inf for None) and
    the index of its frontier group in `groups` (K-means clusters or connected frontiers)."""

    goals: list[np.ndarray | None]
    costs: list[float]
    group_of: list[int | None]
    groups: list[np.ndarray]  # (M_j, 2) [m] frontier cells of each group
    frontiers: list[Frontier]
    done: bool  # no robot can reach any frontier


def assign_frontiers(merged: OccupancyGrid, fields: Sequence[CostToGo], params: ExplorationParams, *,
                     blacklist: np.ndarray | None = None) -> Assignment:
    """Goals for every robot on the merged map.

    fields: per robot, its planner's cost-to-go from its current pose (GlobalPlanner.cost_to_go
        on its own costmap), so costs are planned path costs, not straight-line distances.
    blacklist: (B, 2) [m] goals given up on (NoPath, GoalOccupied, recovery gave up).
    """
    frontiers = find_frontiers(merged, min_cells=params.min_frontier_cells,
                               free_threshold=params.free_threshold,
                               blacklist=None if blacklist is None else np.asarray(blacklist, float).reshape(-1, 2),
                               blacklist_radius_m=params.blacklist_radius_m)
    n_robots = len(fields)
    empty = Assignment([None] * n_robots, [np.inf] * n_robots, [None] * n_robots, [], frontiers, True)
    if not frontiers or n_robots == 0:
        return empty
    xy = np.vstack([f.xy for f in frontiers])
    group = np.concatenate([np.full(f.size, i) for i, f in enumerate(frontiers)])
    cost = np.stack([f.cost_at(xy) for f in fields])  # (robots, cells)
    for i, f in enumerate(fields):
        here = f.grid.cell_to_world(np.array([f.start_rc]))[0]
        cost[i, np.hypot(*(xy - here).T) < params.min_goal_distance_m] = np.inf
    reachable = np.isfinite(cost)
    keep = reachable.any(axis=0)
    if not keep.any():
        return empty
    xy, group, cost, reachable = xy[keep], group[keep], cost[:, keep], reachable[:, keep]
    if params.strategy == "nearest":
        goals: list[np.ndarray | None] = []
        costs: list[float] = []
        group_of: list[int | None] = []
        for i in range(n_robots):
            if not reachable[i].any():
                goals.append(None)
                costs.append(np.inf)
                group_of.append(None)
                continue
            j = int(np.argmin(cost[i]))
            goals.append(xy[j])
            costs.append(float(cost[i, j]))
            group_of.append(int(group[j]))
        groups = [f.xy for f in frontiers]
        return Assignment(goals, costs, group_of, groups, frontiers, False)
    active = np.nonzero(reachable.any(axis=1))[0]
    k = min(len(active), len(xy))
    labels = _kmeans(xy, k, seed=params.kmeans_seed, n_init=params.kmeans_n_init)
    k = int(labels.max()) + 1
    groups = [xy[labels == j] for j in range(k)]
    centroids = np.stack([g.mean(axis=0) for g in groups])
    # Goal of cluster j for robot i: its reachable cell nearest the centroid (the centroid itself
    # may be unknown or inside an obstacle).
    big = 1e18
    goal_idx = np.full((n_robots, k), -1)
    matrix = np.full((n_robots, k), big)
    to_centroid = np.hypot(xy[:, 0:1] - centroids[None, :, 0], xy[:, 1:2] - centroids[None, :, 1])
    for j in range(k):
        members = np.nonzero(labels == j)[0]
        for i in active.tolist():
            ok = members[reachable[i, members]]
            if len(ok):
                g = ok[np.argmin(to_centroid[ok, j])]
                goal_idx[i, j], matrix[i, j] = g, cost[i, g]
    rows, cols = linear_sum_assignment(matrix)
    goals, costs, group_of = [None] * n_robots, [np.inf] * n_robots, [None] * n_robots
    for i, j in zip(rows, cols):
        if matrix[i, j] < big:
            goals[i], costs[i], group_of[i] = xy[goal_idx[i, j]], float(matrix[i, j]), int(j)
    log.debug("K-means: %d frontier cells in %d clusters for %d robots", len(xy), k, n_robots)
    return Assignment(goals, costs, group_of, groups, frontiers, False)


def _kmeans(xy: np.ndarray, k: int, *, seed: int, n_init: int) -> np.ndarray:
    """(N,) cluster labels 0..k-1 of points (N, 2): the lowest-inertia of `n_init` k-means++ runs.

    Labels are renumbered densely, so an emptied cluster never leaves a gap.
    """
    rng = np.random.default_rng(seed)
    best, best_inertia = None, np.inf
    for _ in range(n_init):
        centres, labels = kmeans2(xy, k, minit="++", seed=rng)
        inertia = float(((xy - centres[labels]) ** 2).sum())
        if inertia < best_inertia:
            best, best_inertia = labels, inertia
    return np.unique(cast(np.ndarray, best), return_inverse=True)[1]  # n_init >= 1: best is set
