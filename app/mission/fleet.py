"""The UGV fleet during exploration: each robot maps, plans and drives; one executive assigns.

Per robot (the thesis's Gmapping + move_base): a log-odds grid in its odom frame from its LiDAR,
with scan matching against that grid; a costmap in `map` (the merged map as its static layer,
its own LiDAR as the obstacle layer, the UAV obstacle cloud as a marking-only layer); a global
planner and a pure-pursuit controller with recovery. The executive (the thesis's K-means frontier
node and multirobot_map_merge with the UAV's initial poses) merges the maps, finds frontiers and
assigns them, blacklisting goals that fail. Simulated sensors come from app/sim/engine.py.

Robustness, so that the exploration always ends: a robot whose cell is lethal plans from the
nearest free cell; a path that the costmap blocks is replanned, and its goal blacklisted when no
path is left; robots keep clear of each other (shared poses: a robot yields to the ones before
it in the fleet's order, or replans around them); robots that fell into a hole, are stuck, gave
up goal after goal or cannot plan at all leave the assignment (`Agent.active`).

`explore_from_truth` runs the exploration alone from the true initial poses (tests, benchmarks).
"""

from __future__ import annotations

import copy
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from app.config import Config
from app.sim.engine import Simulation
from app.sim.lidar import LaserScan
from app.sim.scenario import Scenario
from app.sim.ugv import Odometry
from pipeline.costmap import LETHAL_OBSTACLE, Costmap
from pipeline.evaluation import score_map
from pipeline.exploration import assign_frontiers
from pipeline.frames import GridMap, pose2d, yaw_of
from pipeline.merge import merge_maps, resample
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
    """Exploration of the arena by every UGV of `sim`, from initial poses `T_map_odom`.

    Robots leave the assignment (`Agent.active` False, an event says why) when they fell into a
    hole or are stuck (the vehicle reports it), when they gave up MAX_FAILED_GOALS goals in a row
    without driving PROGRESS_M, or when they could not plan from their pose for
    NO_PLAN_TIMEOUT_S; exploration is done when no active robot can reach a frontier.
    """

    def __init__(self, config: Config, sim: Simulation, T_map_odom: dict[str, np.ndarray], *,
                 uav_obstacles: np.ndarray | None, area: tuple[float, float]):
        self.config = config
        self.sim = sim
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
        self.t0 = sim.t_s  # exploration start: t90 and time_s count from here
        self._next_merge = 0.0
        self._next_control = 0.0
        self._next_assign = 0.0
        self._last_assign = -math.inf
        self.coverage_log: list[tuple[float, float]] = []  # (t, coverage)
        self._truth = sim.world.truth_grid(res)
        self._truth_free = self._truth_on_map_grid()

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

    def on_sensors(self, scans: dict[str, LaserScan], odometry: dict[str, Odometry]) -> None:
        for name, scan in scans.items():
            a = self.agents[name]
            odom = odometry.get(name) or self.sim.ugvs[name].odometry(scan.stamp_s)
            match = a.matcher.correct(scan.ranges, scan.angles, odom.T_odom_base, a.grid,
                                      T_base_laser=scan.T_base_scan)
            a.T_odom_base = match.T_odom_base
            a.grid.update(scan.ranges, scan.angles, a.T_odom_base, T_base_laser=scan.T_base_scan)
            a.scan = scan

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
        self.coverage_log.append((t - self.t0, self.coverage()))

    def _check_health(self, t: float) -> None:
        """Take robots out of the assignment that cannot take part any more."""
        for a in self.active:
            if self.sim.ugvs[a.name].stuck:
                self._retire(a, "stuck (wheels over a hole or blocked for good)")
                continue
            xy = a.T_map_base[:2, 3]
            if a.progress_xy is None or np.hypot(*(xy - a.progress_xy)) >= PROGRESS_M:
                a.progress_xy, a.failed_goals = xy.copy(), 0
            if a.failed_goals >= MAX_FAILED_GOALS:
                self._retire(a, f"gave up {a.failed_goals} goals in a row without progress")
            elif a.no_plan_since is not None and t - a.no_plan_since >= NO_PLAN_TIMEOUT_S:
                self._retire(a, f"no plan from its pose for {t - a.no_plan_since:.0f} s")

    def _retire(self, a: Agent, why: str) -> None:
        a.active = False
        a.clear_goal()
        self.sim.cmd_vel(a.name, 0.0, 0.0)
        self.events.append(("warning", f"{a.name}: out of the exploration: {why}"))

    def _finish(self, t: float, why: str) -> None:
        self.done = True
        for a in self.agents.values():
            self.sim.cmd_vel(a.name, 0.0, 0.0)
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
            self.sim.cmd_vel(a.name, 0.0, 0.0)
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
            self.sim.cmd_vel(a.name, rec.v, rec.w)
            return
        cmd = a.follower.command(x, y, yaw)
        if cmd.done:
            a.clear_goal()
            self.sim.cmd_vel(a.name, 0.0, 0.0)
            return
        self.sim.cmd_vel(a.name, cmd.v, cmd.w)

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
        self.sim.cmd_vel(a.name, 0.0, 0.0)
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
        self.sim.cmd_vel(a.name, 0.0, 0.0)

    # --- scores -------------------------------------------------------------------------------

    def score(self):
        grid, occ, free = self._truth
        return score_map(grid, occ, free, self.map_grid, self.merged.data)

    def _truth_on_map_grid(self) -> np.ndarray:
        """The true reachable free cells resampled onto the merged map's grid (as score_map does)."""
        grid, _, free = self._truth
        rc = grid.world_to_cell(self.map_grid.cell_centers().reshape(-1, 2))
        inside = grid.contains(rc)
        out = np.zeros(len(rc), bool)
        out[inside] = free[rc[inside, 0], rc[inside, 1]]
        return out.reshape(self.map_grid.shape)

    def coverage(self) -> float:
        """score().coverage without the wall-distance part (cheap enough for every merge)."""
        m = self.merged.data
        return float(np.count_nonzero((m >= 0) & (m < 50) & self._truth_free) / max(np.count_nonzero(self._truth_free), 1))

    def report(self, t_end: float) -> dict:
        grid, occ, free = self._truth
        s = self.score()
        t90 = next((t for t, c in self.coverage_log if c >= 0.9), None)
        per_robot = 0.0
        for a in self.agents.values():
            own = resample(a.grid.to_msg(), a.T_map_odom, self.map_grid)
            per_robot += score_map(grid, occ, free, self.map_grid, own).coverage
        truth = self.sim.truth()
        return {"coverage": round(s.coverage, 4), "map_iou": round(s.map_iou, 4),
                "t90_s": None if t90 is None else round(t90, 2), "time_s": round(t_end, 2),
                "path_length_m": round(sum(v["path_length_m"] for v in truth.values()), 3),
                "overlap": round(per_robot - 1.0, 4) if len(self.agents) > 1 else 0.0,
                "collisions": int(sum(v["collisions"] for v in truth.values())),
                "hole_falls": int(sum(v["hole_falls"] for v in truth.values())),
                "map_wall_error_m": None if math.isnan(s.map_wall_error_m) else round(s.map_wall_error_m, 4),
                "uav_obstacle_cells": self.uav_cells, "done": self.done,
                "out_of_service": [a.name for a in self.agents.values() if not a.active],
                "blacklisted_goals": len(self.blacklist)}

    def merged_with_origin(self) -> tuple[GridMap, np.ndarray] | None:
        return None if self.merged is None else (self.map_grid, self.merged.data)



