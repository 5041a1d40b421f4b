"""The UGV fleet during exploration: each robot maps, plans and drives; one executive assigns.

Per robot (the thesis's Gmapping + move_base): a log-odds grid in its odom frame from its LiDAR,
with scan matching against that grid; a costmap in `map` (the merged map as its static layer,
its own LiDAR as the obstacle layer, the UAV obstacle cloud as a marking-only layer); a global
planner and a pure-pursuit controller with recovery. The executive (the thesis's K-means frontier
node and multirobot_map_merge with the UAV's initial poses) merges the maps, finds frontiers and
assigns them, blacklisting goals that fail. The robots are the backend's UGVs
(app/interfaces.py): the fleet subscribes to their scans and odometry, sends cmd_vel
and hears what their own sensors report; it knows nothing else of them.

Robustness, so that the exploration always ends: a robot whose cell is lethal plans from the
nearest free cell; a path that the costmap blocks is replanned, and its goal blacklisted when no
path is left; robots keep clear of each other (shared poses: a robot yields to the ones before
it in the fleet's order, or replans around them); robots whose cliff sensor fired, whose wheels
stall (commands not followed by odometry), that gave up goal after goal or cannot plan at all
leave the assignment (`Agent.active`) and are stopped.
"""

from __future__ import annotations

import copy
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from app.interfaces import LaserScan, Odometry, Ugv
from app.config import Config
from pipeline.costmap import LETHAL_OBSTACLE, Costmap
from pipeline.exploration import assign_frontiers
from pipeline.frames import GridMap, yaw_of
from pipeline.merge import merge_maps
from pipeline.occupancy import LogOddsGrid, OccupancyGrid, ScanMatcher
from pipeline.planning import GlobalPlanner, Path, PlanningError, PurePursuit, Recovery, StartOccupied

log = logging.getLogger(__name__)

MERGE_PERIOD_S = 1.0  # map merge, costmap refresh and coverage bookkeeping
CONTROL_PERIOD_S = 0.1  # controller rate (move_base's controller_frequency 10 Hz)
MAP_MARGIN_M = 0.5  # the merged map reaches this far beyond the surveyed arena
ASSIGN_MIN_PERIOD_S = 0.5  # an idle robot asks for a goal at most this often
ESCAPE_RADIUS_M = 0.3  # a robot on a lethal cell plans from the nearest free cell this close
MAX_FAILED_GOALS = 3  # goals given up in a row without progress before a robot is taken out
PROGRESS_M = 0.2  # driving this far counts as progress (resets the failed-goal count)
NO_PLAN_TIMEOUT_S = 20.0  # a robot that cannot plan from its pose this long is taken out
ROBOT_NEAR_M = 1.0  # other robots closer than this are checked against the path ahead
ROBOT_LOOKAHEAD_M = 0.6  # the part of the path checked for other robots
ROBOT_CLEARANCE_M = 0.35  # centre distance kept from another robot (two radii + 0.14 m)
YIELD_WAIT_S = 4.0  # a robot with lower priority waits this long before replanning around
YIELD_GIVE_UP_S = 12.0  # a robot blocked by others this long gives its goal up
STALL_S = 10.0  # commands this long without the odometry moving: the wheels are stalled
STALL_CMD_V = 0.02  # [m/s] commands at least this fast (or STALL_CMD_W) count for a stall
STALL_CMD_W = 0.2  # [rad/s]
STALL_MOVED_M = 0.01  # odometry moving this far (or STALL_MOVED_RAD) ends a stall
STALL_MOVED_RAD = 0.05


