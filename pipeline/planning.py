"""Global planning on a costmap, path following for a differential drive, and stuck recovery.

- :class:`GlobalPlanner`: Dijkstra over the 8-connected costmap (scipy.sparse.csgraph, the
  navfn/global_planner cost model: a step costs its length times `neutral_cost + cost_factor *
  cost`, cells at or above `lethal_cost` impassable; 200 by default, below costmap_2d's
  INSCRIBED 253, for a margin against cell quantisation, pose error and corner cutting). A
  near goal is searched within a cost budget first. Unknown cells follow `unknown_policy`:
  "penalty" (traversable at `unknown_cost`), "lethal" or "free". One search from the robot gives
  the cost-to-go to every cell (:class:`CostToGo`), which exploration reuses for every frontier.
- :class:`PurePursuit`: follows a path within the velocity limits, rotating in place first when
  the path turns behind the robot.
- :class:`Recovery`: a small state machine the app steps while following: it notices a robot
  that stopped progressing and proposes back-up then rotate-in-place, then gives up.

Typed errors (:class:`StartOccupied`, :class:`GoalOccupied`, :class:`NoPath`) leave the decision
(blacklist the goal, recover, retry) to the app.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import cast

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from pipeline.costmap import INSCRIBED_INFLATED_OBSTACLE, LETHAL_OBSTACLE, NO_INFORMATION, Costmap
from pipeline.frames import GridMap, wrap_angle
from pipeline.params import param

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlanningParams:
    neutral_cost: float = param(50.0, lo=1.0, hi=1000.0, doc="cost of a free step (global_planner)")
    cost_factor: float = param(0.8, lo=0.0, hi=100.0, doc="step cost added per unit of cell cost")
    unknown_policy: str = param("penalty", choices=("penalty", "lethal", "free"),
                                doc="unknown cells: traversable at unknown_cost, forbidden, or free")
    unknown_cost: int = param(120, lo=0, hi=252, doc="cell cost an unknown cell counts as (penalty)")
    lethal_cost: int = param(200, lo=1, hi=253,
                             doc="cells at or above are impassable (costmap_2d's INSCRIBED is 253; "
                                 "lower keeps a margin for cell quantisation and pose error)")
    goal_tolerance_m: float = param(0.15, unit="m", lo=0.0, hi=5.0,
                                    doc="an occupied goal moves to the nearest reachable cell this close")
    # Path following (pure pursuit) within the TurtleBot3 Burger's limits.
    max_linear_mps: float = param(0.22, unit="m/s", lo=0.01, hi=5.0, doc="linear speed limit")
    max_angular_rps: float = param(2.84, unit="rad/s", lo=0.1, hi=20.0, doc="angular speed limit")
    lookahead_m: float = param(0.20, unit="m", lo=0.05, hi=5.0, doc="pure pursuit lookahead")
    rotate_in_place_deg: float = param(50.0, unit="deg", lo=5.0, hi=180.0,
                                       doc="turn on the spot when the lookahead point is this far off")
    heading_gain: float = param(2.5, unit="1/s", lo=0.1, hi=50.0, doc="turn rate per rad of heading error")
    xy_goal_tolerance_m: float = param(0.08, unit="m", lo=0.01, hi=2.0, doc="goal reached within this")
    slowdown_m: float = param(0.3, unit="m", lo=0.0, hi=5.0, doc="speed ramps down over this near the goal")
    # Recovery when stuck.
    stuck_time_s: float = param(4.0, unit="s", lo=0.5, hi=120.0,
                                doc="no progress for this long while following: stuck")
    stuck_progress_m: float = param(0.05, unit="m", lo=0.001, hi=2.0, doc="progress that resets the clock")
    backup_m: float = param(0.10, unit="m", lo=0.0, hi=2.0, doc="recovery: back up this far")
    backup_speed_mps: float = param(0.05, unit="m/s", lo=0.01, hi=1.0, doc="recovery: backing speed")
    rotate_deg: float = param(360.0, unit="deg", lo=0.0, hi=720.0, doc="recovery: spin this much")
    rotate_speed_rps: float = param(1.0, unit="rad/s", lo=0.1, hi=10.0, doc="recovery: spin rate")
    max_recoveries: int = param(2, lo=0, hi=20, doc="recovery rounds before giving up on the goal")


class PlanningError(RuntimeError):
    """Base of the planner's typed failures."""


