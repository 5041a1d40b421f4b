"""The UGV fleet during exploration: each robot maps and navigates; one executive assigns.

Per robot, its map (the thesis's Gmapping): a log-odds grid in its odom frame from its LiDAR, with
scan matching against that grid; and its navigator (app/mission/navigation.py, the thesis's
move_base behind nav2's NavigateToPose shape: costmap, planner, controller, recovery). The
executive (the thesis's K-means frontier node and multirobot_map_merge with the UAV's initial
poses) merges the maps, finds frontiers and gives each robot's navigator its goal, blacklisting
goals that fail. The robots are the backend's UGVs (app/interfaces.py): the fleet subscribes to
their scans and odometry and hears what their own sensors report; it knows nothing else of them.

Robustness, so that the exploration always ends: a goal the navigator aborts is blacklisted; the
executive shares the robots' poses so that they keep clear of each other (a robot yields to the
ones before it in the fleet's order); robots whose cliff sensor fired, whose wheels stall
(commands not followed by odometry), that gave up goal after goal or cannot plan at all leave the
assignment (`Agent.active`) and are stopped.

Commands not followed by the odometry for STALL_S mean one of two things, told apart by what the
robot did before: one whose odometry has moved since the exploration began followed commands and
now cannot (its wheels stall: a wall, an obstacle its LiDAR misses); one whose odometry never
moved under them is not following commands at all (its driver takes them and does nothing, or
another node owns its wheels), a robot that will not stop either: a critical alarm, and the
report's safe traversal fails. Both from the commands sent and the odometry heard, no truth.

Beside each robot's scan-matched pose runs its fused pose (app/mission/fused_pose.py: an EKF, its
keyframes, re-anchoring on the UAV's sightings).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from app.interfaces import LaserScan, Odometry, Ugv
from app.config import Config
from app.mission.events import Level
from app.mission.fused_pose import Localization
from app.mission.views import FleetFigures, RobotMap
from app.mission.navigation import CostmapNavigator, NavigationHandle, Neighbour, UgvNavigator
from pipeline.costmap import LETHAL_OBSTACLE, Costmap
from pipeline.exploration import assign_frontiers
from pipeline.frames import GridMap, interpolate_pose, yaw_of
from pipeline.merge import merge_maps
from pipeline.occupancy import LogOddsGrid, OccupancyGrid, ScanMatcher
from pipeline.planning import GlobalPlanner, Path, PlanningError
from pipeline.pose_fusion import STAMP_EPS_S, FixOutcome, PoseBelief, PoseFix

log = logging.getLogger(__name__)

MERGE_PERIOD_S = 1.0  # map merge, costmap refresh and coverage bookkeeping
CONTROL_PERIOD_S = 0.1  # controller rate (move_base's controller_frequency 10 Hz)
MAP_MARGIN_M = 0.5  # the merged map reaches this far beyond the surveyed arena
ASSIGN_MIN_PERIOD_S = 0.5  # an idle robot asks for a goal at most this often
MAX_FAILED_GOALS = 3  # goals given up in a row without progress before a robot is taken out
PROGRESS_M = 0.2  # driving this far counts as progress (resets the failed-goal count)
NO_PLAN_TIMEOUT_S = 20.0  # a robot that cannot plan from its pose this long is taken out
ROBOT_NEAR_M = 1.0  # other robots closer than this are shared with a navigator as neighbours
STALL_S = 10.0  # commands this long without the odometry moving: the wheels are stalled
STALL_CMD_V = 0.02  # [m/s] commands at least this fast (or STALL_CMD_W) count for a stall
STALL_CMD_W = 0.2  # [rad/s]
STALL_MOVED_M = 0.01  # odometry moving this far (or STALL_MOVED_RAD) ends a stall
STALL_MOVED_RAD = 0.05
SCAN_HOLD_S = 0.5  # [s] of scan stamps a scan waits at most for the odometry after it
ODOM_KEPT = 64  # odometry readings kept for placing scans (2 s at TurtleBot3's 30 Hz)


@dataclass
class Agent:
    """One UGV in the fleet: its map and pose, its navigator, and its health."""

    name: str
    T_map_odom: np.ndarray  # initial pose estimated by the UAV
    grid: LogOddsGrid
    matcher: ScanMatcher
    nav: UgvNavigator
    fusion: Localization  # its fused pose beside the scan-matched one
    T_odom_base: np.ndarray = field(default_factory=lambda: np.eye(4))  # scan-matched
    scan: LaserScan | None = None
    active: bool = True  # False once out of the assignment (fell in a hole, stuck for good)
    failed_goals: int = 0  # goals given up in a row since the last progress
    progress_xy: np.ndarray | None = None  # where the failed-goal count was last reset
    odom: Odometry | None = None  # the newest wheel odometry
    odom_history: list[Odometry] = field(default_factory=list)  # the readings scans are placed between
    held_scans: list[LaserScan] = field(default_factory=list)  # scans waiting for the odometry after them
    stall_since: float | None = None  # commanded to move since then without the odometry moving [s]
    stall_pose: tuple[float, float, float] | None = None  # odometry pose when that began
    stall_sent: tuple[float, float] = (0.0, 0.0)  # the largest |v| [m/s], |w| [rad/s] commanded since then
    odom_first: tuple[float, float, float] | None = None  # its first odometry pose of the exploration
    followed: bool = False  # its odometry has moved since then: it has followed commands
    not_following: bool = False  # out of the exploration for commands its odometry never followed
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


def _moved(a: tuple[float, float, float], b: tuple[float, float, float]) -> bool:
    """Odometry poses (x, y, yaw) at least STALL_MOVED_M or STALL_MOVED_RAD apart."""
    return math.hypot(b[0] - a[0], b[1] - a[1]) >= STALL_MOVED_M \
        or abs(math.remainder(b[2] - a[2], math.tau)) >= STALL_MOVED_RAD


@contextmanager
def one_open3d_thread() -> Iterator[None]:
    """Open3D limited to one thread for the block: its TBB reductions (ICP's sums) differ with how
    the threads interleave, which a featureless corridor's ill-conditioned match amplified into
    another mission run to run; on one thread a match repeats bit for bit, and a scan's ICP also
    costs less CPU there (2.1 against 3.3 ms on 2 cores, for 2.1 against 1.7 ms wall)."""
    before = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(before)


def _odom_at(history: list[Odometry], t: float) -> tuple[int, np.ndarray | None]:
    """The odometry at `t` as tf2 looks it up: (i, T) with i the index of the first reading after
    `t` and T the pose of the reading at `t` or interpolated between the readings either side;
    T is None before the first reading (i = 0) and after the last (i = len(history))."""
    i = next((k for k, o in enumerate(history) if o.stamp_s > t + STAMP_EPS_S), len(history))
    if i == 0:
        return 0, None
    before = history[i - 1]
    if abs(before.stamp_s - t) <= STAMP_EPS_S:
        return i, before.T_odom_base
    if i == len(history):
        return i, None
    after = history[i]
    return i, interpolate_pose(before.stamp_s, before.T_odom_base, after.stamp_s, after.T_odom_base, t)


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
            nav = CostmapNavigator(self.ugvs[name], cm, self.planner, config, event=self._robot_event(name))
            self.agents[name] = Agent(name, T, LogOddsGrid(params=config.mapping), ScanMatcher(params=config.mapping),
                                      nav, Localization.starting(T, t0, config.fusion))
        self.merged: OccupancyGrid | None = None
        self.map_version = 0
        self.blacklist: list[np.ndarray] = []
        self.frontiers = np.zeros((0, 2))
        self.done = False
        self.events: list[tuple[Level, str]] = []  # (level, message) for the mission's log
        self.contacts: list[tuple[str, str, float]] = []  # (robot, bumper | cliff, t [s]) as its sensors said
        self.t0 = t0  # exploration start [s]
        self._next_merge = 0.0
        self._next_control = 0.0
        self._next_assign = 0.0
        self._last_assign = -math.inf
        self._inside_cells = max(int(np.count_nonzero(~self._outside)), 1)
        for ugv in self.ugvs.values():
            ugv.start()

    def _robot_event(self, name: str) -> Callable[[Level, str], None]:
        return lambda level, text: self.events.append((level, f"{name}: {text}"))

    def set_config(self, config: Config) -> None:
        """Live parameter changes (already validated) for the costmaps, planner and assignment."""
        self.config = config
        self.planner.params = config.planning
        for a in self.agents.values():
            a.nav.set_config(config)
            a.fusion.set_params(config.fusion)

    def send(self, name: str, goal_xy) -> Path:
        """An operator goal: robot `name` plans to `goal_xy` (2,) [m in `map`] on its costmap and
        drives there; the assignment leaves it alone until it arrives or gives up, and the
        exploration is not done while it drives. Raises PlanningError (NoPath, GoalOccupied,
        StartOccupied) when there is no safe path, KeyError for an unknown robot, and
        RuntimeError before the first map merge."""
        a = self.agents[name]
        if self.merged is None:
            raise RuntimeError("no map yet: the fleet needs its first scans before goals")
        path = a.nav.plan(a.T_map_base[:2, 3], np.asarray(goal_xy, float))
        a.nav.navigate_to(goal_xy, path, operator=True)
        a.active = True
        self.done = False
        return path

    # --- sensors ------------------------------------------------------------------------------

    def on_readings(self) -> None:
        """Take what every robot delivered since the last call: scans, odometry, sensor events."""
        for name, ugv in self.ugvs.items():
            a = self.agents[name]
            r = ugv.poll()
            a.odom_history += r.odometry
            a.held_scans += r.scans
            if r.odometry:
                a.odom = r.odometry[-1]
            self._place_scans(a)
            for e in r.events:
                if e.kind == "cliff":
                    a.cliff = True
                elif e.kind == "bumper":
                    a.contact_s = e.stamp_s
                if e.kind in ("bumper", "cliff"):
                    self.contacts.append((name, e.kind, e.stamp_s))
                elif e.kind == "lost":
                    a.lost = True
                self.events.append(("warning", f"{name}: {e.kind}" + (f" ({e.detail})" if e.detail else "")))

    def _place_scans(self, a: Agent) -> None:
        """Each scan at its own stamp, as tf2's time travel places it: on the odometry interpolated
        between the readings either side of the stamp. A scan newer than every odometry reading is
        held until the next one comes (odometry runs late across processes), or, once a scan
        SCAN_HOLD_S newer than it arrived, placed on the newest reading before it; a scan older than
        every reading kept has none to place it on and is dropped."""
        history = a.odom_history
        while a.held_scans:
            scan = a.held_scans[0]
            t = scan.stamp_s
            i, T = _odom_at(history, t)
            if i == 0:
                a.held_scans.pop(0)
                continue
            if T is None:
                if a.held_scans[-1].stamp_s - t < SCAN_HOLD_S - STAMP_EPS_S:
                    break  # the reading after it is still on its way
                T = history[i - 1].T_odom_base
            a.held_scans.pop(0)
            del history[:i - 1]  # the reading before this scan stays: the next one may fall in its gap
            self._on_scan(a, scan, T)
        del history[:-ODOM_KEPT]

    def _on_scan(self, a: Agent, scan: LaserScan, T_odom_base: np.ndarray) -> None:
        with one_open3d_thread():
            match = a.matcher.correct(scan.ranges, scan.angles, T_odom_base, a.grid, T_base_laser=scan.T_base_scan)
        a.T_odom_base = match.T_odom_base
        a.grid.update(scan.ranges, scan.angles, a.T_odom_base, T_base_laser=scan.T_base_scan)
        a.scan = scan
        a.fusion.track(scan, a.T_odom_base, T_odom_base, degenerate_axis=match.degenerate_axis,
                       degenerate_var_per_m=self.config.mapping.icp_degenerate_var_per_m)

    # --- absolute fixes (the UAV's sightings) ---------------------------------------------------

    def on_sighting(self, name: str, fix: PoseFix) -> FixOutcome:
        """Fuse an absolute pose of robot `name` (a UAV sighting, stamped at capture on the
        backend's clock, the scans' stamps) into its fused pose (`Localization.fuse`); a
        significant correction re-anchors the robot: its map rebuilt from its bent keyframes, its
        scan matcher continuing from the corrected pose. Called from the thread that steps the
        fleet, like every Fleet method. Raises KeyError for an unknown robot."""
        a = self.agents[name]
        outcome, moved = a.fusion.fuse(fix, a.T_map_odom, a.T_odom_base, lambda t, default: self._raw_at(a, t, default),
                                       self.config.mapping)
        if moved is not None:
            a.grid, a.T_odom_base, a.matcher.T_fix = moved.grid, moved.T_odom_base, moved.T_fix
            self.events.append(("info", f"{name}: re-anchored on a fix stamped {fix.stamp_s:.2f} s: "
                                        f"{outcome.correction_m:.3f} m, {outcome.correction_deg:.1f} deg"))
        return outcome

    @staticmethod
    def _raw_at(a: Agent, t: float, default: np.ndarray) -> np.ndarray:
        """The raw odometry pose at `t` between the readings kept (past them, the newest: no
        extrapolation), or `default` without any."""
        h = a.odom_history
        if not h:
            return default
        i, T = _odom_at(h, t)
        return T if T is not None else h[0 if i == 0 else -1].T_odom_base

    def beliefs(self) -> dict[str, PoseBelief]:
        """Every robot's fused pose in `map` and its covariance now, the variance its scan matching
        could not hold down along a featureless corridor included."""
        return {name: a.fusion.ekf.belief() for name, a in self.agents.items()}

    def halt(self) -> None:
        """Stop every robot and end the exploration (abort, time-out, failure)."""
        self.done = True
        for a in self.agents.values():
            a.nav.cancel("halted")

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
        merged = self.merged
        if merged is None:
            return
        self._check_health(t)
        if not self.active:
            self._finish(t, "no robot left in service")
            return
        idle = any(a.nav.handle is None for a in self.active)
        if t >= self._next_assign or (idle and t - self._last_assign >= ASSIGN_MIN_PERIOD_S):
            self._assign(t, merged)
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
            a.nav.update_costmap(self.merged, a.scan, a.T_map_base)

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
                assert a.odom is not None and a.stall_pose is not None  # a stall is judged on the odometry
                (x, y, yaw), (x0, y0, yaw0) = a.odom.pose, a.stall_pose
                seen = (f"sent up to {a.stall_sent[0]:.2f} m/s, {a.stall_sent[1]:.2f} rad/s for {STALL_S:.0f} s; "
                        f"odometry moved {math.hypot(x - x0, y - y0):.3f} m, "
                        f"{math.degrees(abs(math.remainder(yaw - yaw0, math.tau))):.1f} deg, "
                        f"twist {a.odom.v:.2f} m/s, {a.odom.w:.2f} rad/s")
                if a.followed:
                    self._retire(a, f"wheels stalled: commands not followed by odometry ({seen})")
                else:
                    a.not_following = True
                    self._retire(a, f"not following commands: its odometry never moved under them ({seen})")
                continue
            xy = a.T_map_base[:2, 3]
            if a.progress_xy is None or np.hypot(*(xy - a.progress_xy)) >= PROGRESS_M:
                a.progress_xy, a.failed_goals = xy.copy(), 0
            if a.failed_goals >= MAX_FAILED_GOALS:
                self._retire(a, f"gave up {a.failed_goals} goals in a row without progress")
            elif a.nav.no_plan_since is not None and t - a.nav.no_plan_since >= NO_PLAN_TIMEOUT_S:
                self._retire(a, f"no plan from its pose for {t - a.nav.no_plan_since:.0f} s")

    def _stalled(self, a: Agent, t: float) -> bool:
        """Commands to move, for STALL_S, that the wheel odometry does not follow."""
        if a.odom is None:
            return False
        cmd = a.nav.cmd
        moving = abs(cmd[0]) >= STALL_CMD_V or abs(cmd[1]) >= STALL_CMD_W
        x, y, yaw = a.odom.pose
        if a.odom_first is None:
            a.odom_first = (x, y, yaw)
        elif not a.followed:
            a.followed = _moved(a.odom_first, (x, y, yaw))
        if not moving:
            a.stall_since = None
            return False
        if a.stall_since is None or a.stall_pose is None or _moved(a.stall_pose, (x, y, yaw)):
            a.stall_since, a.stall_pose, a.stall_sent = t, (x, y, yaw), (0.0, 0.0)
        a.stall_sent = (max(a.stall_sent[0], abs(cmd[0])), max(a.stall_sent[1], abs(cmd[1])))
        return t - a.stall_since >= STALL_S

    def _retire(self, a: Agent, why: str) -> None:
        a.active = False
        a.out_reason = why
        a.nav.cancel(why)
        self.events.append(("warning", f"{a.name}: out of the exploration: {why}"))

    def _finish(self, t: float, why: str) -> None:
        self.done = True
        for a in self.agents.values():
            a.nav.cancel("exploration done")
        self.events.append(("info", f"exploration done: {why}"))

    def _frontier_map(self, merged: OccupancyGrid) -> OccupancyGrid:
        data = merged.data.copy()
        data[self._outside] = 100
        return OccupancyGrid(data, merged.grid)

    def _assign(self, t: float, merged: OccupancyGrid) -> None:
        self._next_assign = t + self.config.exploration.reassign_period_s
        self._last_assign = t
        agents = self.active
        fields = [a.nav.cost_to_go(t, a.T_map_base[:2, 3]) for a in agents]
        usable = [f for f in fields if f is not None]
        if not usable:
            return  # _check_health retires robots that stay without a plan
        blacklist = np.array(self.blacklist).reshape(-1, 2)
        assignment = assign_frontiers(self._frontier_map(merged), usable, self.config.exploration, blacklist=blacklist)
        self.frontiers = np.vstack([f.xy for f in assignment.frontiers]) if assignment.frontiers else np.zeros((0, 2))
        if assignment.done:
            if all(a.nav.handle is None for a in agents):
                self._finish(t, "no reachable frontier left")
            return
        goals = iter(zip(assignment.goals, usable))
        for a, f in zip(agents, fields):
            if f is None:
                continue
            goal, field_ = next(goals)
            driving = a.nav.handle
            if goal is None or (driving is not None and driving.operator):
                continue
            if driving is not None and np.hypot(*(goal - driving.goal)) < 0.3:
                continue  # same target: keep the current path
            try:
                path = field_.path_to(goal, tolerance_m=self.config.planning.goal_tolerance_m)
            except PlanningError as exc:
                self.blacklist.append(np.asarray(goal, float))
                self.events.append(("info", f"{a.name}: goal {np.round(goal, 2).tolist()} blacklisted: {exc}"))
                continue
            a.nav.navigate_to(goal, path)

    def _control(self, a: Agent, t: float) -> None:
        """One controller tick of `a`'s navigator, with the robots near it; a goal it aborts is
        blacklisted."""
        handle = a.nav.handle
        a.nav.control(t, a.T_map_base, self._neighbours(a))
        if handle is not None and handle.status == "aborted":
            self._gave_up(a, handle)

    def _neighbours(self, a: Agent) -> list[Neighbour]:
        """The robots within ROBOT_NEAR_M of `a`: those earlier in the fleet's order go first."""
        xy = a.T_map_base[:2, 3]
        names = list(self.agents)
        return [Neighbour(b.T_map_base[:2, 3], moving=b.active and b.nav.handle is not None and b.nav.waiting_since is None,
                          first=names.index(b.name) < names.index(a.name))
                for b in self.agents.values() if b is not a and np.hypot(*(b.T_map_base[:2, 3] - xy)) < ROBOT_NEAR_M]

    def _gave_up(self, a: Agent, handle: NavigationHandle) -> None:
        self.blacklist.append(handle.goal)
        self.events.append(("info", f"{a.name}: goal {np.round(handle.goal, 2).tolist()} blacklisted ({handle.reason})"))
        a.failed_goals += 1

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
                "not_following_commands": [a.name for a in self.agents.values() if a.not_following],
                "blacklisted_goals": len(self.blacklist),
                "fixes": {a.name: a.fusion.counts() for a in self.agents.values()}}

    def merged_with_origin(self) -> tuple[GridMap, np.ndarray] | None:
        return None if self.merged is None else (self.map_grid, self.merged.data)

    def uav_layer(self) -> tuple[GridMap, np.ndarray] | None:
        """(geometry, (H, W) uint8 costs) of the UAV obstacle layer (every robot's costmap holds the
        same one), or None without robots."""
        for a in self.agents.values():
            costmap = a.nav.costmap
            return costmap.grid, costmap.uav
        return None

    def figures(self, obstacles_xy: Sequence[np.ndarray] = ()) -> FleetFigures:
        """The exploration's figures now; `obstacles_xy`: found obstacles' points (M, 2) [m] whose
        share in each robot's costmap UAV layer is asked."""
        return FleetFigures(
            t0=self.t0, map_grid=self.map_grid, merged=None if self.merged is None else self.merged.data,
            map_version=self.map_version,
            robots=tuple(RobotMap(a.name, a.grid.to_msg(), a.T_map_odom, a.fusion.ekf.belief())
                         for a in self.agents.values()),
            contacts=tuple(self.contacts), summary=self.summary(),
            uav_shares={a.name: tuple(a.nav.costmap.uav_share(xy) for xy in obstacles_xy)
                        for a in self.agents.values()})