@dataclass
class Agent:
    """One UGV's navigation stack."""

    name: str
    T_map_odom: np.ndarray  # initial pose estimated by the UAV
    grid: LogOddsGrid
    matcher: ScanMatcher
    costmap: Costmap
    recovery: Recovery
    T_odom_base: np.ndarray = field(default_factory=lambda: np.eye(4))  # scan-matched
    scan: LaserScan | None = None
    goal: np.ndarray | None = None
    follower: PurePursuit | None = None
    path_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    active: bool = True  # False once out of the assignment (fell in a hole, stuck for good)
    failed_goals: int = 0  # goals given up in a row since the last progress
    progress_xy: np.ndarray | None = None  # where the failed-goal count was last reset
    no_plan_since: float | None = None  # first failed cost_to_go of the current streak [s]
    operator_goal: bool = False  # the current goal came from send(), not from the assignment
    waiting_since: float | None = None  # waiting for another robot to pass [s]
    odom: Odometry | None = None  # the newest wheel odometry
    cmd: tuple[float, float] = (0.0, 0.0)  # the last velocity command (v [m/s], w [rad/s])
    stall_since: float | None = None  # commanded to move since then without the odometry moving [s]
    stall_pose: tuple[float, float, float] | None = None  # odometry pose when that began
    cliff: bool = False  # its cliff sensor fired (wheels over a drop)
    lost: bool = False  # the backend hears nothing from it any more
    out_reason: str = ""  # why it left the assignment
    contact_s: float | None = None  # its bumper's last press [s]

    @property
    def T_map_base(self) -> np.ndarray:
        return self.T_map_odom @ self.T_odom_base

    def pose(self) -> tuple[float, float, float]:
        T = self.T_map_base
        return float(T[0, 3]), float(T[1, 3]), yaw_of(T)

    def clear_goal(self) -> None:
        self.follower, self.goal, self.path_xy = None, None, np.zeros((0, 2))
        self.operator_goal = False