def explore_from_truth(config: Config, scenario: Scenario, *, seed: int | None = None, uav_obstacles: np.ndarray | None,
                       max_time_s: float | None = None, on_step=None) -> tuple[dict, Fleet]:
    """Exploration alone, without the survey: the fleet starts from the TRUE initial poses.

    For tests and benchmarks that measure exploration itself (a survey costs minutes of wall
    time). uav_obstacles: (N, 3) cloud in `map` (e.g. app.sim.arenas.truth_obstacle_cloud) or
    None; on_step(sim, fleet) is called after every tick. Returns (Fleet.report, fleet).
    """
    sim = Simulation(config, scenario, seed=seed)
    for camera in ("color", "depth"):
        sim.enable(camera, False)
    T = {u.name: pose2d(u.pose[0], u.pose[1], math.radians(u.pose[2])) for u in scenario.ugvs}
    fleet = Fleet(config, sim, T, uav_obstacles=uav_obstacles, area=scenario.arena.size)
    T_map_uav = pose2d(*scenario.uav.start, 0.0)  # parked: the cameras are off
    limit = config.mission.exploration_timeout_s if max_time_s is None else max_time_s
    while not fleet.done and sim.t_s - fleet.t0 < limit:
        out = sim.step(T_map_uav, color=False, depth=False)
        fleet.on_sensors(out.scans, out.odometry)
        fleet.step(out.t_s)
        if on_step is not None:
            on_step(sim, fleet)
    return fleet.report(sim.t_s - fleet.t0), fleet