class StartOccupied(PlanningError):
    """The start cell is lethal (the robot is inside an obstacle, or off the map)."""


class GoalOccupied(PlanningError):
    """No traversable cell within goal tolerance of the goal."""


class NoPath(PlanningError):
    """The goal is not connected to the start through traversable cells."""


@dataclass(frozen=True)
class Path:
    """A planned path in `map`: `xy` (N, 2) [m] cell centres from start to goal, `cells` (N, 2)
    (row, col), `cost` in planner units and `length_m`."""

    xy: np.ndarray
    cells: np.ndarray
    cost: float

    @property
    def length_m(self) -> float:
        return float(np.hypot(*np.diff(self.xy, axis=0).T).sum()) if len(self.xy) > 1 else 0.0


_OFFSETS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)])
_STEP_M = np.hypot(*_OFFSETS.T)  # step lengths in cells
_ESCAPE_RADIUS_M = 0.2  # around the start, inscribed cells may be crossed (see cost_to_go)
_ESCAPE_CELLS = 4  # path cells next to the robot on which such cells do not block the path


class CostToGo:
    """One Dijkstra search from a start cell: cost to every cell and the tree back to the start."""

    def __init__(self, grid: GridMap, start_rc: tuple[int, int], dist: np.ndarray, pred: np.ndarray,
                 passable: np.ndarray):
        self.grid = grid
        self.start_rc = start_rc
        self.dist = dist  # (height, width) float, inf where unreachable
        self.passable = passable  # (height, width) bool: cells the robot's centre may enter
        self._pred = pred  # (padded nodes,) predecessor, -9999 at the start and unreached

    def cost_at(self, xy: np.ndarray) -> np.ndarray:
        """Costs (N,) to positions (N, 2) [m]; inf outside the grid or unreachable."""
        rc = self.grid.world_to_cell(xy)
        inside = self.grid.contains(rc)
        out = np.full(len(rc), np.inf)
        out[inside] = self.dist[rc[inside, 0], rc[inside, 1]]
        return out

    def path_to_cell(self, goal_rc: tuple[int, int]) -> Path:
        r, c = int(goal_rc[0]), int(goal_rc[1])
        if not np.isfinite(self.dist[r, c]):
            raise NoPath(f"cell {(r, c)} is not reachable from {self.start_rc}")
        wp = self.grid.width + 2
        node = (r + 1) * wp + (c + 1)
        start = (self.start_rc[0] + 1) * wp + (self.start_rc[1] + 1)
        nodes = [node]
        while node != start:
            node = int(self._pred[node])
            nodes.append(node)
        along = np.array(nodes[::-1])
        cells = np.stack([along // wp - 1, along % wp - 1], axis=1)
        return Path(self.grid.cell_to_world(cells), cells, float(self.dist[r, c]))

    def path_to(self, goal_xy, *, tolerance_m: float = 0.0) -> Path:
        """Path to `goal_xy` (2,) [m], or to the cheapest reachable cell within `tolerance_m`.

        Raises GoalOccupied when no cell within tolerance is traversable (outside the grid,
        lethal, inscribed) and NoPath when traversable goal cells exist but none is connected
        to the start.
        """
        goal_rc = self.grid.world_to_cell(np.asarray(goal_xy, dtype=float))[0]
        if np.isfinite(self.cost_at(np.asarray(goal_xy, dtype=float))[0]):
            return self.path_to_cell(goal_rc)
        rc = _cells_within(self.grid, goal_rc, tolerance_m)
        if len(rc) == 0:
            raise GoalOccupied(f"goal {np.round(goal_xy, 3).tolist()} is outside the costmap")
        d = self.dist[rc[:, 0], rc[:, 1]]
        if np.isfinite(d).any():
            return self.path_to_cell(rc[int(np.argmin(d))])
        if not self.passable[rc[:, 0], rc[:, 1]].any():
            raise GoalOccupied(f"no traversable cell within {tolerance_m} m of goal "
                               f"{np.round(goal_xy, 3).tolist()}")
        raise NoPath(f"goal {np.round(goal_xy, 3).tolist()} not reachable from cell {self.start_rc}")


def _cells_within(grid: GridMap, rc: np.ndarray, radius_m: float) -> np.ndarray:
    r = int(np.ceil(radius_m / grid.resolution))
    dr, dc = np.mgrid[-r:r + 1, -r:r + 1]
    keep = np.hypot(dr, dc) * grid.resolution <= radius_m + 1e-9
    cells = np.stack([rc[0] + dr[keep], rc[1] + dc[keep]], axis=1)
    return cells[grid.contains(cells)]


class GlobalPlanner:
    """Dijkstra planner over a costmap; keeps the graph structure of the last grid shape.

    The graph has a one-cell impassable border so every node has exactly 8 edges: the sparse
    structure is built once per shape and only the weights change with the costmap.
    """

    def __init__(self, *, params: PlanningParams = PlanningParams()):
        self.params = params
        self._shape: tuple[int, int] | None = None

    def traversal_cost(self, costs: np.ndarray) -> np.ndarray:
        """(height, width) float cost of entering each cell per cell length; inf if impassable."""
        p = self.params
        c = costs.astype(np.float64)
        unknown = costs == NO_INFORMATION
        if p.unknown_policy == "penalty":
            c[unknown] = p.unknown_cost
        elif p.unknown_policy == "free":
            c[unknown] = 0.0
        out = p.neutral_cost + p.cost_factor * c
        out[(costs >= p.lethal_cost) & ~unknown] = np.inf
        if p.unknown_policy == "lethal":
            out[unknown] = np.inf
        return out

    def cost_to_go(self, costmap: Costmap, start_xy, *, limit: float = np.inf) -> CostToGo:
        """Dijkstra from `start_xy` (2,) [m in `map`] over the costmap.

        limit: stop expanding cells costlier than this (cost units of `CostToGo.dist`); cells
            beyond it read as unreachable, cells within it get their exact cost.
        An inscribed start cell (the robot grazing an obstacle's inflation) is allowed so that
        it can drive out; a lethal or off-map start raises StartOccupied.
        """
        grid, costs = costmap.grid, costmap.costs
        start_rc = grid.world_to_cell(np.asarray(start_xy, dtype=float))[0]
        if not grid.contains(start_rc)[0]:
            raise StartOccupied(f"start {np.round(start_xy, 3).tolist()} is outside the costmap")
        s = (int(start_rc[0]), int(start_rc[1]))
        if costs[s] == LETHAL_OBSTACLE:
            raise StartOccupied(f"start {np.round(start_xy, 3).tolist()} is in a lethal cell")
        cell = self.traversal_cost(costs)
        # Inscribed cells near the start stay passable, dearly, so a robot that drifted into an
        # inflation zone can plan its way out instead of failing with StartOccupied.
        escape = ((costs >= self.params.lethal_cost) & (costs < LETHAL_OBSTACLE)
                  & _disk(grid, start_rc, _ESCAPE_RADIUS_M))
        cell[escape] = self.params.neutral_cost + self.params.cost_factor * 4 * INSCRIBED_INFLATED_OBSTACLE
        h, w = grid.shape
        graph = self._graph(cell)
        start = (s[0] + 1) * (w + 2) + (s[1] + 1)
        dist, pred = dijkstra(graph, directed=True, indices=start, return_predecessors=True,
                              limit=limit / grid.resolution)
        dist = dist.reshape(h + 2, w + 2)[1:-1, 1:-1] * grid.resolution
        return CostToGo(grid, s, dist, pred, np.isfinite(cell))

    def plan(self, costmap: Costmap, start_xy, goal_xy) -> Path:
        """Cheapest path from `start_xy` to `goal_xy` (2,) [m in `map`].

        For a goal near compared with the map, the search first stops at a budget of 1.5 times
        the free straight-line cost plus 1 m (Dijkstra is exact for every cell within it, so a
        near goal costs a local search); only when the goal lies beyond it is the whole map
        searched.
        """
        tol = self.params.goal_tolerance_m
        straight = float(np.hypot(*(np.asarray(goal_xy, float) - np.asarray(start_xy, float))))
        reach_m = 1.5 * straight + 1.0
        g = costmap.grid
        if reach_m < 0.5 * np.hypot(g.width, g.height) * g.resolution:
            try:
                return self.cost_to_go(costmap, start_xy, limit=reach_m * self.params.neutral_cost
                                       ).path_to(goal_xy, tolerance_m=tol)
            except NoPath:
                pass
        return self.cost_to_go(costmap, start_xy).path_to(goal_xy, tolerance_m=tol)

    def path_blocked(self, path: Path, costmap: Costmap, *, from_index: int = 0) -> bool:
        """True when a cell of the path from `from_index` on has become impassable (replan)."""
        cells = path.cells[from_index:]
        if len(cells) == 0:
            return False
        if not costmap.grid.contains(cells).all():
            return True
        c = costmap.costs[cells[:, 0], cells[:, 1]]
        blocked = (c >= self.params.lethal_cost) & (c != NO_INFORMATION)
        if self.params.unknown_policy == "lethal":
            blocked |= c == NO_INFORMATION
        # The cells next to the robot may cross the inflation zone it is driving out of (see
        # cost_to_go): there only a lethal cell blocks.
        blocked[:_ESCAPE_CELLS] = c[:_ESCAPE_CELLS] == LETHAL_OBSTACLE
        return bool(blocked.any())

    def _graph(self, cell: np.ndarray) -> sp.csr_matrix:
        """The graph for traversal costs `cell`; only the edges around changed cells are redone."""
        h, w = cell.shape
        hp, wp = h + 2, w + 2
        n = hp * wp
        if self._shape != (h, w):
            idx = np.arange(n).reshape(hp, wp)
            ind = np.empty((hp, wp, 8), dtype=np.int32)
            for k, (dr, dc) in enumerate(_OFFSETS):
                ind[:, :, k] = np.clip(idx + dr * wp + dc, 0, n - 1)
            self._neighbours = ind.reshape(n, 8)
            self._weights = np.empty((n, 8))
            self._padded = np.full((hp, wp), np.nan)  # NaN never equals: the first call is full
            self._csr = sp.csr_matrix((self._weights.reshape(-1), ind.reshape(-1),
                                       np.arange(0, 8 * n + 1, 8, dtype=np.int32)), shape=(n, n))
            self._shape = (h, w)
        padded = np.full((hp, wp), np.inf)
        padded[1:-1, 1:-1] = cell
        changed = np.nonzero((padded != self._padded).reshape(-1))[0]
        if len(changed) > n // 20:
            self._fill_all(padded)
        elif len(changed):
            # Edges out of a changed node and out of its neighbours (into it) change.
            rows = np.unique(np.concatenate([changed, self._neighbours[changed].reshape(-1)]))
            flat = padded.reshape(-1)
            self._weights[rows] = (flat[rows, None] + flat[self._neighbours[rows]]) * (0.5 * _STEP_M)
        self._padded = padded
        # The CSR matrix holds a view of the weights; make sure it still does.
        assert np.shares_memory(self._csr.data, self._weights)
        return self._csr

    def _fill_all(self, padded: np.ndarray) -> None:
        hp, wp = padded.shape
        # Per-offset planes are contiguous (fast), then one transposed copy into the CSR layout.
        planes = np.full((8, hp, wp), np.inf)
        inner = padded[1:-1, 1:-1]
        for k, (dr, dc) in enumerate(_OFFSETS):
            # A step costs its length times the mean cost of the two cells it joins.
            out = planes[k, 1:-1, 1:-1]
            np.add(inner, padded[1 + dr:hp - 1 + dr, 1 + dc:wp - 1 + dc], out=out)
            out *= 0.5 * _STEP_M[k]
        np.copyto(self._weights, planes.reshape(8, -1).T)


def plan(costmap: Costmap, start_xy, goal_xy, *, params: PlanningParams = PlanningParams()) -> Path:
    """One-off plan (a UGV's loop should keep its GlobalPlanner: it reuses the graph)."""
    return GlobalPlanner(params=params).plan(costmap, start_xy, goal_xy)


def _disk(grid: GridMap, rc: np.ndarray, radius_m: float) -> np.ndarray:
    mask = np.zeros(grid.shape, dtype=bool)
    cells = _cells_within(grid, rc, radius_m)
    mask[cells[:, 0], cells[:, 1]] = True
    return mask


@dataclass(frozen=True)
class Command:
    v: float  # [m/s] forward
    w: float  # [rad/s] counter-clockwise
    done: bool = False


class PurePursuit:
    """Pure pursuit along a path for a differential drive (velocity limits from the params).

    Progress along the path only moves forward (`index`), so a path that doubles back is
    followed in order; the app checks `planner.path_blocked(path, costmap, from_index=follower.index)`.
    """

    def __init__(self, path: Path, *, params: PlanningParams = PlanningParams()):
        if len(path.xy) == 0:
            raise ValueError("cannot follow an empty path")
        self.path = path
        self.params = params
        self.index = 0

    def command(self, x: float, y: float, yaw: float) -> Command:
        """Velocity command for the robot pose (x, y [m], yaw [rad]) in `map`."""
        p = self.params
        xy = self.path.xy
        pos = np.array([x, y])
        goal = xy[-1]
        dist_goal = float(np.hypot(*(goal - pos)))
        if dist_goal <= p.xy_goal_tolerance_m:
            return Command(0.0, 0.0, True)
        # Closest point ahead of the progress index (a short window keeps it local).
        window = xy[self.index:self.index + 40]
        self.index += int(np.argmin(np.hypot(*(window - pos).T)))
        ahead = np.hypot(*(xy[self.index:] - pos).T)
        far = np.nonzero(ahead >= p.lookahead_m)[0]
        target = xy[self.index + far[0]] if len(far) else goal
        alpha = float(wrap_angle(np.arctan2(target[1] - y, target[0] - x) - yaw))
        if abs(alpha) > np.radians(p.rotate_in_place_deg):
            return Command(0.0, float(np.clip(p.heading_gain * alpha, -p.max_angular_rps, p.max_angular_rps)))
        L = max(float(np.hypot(*(target - pos))), 1e-6)
        curvature = 2.0 * np.sin(alpha) / L
        v = p.max_linear_mps * min(1.0, dist_goal / p.slowdown_m) if p.slowdown_m > 0 else p.max_linear_mps
        v = max(v, 0.2 * p.max_linear_mps)
        w = v * curvature
        if abs(w) > p.max_angular_rps:  # keep the curvature, slow down
            v *= p.max_angular_rps / abs(w)
            w = float(np.sign(w) * p.max_angular_rps)
        return Command(float(v), float(w))


class Recovery:
    """Stuck detection and recovery sequencing (nav2's back-up and spin), stepped by the app.

    Call :meth:`update` every control tick with the simulated time and pose while the robot
    follows a path. It returns None while the robot progresses (keep following), a
    :class:`Command` to execute while recovering, and once `gave_up` (after `max_recoveries`
    rounds without progress) a stop command with done=True: the app then blacklists the goal.
    """

    def __init__(self, *, params: PlanningParams = PlanningParams()):
        self.params = params
        self.reset()

    @property
    def gave_up(self) -> bool:
        return self.state == "gave_up"

    def reset(self) -> None:
        """A new goal: forget the history."""
        self.state = "following"  # following | backup | rotate | gave_up
        self.rounds = 0
        self._anchor_t: float | None = None
        self._anchor_xy = np.zeros(2)
        self._phase_start: tuple[float, np.ndarray, float] | None = None

    def update(self, t_s: float, x: float, y: float, yaw: float) -> Command | None:
        p = self.params
        pos = np.array([x, y])
        if self.state == "gave_up":
            return Command(0.0, 0.0, True)
        if self.state == "following":
            if self._anchor_t is None or np.hypot(*(pos - self._anchor_xy)) >= p.stuck_progress_m:
                self._anchor_t, self._anchor_xy = t_s, pos
                return None
            if t_s - self._anchor_t < p.stuck_time_s:
                return None
            if self.rounds >= p.max_recoveries:
                self.state = "gave_up"
                log.info("stuck after %d recoveries: giving up on the goal", self.rounds)
                return Command(0.0, 0.0, True)
            self.rounds += 1
            self.state = "backup"
            self._phase_start = (t_s, pos, yaw)
            log.info("stuck: recovery round %d (back up, then rotate)", self.rounds)
        t0, xy0, yaw0 = cast(tuple[float, np.ndarray, float], self._phase_start)  # set when the recovery began
        if self.state == "backup":
            # Time-bounded as well: backing into something must not hang the robot.
            if (np.hypot(*(pos - xy0)) < p.backup_m
                    and t_s - t0 < 2.0 * p.backup_m / p.backup_speed_mps):
                return Command(-p.backup_speed_mps, 0.0)
            self.state = "rotate"
            self._phase_start = (t_s, pos, yaw)
            t0 = t_s
        if self.state == "rotate":
            if t_s - t0 < np.radians(p.rotate_deg) / p.rotate_speed_rps:
                return Command(0.0, p.rotate_speed_rps)
            self.state = "following"
            self._anchor_t, self._anchor_xy = t_s, pos
        return None