class Fleet:
    """Exploration of the arena by the UGVs `ugvs`, from initial poses `T_map_odom` (the UAV's
    estimates, one per robot to explore with).

    Robots leave the assignment (`Agent.active` False, an event says why, the robot is stopped)
    when their cliff sensor fired or their wheels stall for STALL_S, when they gave up
    MAX_FAILED_GOALS goals in a row without driving PROGRESS_M, or when they could not plan from
    their pose for NO_PLAN_TIMEOUT_S; exploration is done when no active robot can reach a frontier.
    """

    def __init__(self, config: Config, ugvs: dict[str, Ugv], T_map_odom: dict[str, np.ndarray], *,
                 uav_obstacles: np.ndarray | None, area: tuple[float, float], t0: float):
        self.config = config
        self.ugvs = {name: ugvs[name] for name in T_map_odom}
        self.area = (float(area[0]), float(area[1]))
        res = config.costmap.resolution_m
        self.map_grid = GridMap.covering((-MAP_MARGIN_M, -MAP_MARGIN_M),
                                         (area[0] + MAP_MARGIN_M, area[1] + MAP_MARGIN_M), res)
        centres = self.map_grid.cell_centers()
        # Frontiers are searched inside the surveyed arena only: a beam that slips past a wall
        # end must not send a robot outside.
        self._outside = ((centres[..., 0] < 0) | (centres[..., 0] > area[0])
                         | (centres[..., 1] < 0) | (centres[..., 1] > area[1]))
        self.planner = GlobalPlanner(params=config.planning)
        self.agents: dict[str, Agent] = {}
        self.uav_cells = 0  # cells the UAV obstacle layer marks in each costmap
        for name, T in T_map_odom.items():
            cm = Costmap(self.map_grid, params=config.costmap)
            if uav_obstacles is not None and len(uav_obstacles):
                cm.mark_uav_obstacles(uav_obstacles)
                self.uav_cells = int((cm.uav == LETHAL_OBSTACLE).sum())
            self.agents[name] = Agent(name, T, LogOddsGrid(params=config.mapping),
                                      ScanMatcher(params=config.mapping), cm,
                                      Recovery(params=config.planning))
        self.merged: OccupancyGrid | None = None
        self.map_version = 0
        self.blacklist: list[np.ndarray] = []
        self.frontiers = np.zeros((0, 2))
        self.done = False
        self.events: list[tuple[str, str]] = []  # (level, message) for the mission's log
        self.contacts: list[tuple[str, str, float]] = []  # (robot, bumper | cliff, t [s]) as its sensors said
        self.t0 = t0  # exploration start [s]
        self._next_merge = 0.0
        self._next_control = 0.0
        self._next_assign = 0.0
        self._last_assign = -math.inf
        self._inside_cells = max(int(np.count_nonzero(~self._outside)), 1)
        for ugv in self.ugvs.values():
            ugv.start()

    def set_config(self, config: Config) -> None:
        """Live parameter changes (already validated) for the costmaps, planner and assignment."""
        self.config = config
        self.planner.params = config.planning
        for a in self.agents.values():
            a.costmap.set_params(config.costmap)
            a.recovery.params = config.planning

    def send(self, name: str, goal_xy) -> Path:
        """An operator goal: robot `name` plans to `goal_xy` (2,) [m in `map`] on its costmap and
        drives there; the assignment leaves it alone until it arrives or gives up, and the
        exploration is not done while it drives. Raises PlanningError (NoPath, GoalOccupied,
        StartOccupied) when there is no safe path, KeyError for an unknown robot, and
        RuntimeError before the first map merge."""
        a = self.agents[name]
        if self.merged is None:
            raise RuntimeError("no map yet: the fleet needs its first scans before goals")
        path = self.planner.plan(a.costmap, a.T_map_base[:2, 3], np.asarray(goal_xy, float))
        a.goal, a.follower, a.path_xy = np.asarray(goal_xy, float), PurePursuit(path, params=self.config.planning), path.xy
        a.operator_goal, a.active = True, True
        a.recovery.reset()
        self.done = False
        return path

    # --- sensors ------------------------------------------------------------------------------

    def on_readings(self) -> None:
        """Take what every robot delivered since the last call: scans, odometry, sensor events."""
        for name, ugv in self.ugvs.items():
            a = self.agents[name]
            r = ugv.poll()
            odom = list(r.odometry)
            for scan in r.scans:
                # the odometry of the scan's instant: the newest not after it
                while odom and odom[0].stamp_s <= scan.stamp_s + 1e-9:
                    a.odom = odom.pop(0)
                if a.odom is not None:
                    self._on_scan(a, scan, a.odom)
            if odom:
                a.odom = odom[-1]
            for e in r.events:
                if e.kind == "cliff":
                    a.cliff = True
                elif e.kind == "bumper":
                    a.contact_s = e.stamp_s
                if e.kind in ("bumper", "cliff"):
                    self.contacts.append((name, e.kind, e.stamp_s))
                elif e.kind == "lost":
                    a.lost = True
                self.events.append(("warning", f"{name}: {e.kind}" + (f" ({e.detail})" if e.detail else "")
                                    + f" at t={e.stamp_s:.2f} s"))

    def _on_scan(self, a: Agent, scan: LaserScan, odom: Odometry) -> None:
        match = a.matcher.correct(scan.ranges, scan.angles, odom.T_odom_base, a.grid, T_base_laser=scan.T_base_scan)
        a.T_odom_base = match.T_odom_base
        a.grid.update(scan.ranges, scan.angles, a.T_odom_base, T_base_laser=scan.T_base_scan)
        a.scan = scan

    def _cmd(self, a: Agent, v: float, w: float) -> None:
        a.cmd = (float(v), float(w))
        self.ugvs[a.name].cmd_vel(v, w)

    def _stop(self, a: Agent) -> None:
        """Goal cancelled, robot braked to rest (Ugv.stop), not a mere zero in the velocity stream."""
        a.clear_goal()
        a.cmd = (0.0, 0.0)
        self.ugvs[a.name].stop()

    def halt(self) -> None:
        """Stop every robot and end the exploration (abort, time-out, failure)."""
        self.done = True
        for a in self.agents.values():
            self._stop(a)

    # --- the executive ------------------------------------------------------------------------

    @property
    def active(self) -> list[Agent]:
        return [a for a in self.agents.values() if a.active]

    def step(self, t: float) -> None:
        if self.done or any(a.scan is None for a in self.agents.values()):
            return  # every robot needs its first scan before there is a map to explore
        if t >= self._next_merge:
            self._next_merge = t + MERGE_PERIOD_S
            self._merge_and_refresh(t)
        if self.merged is None:
            return
        self._check_health(t)
        if not self.active:
            self._finish(t, "no robot left in service")
            return
        idle = any(a.follower is None for a in self.active)
        if t >= self._next_assign or (idle and t - self._last_assign >= ASSIGN_MIN_PERIOD_S):
            self._assign(t)
            if self.done:
                return
        if t >= self._next_control:
            self._next_control = t + CONTROL_PERIOD_S
            for a in self.active:
                self._control(a, t)

    def _merge_and_refresh(self, t: float) -> None:
        agents = list(self.agents.values())
        self.merged = merge_maps([a.grid.to_msg() for a in agents], [a.T_map_odom for a in agents], self.map_grid)
        self.map_version += 1
        for a in agents:
            a.costmap.update_static(self.merged)
            if a.scan is not None:
                a.costmap.update_scan(a.scan.ranges, a.scan.angles, a.T_map_base @ a.scan.T_base_scan)
            a.costmap.update()

    def _check_health(self, t: float) -> None:
        """Take robots out of the assignment that cannot take part any more."""
        for a in self.active:
            if a.cliff:
                self._retire(a, "its cliff sensor fired (wheels over a drop)")
                continue
            if a.lost:
                self._retire(a, "lost: nothing heard from it (no odometry)")
                continue
            if self._stalled(a, t):
                self._retire(a, f"wheels stalled: commands not followed by odometry for {STALL_S:.0f} s")
                continue
            xy = a.T_map_base[:2, 3]
            if a.progress_xy is None or np.hypot(*(xy - a.progress_xy)) >= PROGRESS_M:
                a.progress_xy, a.failed_goals = xy.copy(), 0
            if a.failed_goals >= MAX_FAILED_GOALS:
                self._retire(a, f"gave up {a.failed_goals} goals in a row without progress")
            elif a.no_plan_since is not None and t - a.no_plan_since >= NO_PLAN_TIMEOUT_S:
                self._retire(a, f"no plan from its pose for {t - a.no_plan_since:.0f} s")

    def _stalled(self, a: Agent, t: float) -> bool:
        """Commands to move, for STALL_S, that the wheel odometry does not follow."""
        if a.odom is None:
            return False
        moving = abs(a.cmd[0]) >= STALL_CMD_V or abs(a.cmd[1]) >= STALL_CMD_W
        x, y, yaw = a.odom.pose
        if not moving:
            a.stall_since = None
            return False
        if a.stall_since is None or a.stall_pose is None:
            a.stall_since, a.stall_pose = t, (x, y, yaw)
            return False
        x0, y0, yaw0 = a.stall_pose
        if math.hypot(x - x0, y - y0) >= STALL_MOVED_M or abs(math.remainder(yaw - yaw0, math.tau)) >= STALL_MOVED_RAD:
            a.stall_since, a.stall_pose = t, (x, y, yaw)
            return False
        return t - a.stall_since >= STALL_S

    def _retire(self, a: Agent, why: str) -> None:
        a.active = False
        a.out_reason = why
        self._stop(a)
        self.events.append(("warning", f"{a.name}: out of the exploration: {why}"))

    def _finish(self, t: float, why: str) -> None:
        self.done = True
        for a in self.agents.values():
            self._stop(a)
        self.events.append(("info", f"exploration done: {why} at t={t:.1f} s"))

    def _cost_to_go(self, a: Agent, t: float):
        """The robot's cost-to-go field, from its pose or, when that cell is lethal (a LiDAR
        return or a UAV mark under it), from the cheapest cell within ESCAPE_RADIUS_M."""
        xy = a.T_map_base[:2, 3]
        try:
            f = self.planner.cost_to_go(a.costmap, xy)
        except PlanningError as exc:
            f = None
            start = self._escape_cell(a.costmap, xy)
            if start is not None:
                try:
                    f = self.planner.cost_to_go(a.costmap, start)
                except PlanningError:
                    f = None
            if f is None:
                if a.no_plan_since is None:
                    a.no_plan_since = t
                    self.events.append(("warning", f"{a.name}: cannot plan from its pose: {exc}"))
                return None
        a.no_plan_since = None
        return f

    def _escape_cell(self, cm: Costmap, xy: np.ndarray) -> np.ndarray | None:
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

    def _frontier_map(self) -> OccupancyGrid:
        data = self.merged.data.copy()
        data[self._outside] = 100
        return OccupancyGrid(data, self.merged.grid)

    def _assign(self, t: float) -> None:
        self._next_assign = t + self.config.exploration.reassign_period_s
        self._last_assign = t
        agents = self.active
        fields = [self._cost_to_go(a, t) for a in agents]
        usable = [f for f in fields if f is not None]
        if not usable:
            return  # _check_health retires robots that stay without a plan
        blacklist = np.array(self.blacklist).reshape(-1, 2)
        assignment = assign_frontiers(self._frontier_map(), usable, self.config.exploration, blacklist=blacklist)
        self.frontiers = np.vstack([f.xy for f in assignment.frontiers]) if assignment.frontiers else np.zeros((0, 2))
        if assignment.done:
            if all(a.follower is None for a in agents):
                self._finish(t, "no reachable frontier left")
            return
        goals = iter(zip(assignment.goals, usable))
        for a, f in zip(agents, fields):
            if f is None:
                continue
            goal, field_ = next(goals)
            if goal is None or a.operator_goal:
                continue
            if a.goal is not None and a.follower is not None and np.hypot(*(goal - a.goal)) < 0.3:
                continue  # same target: keep the current path
            try:
                path = field_.path_to(goal, tolerance_m=self.config.planning.goal_tolerance_m)
            except PlanningError as exc:
                self.blacklist.append(np.asarray(goal, float))
                self.events.append(("info", f"{a.name}: goal {np.round(goal, 2).tolist()} blacklisted: {exc}"))
                continue
            a.goal, a.follower, a.path_xy = np.asarray(goal, float), PurePursuit(path, params=self.config.planning), path.xy
            a.recovery.reset()

    def _control(self, a: Agent, t: float) -> None:
        if a.follower is None:
            self._cmd(a, 0.0, 0.0)
            return
        x, y, yaw = a.pose()
        if self._yield_to_robots(a, t):
            return
        if self.planner.path_blocked(a.follower.path, a.costmap, from_index=a.follower.index):
            self._replan(a)
            if a.follower is None:
                return
        rec = a.recovery.update(t, x, y, yaw)
        if rec is not None:
            if rec.done:  # recovery gave up on this goal
                self._give_up(a, "stuck")
                return
            self._cmd(a, rec.v, rec.w)
            return
        cmd = a.follower.command(x, y, yaw)
        if cmd.done:
            a.clear_goal()
            self._cmd(a, 0.0, 0.0)
            return
        self._cmd(a, cmd.v, cmd.w)

    def _yield_to_robots(self, a: Agent, t: float) -> bool:
        """Keep clear of the other robots (their poses are shared in the fleet; their LiDAR
        returns reach the costmap only at the merge rate). When one stands within
        ROBOT_CLEARANCE_M of the path ahead, a robot that another moving robot has priority over
        (first in the fleet's order) waits up to YIELD_WAIT_S; otherwise it replans around the
        robots near it, and waits when there is no way around. True when it waits this tick."""
        xy = a.T_map_base[:2, 3]
        names = list(self.agents)
        near = [b for b in self.agents.values()
                if b is not a and np.hypot(*(b.T_map_base[:2, 3] - xy)) < ROBOT_NEAR_M]
        if not near:
            a.waiting_since = None
            return False
        ahead = a.follower.path.xy[a.follower.index:]
        ahead = ahead[np.cumsum(np.r_[0.0, np.hypot(*np.diff(ahead, axis=0).T)]) <= ROBOT_LOOKAHEAD_M]
        others = np.array([b.T_map_base[:2, 3] for b in near])
        if len(ahead) == 0 or np.hypot(ahead[:, None, 0] - others[None, :, 0],
                                       ahead[:, None, 1] - others[None, :, 1]).min() >= ROBOT_CLEARANCE_M:
            a.waiting_since = None
            return False
        if a.waiting_since is None:
            a.waiting_since = t
        elif t - a.waiting_since >= YIELD_GIVE_UP_S:
            self._give_up(a, f"blocked by another robot for {t - a.waiting_since:.0f} s")
            a.waiting_since = None
            return True
        moving = [b for b in near if b.active and b.follower is not None and b.waiting_since is None]
        if any(names.index(b.name) < names.index(a.name) for b in moving) and t - a.waiting_since < YIELD_WAIT_S:
            return self._wait(a)
        costmap = copy.copy(a.costmap)
        costmap.costs = a.costmap.costs.copy()
        centres = self.map_grid.cell_centers()
        for b in near:
            bx, by = b.T_map_base[:2, 3]
            costmap.costs[np.hypot(centres[..., 0] - bx, centres[..., 1] - by) < ROBOT_CLEARANCE_M] = LETHAL_OBSTACLE
        try:
            path = self.planner.plan(costmap, xy, a.goal)
        except PlanningError:
            return self._wait(a)
        a.follower, a.path_xy = PurePursuit(path, params=self.config.planning), path.xy
        a.waiting_since = None
        return False

    def _wait(self, a: Agent) -> bool:
        a.recovery.reset()  # waiting is not being stuck
        self._cmd(a, 0.0, 0.0)
        return True

    def _replan(self, a: Agent) -> None:
        start = a.T_map_base[:2, 3]
        try:
            try:
                path = self.planner.plan(a.costmap, start, a.goal)
            except StartOccupied:
                escape = self._escape_cell(a.costmap, start)
                if escape is None:
                    raise
                path = self.planner.plan(a.costmap, escape, a.goal)
        except PlanningError as exc:
            self._give_up(a, str(exc))
            return
        a.follower, a.path_xy = PurePursuit(path, params=self.config.planning), path.xy

    def _give_up(self, a: Agent, why: str) -> None:
        if a.goal is not None:
            self.blacklist.append(a.goal)
            self.events.append(("info", f"{a.name}: goal {np.round(a.goal, 2).tolist()} blacklisted ({why})"))
        a.failed_goals += 1
        a.clear_goal()
        self._cmd(a, 0.0, 0.0)

    # --- what it reports -------------------------------------------------------------------

    def known_fraction(self) -> float:
        """Share of the surveyed area's cells the merged map knows (free or occupied): progress."""
        if self.merged is None:
            return 0.0
        return float(np.count_nonzero((self.merged.data >= 0) & ~self._outside) / self._inside_cells)

    def summary(self) -> dict:
        """The fleet's own part of the report's `exploration` (no ground truth)."""
        return {"uav_obstacle_cells": self.uav_cells, "done": self.done,
                "out_of_service": [a.name for a in self.agents.values() if not a.active],
                "blacklisted_goals": len(self.blacklist)}

    def merged_with_origin(self) -> tuple[GridMap, np.ndarray] | None:
        return None if self.merged is None else (self.map_grid, self.merged.data)
