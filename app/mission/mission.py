"""The mission: survey flight with live localization and obstacle detection, then exploration.

One `Mission` owns one simulated world, the simulated PX4 and our ground link between them
(real MAVLink bytes over the in-memory pipe, or UDP), and the pipeline objects. `step()`
advances one fixed tick of the one clock; `run_headless` steps as fast as the machine allows,
`MissionRunner` steps in a thread at N times real time for the console.

Phases: idle -> survey -> map_initialised -> exploration -> done, or aborted / failed.
Camera frames are stamped at capture and reach the ground station later (their latency); they
are processed when they arrive, which is what separates the thesis's "latest pose" lookups from
our time-synchronised ones.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Callable

import numpy as np
import open3d as o3d

from app.config import Config
from app.mission.fleet import Fleet
from app.sim.engine import Simulation
from app.sim.px4 import SimulatedPx4
from app.sim.scenario import Scenario
from app.sim.world import UGV_TOP_RADIUS_M
from app.mavlink.transport import memory_pipe
from app.mavlink.link import UavLink
from pipeline import obstacles as obst
from pipeline.evaluation import pose_errors
from pipeline.localization import NotLocalized, make_estimator
from pipeline.markers import MarkerDetector
from pipeline.obstacle_map import ObstacleMapper, TruthObstacle, arena_walls, evaluate
from pipeline.params import ParamError
from pipeline.survey import CameraFov, plan_survey

log = logging.getLogger(__name__)

LIVE_SECTIONS = ("obstacles", "costmap", "planning", "exploration")  # applied to the running mission


class MissionConflict(RuntimeError):
    """A command that the current phase does not allow (the API answers 409)."""


class Mission:
    """One mission on the embedded simulator. Public methods are thread-safe."""

    def __init__(self, config: Config, scenario: Scenario, *, seed: int | None = None):
        self._lock = threading.RLock()
        self.config = config
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else int(seed)
        # Open3D's RANSAC draws from one process-wide generator: seed it so a run repeats
        o3d.utility.random.seed(self.seed)
        self.sim = Simulation(config, scenario, seed=self.seed)
        self.world = self.sim.world
        self.color, self.depth = self.sim.color_camera, self.sim.depth_camera
        for sensor in ("lidar", "odom"):  # the UGVs wait, still, until exploration starts
            self.sim.enable(sensor, False)
        ground_end, vehicle_end = memory_pipe(seed=self.seed)
        self.vehicle = SimulatedPx4(config, scenario, vehicle_end, seed=self.seed)
        self.link = UavLink(config, ground_end, on_event=self._link_event)
        self._ids = {u.marker_id: u.name for u in scenario.ugvs}
        self.detector = MarkerDetector(config.localization, self.color.K, expected_ids=self._ids)
        self.localizer = make_estimator(config.localization, self.color.T_uav_camera, self._ids)
        self.obstacles = ObstacleMapper(config.obstacles)
        self.fleet: Fleet | None = None
        self.tick_s = config.sim.tick_s
        self.phase = "idle"
        self.last_error = ""
        self._events: list[dict] = []
        self._next_color_s = 0.0
        self._next_depth_s = 0.0
        self.frames_placed_onboard = 0  # frames captured during a link loss (see _poses_for)
        self.frames_unplaced = 0
        self.last_segmentation = None
        self.segmented_points = 0  # obstacle points over every processed depth frame
        self._uav_path: list[np.ndarray] = []
        self._next_path_s = 0.0
        self._wall = {"aruco": [0, 0.0], "pointcloud": [0, 0.0]}
        self._obstacle_version = 0
        self.plan = None
        self._event("info", "mission", f"scenario {scenario.name} loaded (seed {self.seed})")

    # --- time ---------------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self.sim.t_s

    def step(self) -> None:
        """Advance the world, the vehicle, the ground link and the pipelines by one tick."""
        with self._lock:
            T_map_uav = self.vehicle.true_pose()
            color, depth = self._wanted_frames(T_map_uav)
            out = self.sim.step(T_map_uav, color=color, depth=depth)
            now = out.t_s
            self.vehicle.step(now)
            self.link.update(now)
            for frame in out.color:
                self._timed("aruco", self._process_color, frame)
            for frame in out.depth:
                self._timed("pointcloud", self._process_depth, frame)
            for ev in out.events:
                self._event("warning", "sim", f"{ev.ugv}: {ev.kind} with {ev.what} at t={ev.t_s:.2f} s")
            if self.phase == "survey" and self.link.done:
                self._end_survey()
            elif self.phase == "exploration":
                self._explore(out)
            if self.vehicle.armed and now >= self._next_path_s:
                self._next_path_s = now + 0.5
                self._uav_path.append(T_map_uav[:3, 3].copy())

    def _wanted_frames(self, T_map_uav: np.ndarray) -> tuple[bool, bool]:
        """Which camera frames falling due this tick to render: the mission samples the cameras
        at mission.color_process_hz / depth_process_hz while the UAV is up surveying, and skips
        colour frames that cannot hold a whole marker (they give no reading)."""
        if self.phase != "survey" or T_map_uav[2, 3] < 0.5 * self.config.uav.height_m:
            return False, False
        t_next = self.t + self.tick_s + 1e-9
        color = depth = False
        if self.sim.next_due_s("color") <= t_next and t_next >= self._next_color_s \
                and self.sim.markers_in_view(T_map_uav):
            color, self._next_color_s = True, t_next + 1.0 / self.config.mission.color_process_hz
        if self.sim.next_due_s("depth") <= t_next and t_next >= self._next_depth_s:
            depth, self._next_depth_s = True, t_next + 1.0 / self.config.mission.depth_process_hz
        return color, depth

    def _timed(self, kind: str, fn, frame) -> None:
        t0 = time.perf_counter()
        fn(frame, frame.delivered_s)
        counter = self._wall[kind]
        counter[0] += 1
        counter[1] += time.perf_counter() - t0

    def _process_color(self, frame, now: float) -> None:
        dets = self.detector.detect(frame.image)
        for mid in dets.duplicate_ids:
            self._event("warning", "localization", f"marker id {mid} seen more than once in one frame: not used")
        opened = self.localizer.add(dets, stamp_s=frame.stamp_s, now_s=now, poses=self._poses_for(frame.stamp_s))
        for mid in opened:
            est = self.localizer.result(mid)
            self._event("info", "localization",
                        f"{self._ids[mid]} localized: x={est.x:.3f} m, y={est.y:.3f} m, "
                        f"yaw={math.degrees(est.yaw):.1f} deg from {est.readings} readings")

    def _poses_for(self, stamp_s: float):
        """The UAV pose history to place a frame captured at `stamp_s` with: the ground link's,
        unless the frame was captured while the link was down (a gap in that history). Such
        frames were recorded on the UAV next to its own pose log (the onboard computer runs the
        camera and hears PX4 directly), so they are placed with that log and none is lost."""
        buf = self.link.pose_buffer
        try:
            buf.at(stamp_s)
            return buf
        except LookupError:
            self.frames_placed_onboard += 1
            return self.vehicle.estimate_log

    def _ugv_footprints(self) -> list[obst.UgvFootprint]:
        out = []
        for mid, est in self.localizer.results().items():
            out.append(obst.UgvFootprint(self._ids[mid], est.x, est.y, UGV_TOP_RADIUS_M))
        return out

    def _process_depth(self, frame, now: float) -> None:
        f = obst.DepthFrame(frame.depth, frame.K, frame.T_uav_camera, frame.stamp_s)
        try:
            result = self.obstacles.process(f, self._poses_for(frame.stamp_s), now_s=now, ugvs=self._ugv_footprints())
        except obst.NoPose as exc:
            self.frames_unplaced += 1
            log.debug("depth frame at %.2f s not placed: %s", frame.stamp_s, exc)
            return
        self.last_segmentation = result  # the current frame's obstacle points (the console's raw cloud)
        self.segmented_points += len(result.points)
        self._obstacle_version += 1

    # --- commands -----------------------------------------------------------------------------

    def launch_survey(self) -> None:
        with self._lock:
            if self.phase not in ("idle",):
                raise MissionConflict(f"cannot launch a survey in phase {self.phase!r}")
            cam = self.config.camera
            cameras = [CameraFov(cam.color_hfov_deg, cam.color_width, cam.color_height),
                       CameraFov(cam.depth_hfov_deg, cam.depth_width, cam.depth_height)]
            self.plan = plan_survey(self.scenario.arena.size, self.config.uav, cameras=cameras,
                                    start_xy=self.scenario.uav.start)
            self.link.fly_survey(self.plan)
            self.phase = "survey"
            self._event("info", "mission", f"survey launched: {self.plan.n_lanes} lanes, "
                                           f"{self.plan.length_m:.1f} m, about {self.plan.duration_s:.0f} s")

    def resume_survey(self) -> None:
        """Fly an interrupted survey on (PX4 returned the UAV, or a pilot took it): its readings and
        obstacle map are kept. MissionConflict when there is nothing to resume or it may not fly."""
        with self._lock:
            interrupted = self.link.phase in ("interrupted_wait", "interrupted")
            if not interrupted or self.phase not in ("survey", "failed"):
                raise MissionConflict(f"no interrupted survey to resume (mission {self.phase!r}, "
                                      f"link {self.link.phase!r})")
            try:
                self.link.continue_survey()
            except RuntimeError as exc:
                raise MissionConflict(f"cannot resume the survey: {exc}") from None
            self.phase = "survey"
            self.last_error = ""
            self._event("info", "mission", f"survey resumed by the operator at lane {self.link.lane}")

    def _end_survey(self) -> None:
        if self.link.phase == "interrupted":
            ev = next((e for e in reversed(self.link.events) if e["type"] == "survey_interrupted"), {})
            self.phase = "failed"
            self._error(f"survey interrupted ({ev.get('reason', 'unknown')}, {ev.get('mode', '?')}) at lane "
                        f"{ev.get('lane', '?')}: resume it (readings kept) or reset")
            return
        if self.link.phase != "done":
            self.phase = "aborted" if self.link.phase == "aborted" else "failed"
            self._error(f"survey ended in phase {self.link.phase}")
            return
        missing = []
        for mid, name in self._ids.items():
            try:
                self.localizer.result(mid)
            except NotLocalized as exc:
                missing.append(f"{name} (marker {mid}): {exc.reason}")
        if missing:
            self.phase = "failed"
            self._error("survey done but not every UGV was localized: " + "; ".join(missing))
            return
        self.phase = "map_initialised"
        self._event("info", "mission", "every UGV localized: merged map initialised")

    def start_exploration(self) -> None:
        with self._lock:
            if self.phase != "map_initialised":
                raise MissionConflict(f"exploration needs an initialised map (phase is {self.phase!r})")
            estimates = {self._ids[m]: e.T_map_base for m, e in self.localizer.results().items()}
            cloud = self.obstacles.cloud() if self.config.mission.uav_obstacles else None
            self.fleet = Fleet(self.config, self.sim, estimates, uav_obstacles=cloud,
                               area=self.scenario.arena.size)
            for sensor in ("lidar", "odom"):
                self.sim.enable(sensor, True)
            self.phase = "exploration"
            self._explore_t0 = self.t
            n = 0 if cloud is None else len(cloud)
            self._event("info", "mission", f"exploration started with {len(estimates)} UGVs; "
                                           f"{n} UAV obstacle points in every costmap")

    def _explore(self, out) -> None:
        fleet = self.fleet
        fleet.on_sensors(out.scans, out.odometry)
        fleet.step(out.t_s)
        for level, message in fleet.events:
            self._event(level, "exploration", message)
        fleet.events.clear()
        if fleet.done:
            self.phase = "done"
            self._event("info", "mission", "mission complete")
        elif out.t_s - self._explore_t0 > self.config.mission.exploration_timeout_s:
            fleet.done = True
            self.phase = "done"
            self._event("warning", "mission", f"exploration stopped after {self.config.mission.exploration_timeout_s:.0f} s "
                                              "with frontiers left")

    def abort(self) -> None:
        with self._lock:
            if self.phase in ("done", "aborted", "failed", "idle"):
                return
            self.link.abort()
            self.phase = "aborted"
            self._event("warning", "mission", "aborted by the operator")

    def set_params(self, changes: dict[str, dict]) -> Config:
        """Change live parameters; all-or-nothing (ParamError names the first bad value)."""
        with self._lock:
            for section in changes:
                if section not in LIVE_SECTIONS:
                    raise ParamError(section, changes[section],
                                     "not a live section; live: " + ", ".join(LIVE_SECTIONS))
            new = self.config.with_changes(changes)
            if "obstacles" in changes:
                self.obstacles.set_params(changes["obstacles"])
            if self.fleet is not None:
                self.fleet.set_config(new)
            self.config = new
            self._event("info", "params", f"parameters changed: {changes}")
            return new

    # --- events -------------------------------------------------------------------------------

    def _event(self, level: str, source: str, message: str) -> None:
        self._events.append({"seq": len(self._events), "t": round(self.t, 3), "level": level,
                             "source": source, "message": message})
        getattr(log, "warning" if level == "warning" else "error" if level == "error" else "info")(
            "[%s t=%.2f] %s", source, self.t, message)

    def _error(self, message: str) -> None:
        self.last_error = message
        self._event("error", "mission", message)

    def _link_event(self, ev: dict) -> None:
        kind = ev.get("event", ev.get("type", "link"))
        level = "warning" if any(w in str(kind) for w in ("lost", "reject", "failsafe", "abort")) else "info"
        detail = ", ".join(f"{k}={v}" for k, v in ev.items() if k not in ("event", "type", "t"))
        self._event(level, "uav_link", f"{kind}" + (f" ({detail})" if detail else ""))

    def events(self, since: int = 0) -> list[dict]:
        with self._lock:
            return list(self._events[since:])

    # --- what it knows ------------------------------------------------------------------------

    def ugv_estimates(self) -> dict[str, tuple[float, float, float]]:
        """Estimated initial pose per localized UGV: (x [m], y [m], yaw [rad]) in map."""
        return {self._ids[m]: (e.x, e.y, e.yaw) for m, e in self.localizer.results().items()}

    def status(self) -> dict:
        with self._lock:
            tel = self.link.telemetry
            est = self.ugv_estimates()
            ugvs = []
            for u in self.scenario.ugvs:
                x, y, yaw = self.world.ugv_poses[u.name]
                st = self.localizer.status(u.marker_id)
                e = est.get(u.name)
                ugvs.append({"name": u.name, "marker_id": u.marker_id,
                             "true_pose": [x, y, math.degrees(yaw)],
                             "estimated_pose": None if e is None else [e[0], e[1], math.degrees(e[2])],
                             "readings": st.readings, "localization": st.state})
            return {"phase": self.phase, "progress": self.progress(), "sim_time_s": round(self.t, 3),
                    "uav": {"mode": tel.mode, "armed": tel.armed, "landed_state": tel.landed_state,
                            "battery_pct": _finite(tel.battery_pct), "altitude_m": _finite(tel.altitude_m),
                            "position": [_finite(v) for v in tel.position_enu], "link_up": tel.link_up,
                            "survey_interrupted": self.link.phase in ("interrupted_wait", "interrupted")},
                    "ugvs": ugvs, "obstacle_count": len(self.obstacles.clusters()),
                    "last_error": self.last_error, "scenario": self.scenario.name}

    def progress(self) -> float:
        if self.phase == "survey":
            return 0.5 * self.link.progress.fraction
        if self.phase in ("map_initialised",):
            return 0.5
        if self.phase == "exploration" and self.fleet is not None and self.fleet.coverage_log:
            return 0.5 + 0.5 * min(1.0, self.fleet.coverage_log[-1][1])  # (t, coverage)
        if self.phase == "done":
            return 1.0
        return 0.0

    def obstacle_cloud(self) -> np.ndarray:
        with self._lock:
            return self.obstacles.cloud()

    def snapshot(self) -> dict:
        """What the 3D view draws."""
        with self._lock:
            return {"T_map_uav": self.vehicle.true_pose(), "uav_path": np.array(self._uav_path).reshape(-1, 3),
                    "ugv_truth": dict(self.world.ugv_poses), "ugv_estimate": self.ugv_estimates(),
                    "obstacle_cloud": self.obstacles.cloud(), "obstacle_version": self._obstacle_version,
                    "merged_map": self.merged_map(),
                    "map_version": 0 if self.fleet is None else self.fleet.map_version,
                    "frontiers": np.zeros((0, 2)) if self.fleet is None else self.fleet.frontiers,
                    "paths": {} if self.fleet is None else {n: a.path_xy for n, a in self.fleet.agents.items()},
                    "ugv_pose_estimate_live": {} if self.fleet is None else
                    {n: a.pose() for n, a in self.fleet.agents.items()},
                    "raw_cloud": None if self.last_segmentation is None else self.last_segmentation.points}

    def merged_map(self):
        """(GridMap, int8 data) of the merged map in nav_msgs conventions, or None before exploration."""
        with self._lock:
            return None if self.fleet is None else self.fleet.merged_with_origin()

    # --- report -------------------------------------------------------------------------------

    def report(self) -> dict:
        with self._lock:
            loc = self._report_localization()
            obs = self._report_obstacles()
            expl = None if self.fleet is None else self.fleet.report(self.t - self._explore_t0)
            timing = {k: (round(n / w, 2) if w > 0 else None) for k, (n, w) in self._wall.items()}
            success = {
                "ugvs_localized": all(u["estimated_pose"] is not None for u in loc["ugvs"]),
                "poses_support_merging": bool(loc["ugvs"]) and all(
                    u["position_error_m"] is not None and u["position_error_m"] <= 0.10
                    and u["yaw_error_deg"] <= 5.0 for u in loc["ugvs"]),
                "obstacles_detected": all(o["detected"] for o in obs["truth"]),
                "obstacles_in_costmaps": self._obstacles_in_costmaps(),
                "safe_traversal": expl is not None and expl["collisions"] == 0 and expl["hole_falls"] == 0,
            }
            success["all"] = all(success.values())
            return {"scenario": self.scenario.name, "seed": self.seed, "phase": self.phase,
                    "config": self.config.as_dict(), "localization": loc, "obstacles": obs,
                    "exploration": expl, "timing": {"aruco_hz": timing["aruco"], "pointcloud_hz": timing["pointcloud"]},
                    "survey": self._report_survey(), "success": success,
                    "events": [e for e in self._events if e["level"] != "info"]}

    def _obstacles_in_costmaps(self) -> bool:
        """Every UGV costmap holds the UAV obstacles (trivially true with none to hold)."""
        if not self.scenario.obstacles:
            return self.fleet is not None
        return self.fleet is not None and self.config.mission.uav_obstacles and self.fleet.uav_cells > 0

    def _report_survey(self) -> dict | None:
        if self.plan is None:
            return None
        return {"lanes": self.plan.n_lanes, "planned_length_m": round(self.plan.length_m, 3),
                "planned_duration_s": round(self.plan.duration_s, 2),
                "flown_length_m": round(float(np.linalg.norm(np.diff(np.array(self._uav_path), axis=0), axis=1).sum())
                                        if len(self._uav_path) > 1 else 0.0, 3),
                "link_phase": self.link.phase, "frames_placed_onboard": self.frames_placed_onboard,
                "frames_unplaced": self.frames_unplaced}

    def _report_localization(self) -> dict:
        rows, perr, yerr = [], [], []
        for u in self.scenario.ugvs:
            true = [u.pose[0], u.pose[1], u.pose[2]]
            row = {"name": u.name, "marker_id": u.marker_id, "true_pose": true, "estimated_pose": None,
                   "position_error_m": None, "yaw_error_deg": None,
                   "readings": self.localizer.status(u.marker_id).readings}
            try:
                e = self.localizer.result(u.marker_id)
            except NotLocalized as exc:
                row["reason"] = exc.reason
            else:
                est = [e.x, e.y, math.degrees(e.yaw)]
                d, dy = pose_errors(true, est)
                row.update(estimated_pose=est, position_error_m=d, yaw_error_deg=dy, readings=e.readings)
                perr.append(d)
                yerr.append(dy)
            rows.append(row)
        return {"estimator": self.config.localization.estimator, "ugvs": rows,
                "mean_position_error_m": float(np.mean(perr)) if perr else None,
                "max_position_error_m": float(np.max(perr)) if perr else None,
                "mean_yaw_error_deg": float(np.mean(yerr)) if yerr else None}

    def _report_obstacles(self) -> dict:
        truth = [TruthObstacle(o.center, np.array(o.footprint()), o.height, o.kind) for o in self.scenario.obstacles]
        walls = arena_walls(self.scenario.arena.size, self.scenario.arena.walls)
        ugvs = [self.world.ugv_poses[u.name] for u in self.scenario.ugvs]
        ev = evaluate(self.obstacles.clusters(), truth, walls, ugvs)
        return {"mode": self.config.obstacles.mode,
                "truth": [{"index": r.index, "kind": r.kind, "height_m": r.height_m, "detected": r.detected,
                           "center_error_m": r.center_error_m} for r in ev.truth],
                "detected_count": ev.detected_count, "false_detections": ev.false_detections,
                "mean_center_error_m": ev.mean_center_error_m,
                "clusters": len(self.obstacles.clusters()), "cloud_points": int(len(self.obstacles.cloud()))}


def scenario_overrides(scenario: Scenario) -> list[str]:
    """The scenario's own survey height and speed as config overrides (`--set` comes after)."""
    return [f"uav.height_m={scenario.uav.height}", f"uav.speed_mps={scenario.uav.speed}"]


