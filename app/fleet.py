"""The UGV fleet during exploration: each robot maps, plans and drives; one executive assigns.

Per robot (the thesis's Gmapping + move_base): a log-odds grid in its odom frame from its LiDAR,
with scan matching against that grid; a costmap in `map` (the merged map as its static layer,
its own LiDAR as the obstacle layer, the UAV obstacle cloud as a marking-only layer); a global
planner and a pure-pursuit controller with recovery. The executive (the thesis's K-means frontier
node and multirobot_map_merge with the UAV's initial poses) merges the maps, finds frontiers and
assigns them, blacklisting goals that fail. Simulated sensors come from app/sim/engine.py.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from app.config import Config
from app.sim.engine import Simulation
from app.sim.lidar import LaserScan
from app.sim.ugv import Odometry
from pipeline.costmap import LETHAL_OBSTACLE, Costmap
from pipeline.evaluation import score_map
from pipeline.exploration import assign_frontiers
from pipeline.frames import GridMap, yaw_of
from pipeline.merge import merge_maps, resample
from pipeline.occupancy import LogOddsGrid, OccupancyGrid, ScanMatcher
from pipeline.planning import GlobalPlanner, PlanningError, PurePursuit, Recovery

log = logging.getLogger(__name__)

MERGE_PERIOD_S = 1.0  # map merge, costmap refresh and coverage bookkeeping
CONTROL_PERIOD_S = 0.1  # controller rate (move_base's controller_frequency 10 Hz)
MAP_MARGIN_M = 0.5  # the merged map reaches this far beyond the surveyed arena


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

    @property
    def T_map_base(self) -> np.ndarray:
        return self.T_map_odom @ self.T_odom_base

    def pose(self) -> tuple[float, float, float]:
        T = self.T_map_base
        return float(T[0, 3]), float(T[1, 3]), yaw_of(T)


class Fleet:
    """Exploration of the arena by every UGV of `sim`, from initial poses `T_map_odom`."""

    def __init__(self, config: Config, sim: Simulation, T_map_odom: dict[str, np.ndarray], *,
                 uav_obstacles: np.ndarray | None, area: tuple[float, float]):
        self.config = config
        self.sim = sim
        res = config.costmap.resolution_m
        self.map_grid = GridMap.covering((-MAP_MARGIN_M, -MAP_MARGIN_M),
                                         (area[0] + MAP_MARGIN_M, area[1] + MAP_MARGIN_M), res)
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
        self.coverage_log: list[tuple[float, float]] = []  # (t, coverage)
        self._truth = sim.world.truth_grid(res)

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

    def step(self, t: float) -> None:
        if self.done or any(a.scan is None for a in self.agents.values()):
            return  # every robot needs its first scan before there is a map to explore
        if t >= self._next_merge:
            self._next_merge = t + MERGE_PERIOD_S
            self._merge_and_refresh(t)
        if self.merged is None:
            return
        idle = [a for a in self.agents.values() if a.follower is None]
        if t >= self._next_assign or idle:
            self._assign(t)
        if t >= self._next_control:
            self._next_control = t + CONTROL_PERIOD_S
            for a in self.agents.values():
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
        self.coverage_log.append((t - self.t0, self.score().coverage))

    def _assign(self, t: float) -> None:
        self._next_assign = t + self.config.exploration.reassign_period_s
        fields, agents = [], list(self.agents.values())
        for a in agents:
            try:
                fields.append(self.planner.cost_to_go(a.costmap, a.T_map_base[:2, 3]))
            except PlanningError as exc:
                self.events.append(("warning", f"{a.name}: cannot plan from its pose: {exc}"))
                fields.append(None)
        usable = [f for f in fields if f is not None]
        if not usable:
            return
        blacklist = np.array(self.blacklist).reshape(-1, 2)
        assignment = assign_frontiers(self.merged, usable, self.config.exploration, blacklist=blacklist)
        self.frontiers = np.vstack([f.xy for f in assignment.frontiers]) if assignment.frontiers else np.zeros((0, 2))
        if assignment.done and all(a.follower is None for a in agents):
            self.done = True
            for a in agents:
                self.sim.cmd_vel(a.name, 0.0, 0.0)
            self.events.append(("info", f"exploration done: no reachable frontier left at t={t:.1f} s"))
            return
        goals = iter(zip(assignment.goals, fields))
        for a, f in zip(agents, fields):
            if f is None:
                continue
            goal, field_ = next(goals)
            if goal is None:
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
            a.follower, a.goal, a.path_xy = None, None, np.zeros((0, 2))
            self.sim.cmd_vel(a.name, 0.0, 0.0)
            return
        self.sim.cmd_vel(a.name, cmd.v, cmd.w)

    def _replan(self, a: Agent) -> None:
        try:
            path = self.planner.plan(a.costmap, a.T_map_base[:2, 3], a.goal)
        except PlanningError as exc:
            self._give_up(a, str(exc))
            return
        a.follower, a.path_xy = PurePursuit(path, params=self.config.planning), path.xy

    def _give_up(self, a: Agent, why: str) -> None:
        if a.goal is not None:
            self.blacklist.append(a.goal)
            self.events.append(("info", f"{a.name}: goal {np.round(a.goal, 2).tolist()} blacklisted ({why})"))
        a.follower, a.goal, a.path_xy = None, None, np.zeros((0, 2))
        self.sim.cmd_vel(a.name, 0.0, 0.0)

    # --- scores -------------------------------------------------------------------------------

    def score(self):
        grid, occ, free = self._truth
        return score_map(grid, occ, free, self.map_grid, self.merged.data)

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
                "blacklisted_goals": len(self.blacklist)}

    def merged_with_origin(self) -> tuple[GridMap, np.ndarray] | None:
        return None if self.merged is None else (self.map_grid, self.merged.data)

