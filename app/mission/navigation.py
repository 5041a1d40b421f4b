"""One UGV's navigation, behind an interface shaped like nav2's NavigateToPose action.

`UgvNavigator.navigate_to(goal, path)` starts a goal and returns its `NavigationHandle` (status,
feedback, result, cancel); `control(t, pose, neighbours)` runs the controller at its rate. The
executive (app/mission/fleet.py) chooses the goals (frontier assignment) and keeps the maps; the
navigator keeps the robot's costmap, follows the path, replans, recovers and keeps clear of the
other robots, as move_base / nav2's planner, controller and behaviour servers do. A navigator for
nav2 itself would implement the same interface on its action client.

`CostmapNavigator` is the first implementation: the layered costmap (the merged map as its
static layer, the robot's LiDAR, the UAV obstacle layer), a Dijkstra global planner, pure pursuit
and the recovery behaviours of pipeline/.
"""

from __future__ import annotations

import copy
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from app.interfaces import LaserScan, Ugv
from app.config import Config
from app.mission.events import Level
from pipeline.costmap import LETHAL_OBSTACLE, Costmap
from pipeline.frames import yaw_of
from pipeline.occupancy import OccupancyGrid
from pipeline.planning import CostToGo, GlobalPlanner, Path, PlanningError, PurePursuit, Recovery, StartOccupied

ESCAPE_RADIUS_M = 0.3  # a robot on a lethal cell plans from the nearest free cell this close
ROBOT_LOOKAHEAD_M = 0.6  # the part of the path checked for other robots
ROBOT_CLEARANCE_M = 0.35  # centre distance kept from another robot (two radii + 0.14 m)
YIELD_WAIT_S = 4.0  # a robot with lower priority waits this long before replanning around
YIELD_GIVE_UP_S = 12.0  # a robot blocked by others this long gives its goal up

Status = Literal["active", "succeeded", "aborted", "canceled"]


@dataclass
class NavigationHandle:
    """A goal's handle, as nav2's action client gives it: `status`, `reason` once it ended."""

    goal: np.ndarray
    operator: bool = False  # sent by the operator (Fleet.send), not by the assignment
    status: Status = "active"
    reason: str = ""  # why it was aborted or canceled
    # feedback, computed when asked (not on every controller tick): [m] along the path still to drive
    remaining: Callable[[], float] = field(default=lambda: math.nan, repr=False)

    @property
    def active(self) -> bool:
        return self.status == "active"

    @property
    def distance_remaining_m(self) -> float:
        return self.remaining() if self.active else math.nan


@dataclass(frozen=True)
class Neighbour:
    """Another robot near this one, as the executive shares it: where it is, whether it drives a
    goal now, and whether it goes first (it is earlier in the fleet's order)."""

    xy: np.ndarray
    moving: bool
    first: bool


class UgvNavigator(ABC):
    """What the executive asks of one robot's navigation."""

    handle: NavigationHandle | None  # the goal being driven, or None
    costmap: Costmap  # the robot's layered costmap (nav2's global_costmap), UAV layer included
    cmd: tuple[float, float]  # the last velocity command sent (v [m/s], w [rad/s])
    waiting_since: float | None  # waiting for another robot to pass since then [s]
    no_plan_since: float | None  # cost_to_go has failed since then, in a row [s]

    @abstractmethod
    def navigate_to(self, goal_xy, path: Path, *, operator: bool = False) -> NavigationHandle:
        """Drive `path` to `goal_xy` (2,) [m in map], replacing any goal being driven."""

    @abstractmethod
    def plan(self, start_xy, goal_xy) -> Path:
        """A path on this robot's costmap (PlanningError when there is none)."""

    @abstractmethod
    def cost_to_go(self, t: float, xy: np.ndarray) -> CostToGo | None:
        """This robot's cost-to-go field from `xy` (the frontier assignment's input), or None."""

    @abstractmethod
    def control(self, t: float, T_map_base: np.ndarray, neighbours: list[Neighbour]) -> None:
        """One controller tick: follow, replan, recover or wait, and send the velocity command."""

    @abstractmethod
    def cancel(self, why: str = "") -> None:
        """End the goal and brake the robot to rest."""

    @abstractmethod
    def idle(self) -> None:
        """No goal: hold the robot with a zero velocity."""

    @abstractmethod
    def update_costmap(self, merged: OccupancyGrid, scan: LaserScan | None, T_map_base: np.ndarray) -> None:
        """The merged map and the robot's latest scan into its costmap."""

    @abstractmethod
    def set_config(self, config: Config) -> None:
        """Live parameter changes (already validated)."""

    @property
    def path_xy(self) -> np.ndarray:
        """(N, 2) [m] the path being followed (empty without a goal)."""
        return np.zeros((0, 2))