def _finite(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def run_headless(config: Config, scenario: Scenario, *, seed: int | None = None, overrides=(),
                 max_sim_s: float = 3600.0) -> dict:
    """A whole mission as fast as the machine allows (in-memory MAVLink); returns the report."""
    mission = Mission(config, scenario, seed=seed)
    t0 = time.perf_counter()
    mission.launch_survey()
    while mission.phase == "survey" and mission.t < max_sim_s:
        mission.step()
    if mission.phase == "map_initialised" and config.mission.explore:
        try:
            mission.start_exploration()
        except MissionConflict as exc:
            mission._event("warning", "mission", str(exc))
        while mission.phase == "exploration" and mission.t < max_sim_s:
            mission.step()
    if mission.phase == "survey":
        mission._error(f"survey did not finish within {max_sim_s:.0f} s of simulated time")
    wall = time.perf_counter() - t0
    report = mission.report()
    report["wall_time_s"] = round(wall, 2)
    report["sim_time_s"] = round(mission.t, 2)
    report["real_time_factor"] = round(mission.t / wall, 2) if wall > 0 else None
    return report


class MissionRunner:
    """Steps a Mission in a background thread at `speed` times real time (the console's clock).

    The runner keeps stepping in every phase so the world stays live (the UAV's telemetry, the
    link's heartbeats); commands go to `runner.mission`, which is replaced by `load` and `reset`.
    """

    def __init__(self, config: Config, scenario: Scenario, *, seed: int | None = None, speed: float | None = None):
        self._lock = threading.RLock()
        self.base_config = config
        self.mission = Mission(config, scenario, seed=seed)
        self.speed = float(speed if speed is not None else config.sim.speed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.behind_s = 0.0  # how far the simulation lags the requested speed
        # called in the stepping thread after every step (the console's recording: sampled on
        # simulated time, so a 20x mission is recorded as densely as a 1x one)
        self.observers: list[Callable[[Mission], None]] = []

    def start(self) -> "MissionRunner":
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="mission", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def set_speed(self, speed: float) -> None:
        if not (isinstance(speed, (int, float)) and 0.1 <= speed <= 100.0):
            raise ParamError("speed", speed, "must be a number in [0.1, 100.0]")
        with self._lock:
            self.speed = float(speed)

    def busy(self) -> bool:
        return self.mission.phase in ("survey", "exploration")

    def load(self, scenario: Scenario, *, seed: int | None = None) -> Mission:
        """A new mission on another scenario (MissionConflict while one runs)."""
        with self._lock:
            if self.busy():
                raise MissionConflict(f"a mission is running (phase {self.mission.phase!r}): abort it first")
            config = self.mission.config.with_changes(
                {"uav": {"height_m": scenario.uav.height, "speed_mps": scenario.uav.speed}})
            self.mission = Mission(config, scenario, seed=seed)
            return self.mission

    def reset(self) -> Mission:
        """A fresh mission on the same scenario, with the current parameters."""
        with self._lock:
            m = self.mission
            if self.busy():
                m.abort()
            self.mission = Mission(m.config, m.scenario, seed=m.seed)
            return self.mission

    def _run(self) -> None:
        wall0 = time.perf_counter()
        sim0 = self.mission.t
        mission = self.mission
        while not self._stop.is_set():
            with self._lock:
                if self.mission is not mission:  # replaced: restart the clock
                    mission, wall0, sim0 = self.mission, time.perf_counter(), self.mission.t
                # outside a survey or exploration nothing needs more than real time
                speed = self.speed if self.busy() else 1.0
            target = sim0 + (time.perf_counter() - wall0) * speed
            if mission.t < target:
                mission.step()
                for observe in self.observers:
                    observe(mission)
                self.behind_s = max(0.0, target - mission.t)
                if self.behind_s > 2.0:  # cannot keep up: let the clock slip instead of spiralling
                    wall0, sim0 = time.perf_counter(), mission.t
            else:
                time.sleep(min(0.005, (mission.t - target) / speed))
            if speed != (self.speed if self.busy() else 1.0):
                wall0, sim0 = time.perf_counter(), mission.t