class CostmapNavigator(UgvNavigator):
    """Today's stack: layered costmap, global planner, pure pursuit and recovery on one robot."""

    def __init__(self, ugv: Ugv, costmap: Costmap, planner: GlobalPlanner, config: Config, *,
                 event: Callable[[Level, str], None]):
        self.ugv = ugv
        self.costmap = costmap
        self.planner = planner
        self.config = config
        self.recovery = Recovery(params=config.planning)
        self._event = event  # (level, text) into the fleet's events
        self.handle = None
        self.follower: PurePursuit | None = None
        self._path_xy = np.zeros((0, 2))
        self.cmd = (0.0, 0.0)
        self.waiting_since = None
        self.no_plan_since = None

    @property
    def path_xy(self) -> np.ndarray:
        return self._path_xy

    @property
    def goal(self) -> np.ndarray | None:
        return None if self.handle is None else self.handle.goal

    def set_config(self, config: Config) -> None:
        self.config = config
        self.costmap.set_params(config.costmap)
        self.recovery.params = config.planning

    def update_costmap(self, merged: OccupancyGrid, scan: LaserScan | None, T_map_base: np.ndarray) -> None:
        self.costmap.update_static(merged)
        if scan is not None:
            self.costmap.update_scan(scan.ranges, scan.angles, T_map_base @ scan.T_base_scan)
        self.costmap.update()

    def plan(self, start_xy, goal_xy) -> Path:
        return self.planner.plan(self.costmap, start_xy, goal_xy)

    def navigate_to(self, goal_xy, path: Path, *, operator: bool = False) -> NavigationHandle:
        self._follow(path)
        self.handle = NavigationHandle(np.asarray(goal_xy, float), operator=operator, remaining=self._remaining)
        self.recovery.reset()
        return self.handle

    def _remaining(self) -> float:
        f = self.follower
        return math.nan if f is None else _length(f.path.xy[f.index:])

    def _follow(self, path: Path) -> None:
        self.follower, self._path_xy = PurePursuit(path, params=self.config.planning), path.xy

    def _end(self, status: Status, why: str = "") -> None:
        if self.handle is not None:
            self.handle.status, self.handle.reason = status, why
        self.handle, self.follower, self._path_xy = None, None, np.zeros((0, 2))

    def _send(self, v: float, w: float) -> None:
        self.cmd = (float(v), float(w))
        self.ugv.cmd_vel(v, w)

    def idle(self) -> None:
        self._send(0.0, 0.0)

    def cancel(self, why: str = "") -> None:
        """Goal cancelled, robot braked to rest (Ugv.stop), not a mere zero in the velocity stream."""
        self._end("canceled", why)
        self.cmd = (0.0, 0.0)
        self.ugv.stop()

    def cost_to_go(self, t: float, xy: np.ndarray) -> CostToGo | None:
        """From the robot's pose or, when that cell is lethal (a LiDAR return or a UAV mark under
        it), from the cheapest cell within ESCAPE_RADIUS_M; None while it cannot plan at all."""
        try:
            f = self.planner.cost_to_go(self.costmap, xy)
        except PlanningError as exc:
            f = None
            start = self._escape_cell(xy)
            if start is not None:
                try:
                    f = self.planner.cost_to_go(self.costmap, start)
                except PlanningError:
                    f = None
            if f is None:
                if self.no_plan_since is None:
                    self.no_plan_since = t
                    self._event("warning", f"cannot plan from its pose: {exc}")
                return None
        self.no_plan_since = None
        return f

    def _escape_cell(self, xy: np.ndarray) -> np.ndarray | None:
        cm = self.costmap
        grid = cm.grid
        rc = grid.world_to_cell(xy)[0]
        r = int(math.ceil(ESCAPE_RADIUS_M / grid.resolution))
        dr, dc = np.mgrid[-r:r + 1, -r:r + 1]
        cells = np.stack([rc[0] + dr.ravel(), rc[1] + dc.ravel()], axis=1)
        cells = cells[grid.contains(cells)]
        cost = cm.costs[cells[:, 0], cells[:, 1]].astype(float)
        dist = np.hypot(*(cells - rc).T)
        ok = (cost < self.config.planning.lethal_cost) & (dist * grid.resolution <= ESCAPE_RADIUS_M)
        if not ok.any():
            return None
        best = np.argmin(np.where(ok, dist, np.inf))
        return grid.cell_to_world(cells[best][None])[0]

    def control(self, t: float, T_map_base: np.ndarray, neighbours: list[Neighbour]) -> None:
        if self.follower is None:
            self.idle()
            return
        x, y, yaw = float(T_map_base[0, 3]), float(T_map_base[1, 3]), yaw_of(T_map_base)
        if self._yield_to_robots(T_map_base[:2, 3], t, neighbours):
            return
        if self.planner.path_blocked(self.follower.path, self.costmap, from_index=self.follower.index):
            self._replan(T_map_base[:2, 3])
            if self.follower is None:
                return
        rec = self.recovery.update(t, x, y, yaw)
        if rec is not None:
            if rec.done:  # recovery gave up on this goal
                self._abort("stuck")
                return
            self._send(rec.v, rec.w)
            return
        cmd = self.follower.command(x, y, yaw)
        if cmd.done:
            self._end("succeeded")
            self._send(0.0, 0.0)
            return
        self._send(cmd.v, cmd.w)

    def _yield_to_robots(self, xy: np.ndarray, t: float, near: list[Neighbour]) -> bool:
        """Keep clear of the other robots (their poses are shared by the executive; their LiDAR
        returns reach the costmap only at the merge rate). When one stands within
        ROBOT_CLEARANCE_M of the path ahead, a robot that another moving robot goes before waits
        up to YIELD_WAIT_S; otherwise it replans around the robots near it, and waits when there
        is no way around. True when it waits this tick."""
        if not near or self.follower is None:
            self.waiting_since = None
            return False
        ahead = self.follower.path.xy[self.follower.index:]
        ahead = ahead[np.cumsum(np.r_[0.0, np.hypot(*np.diff(ahead, axis=0).T)]) <= ROBOT_LOOKAHEAD_M]
        others = np.array([b.xy for b in near])
        if len(ahead) == 0 or np.hypot(ahead[:, None, 0] - others[None, :, 0],
                                       ahead[:, None, 1] - others[None, :, 1]).min() >= ROBOT_CLEARANCE_M:
            self.waiting_since = None
            return False
        if self.waiting_since is None:
            self.waiting_since = t
        elif t - self.waiting_since >= YIELD_GIVE_UP_S:
            self._abort(f"blocked by another robot for {t - self.waiting_since:.0f} s")
            self.waiting_since = None
            return True
        if any(b.first and b.moving for b in near) and t - self.waiting_since < YIELD_WAIT_S:
            return self._wait()
        costmap = copy.copy(self.costmap)
        costmap.costs = self.costmap.costs.copy()
        centres = self.costmap.grid.cell_centers()
        for b in near:
            bx, by = b.xy
            costmap.costs[np.hypot(centres[..., 0] - bx, centres[..., 1] - by) < ROBOT_CLEARANCE_M] = LETHAL_OBSTACLE
        try:
            path = self.planner.plan(costmap, xy, self.goal)
        except PlanningError:
            return self._wait()
        self._follow(path)
        self.waiting_since = None
        return False

    def _wait(self) -> bool:
        self.recovery.reset()  # waiting is not being stuck
        self._send(0.0, 0.0)
        return True

    def _replan(self, start: np.ndarray) -> None:
        try:
            try:
                path = self.planner.plan(self.costmap, start, self.goal)
            except StartOccupied:
                escape = self._escape_cell(start)
                if escape is None:
                    raise
                path = self.planner.plan(self.costmap, escape, self.goal)
        except PlanningError as exc:
            self._abort(str(exc))
            return
        self._follow(path)

    def _abort(self, why: str) -> None:
        """The goal cannot be reached: its handle says why; the robot holds still."""
        self._end("aborted", why)
        self._send(0.0, 0.0)


def _length(xy: np.ndarray) -> float:
    return float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0
