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

import heapq
import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from app.config import Config
from app.sim.camera import ColorCamera, DepthCamera
from app.sim.px4 import SimulatedPx4
from app.sim.scenario import UGV_RADIUS_M, Scenario
from app.sim.world import World
from app.transport import memory_pipe
from app.uav_link import UavLink
from pipeline import obstacles as obst
from pipeline.evaluation import pose_errors
from pipeline.localization import NotLocalized, make_estimator
from pipeline.markers import MarkerDetector
from pipeline.obstacle_map import ObstacleMapper, TruthObstacle, arena_walls, evaluate
from pipeline.params import ParamError
from pipeline.survey import CameraFov, plan_survey

log = logging.getLogger(__name__)

PHASES = ("idle", "survey", "map_initialised", "exploration", "done", "aborted", "failed")
LIVE_SECTIONS = ("obstacles", "localization", "costmap", "exploration")


class MissionConflict(RuntimeError):
    """A command that the current phase does not allow (the API answers 409)."""


@dataclass
class _Rate:
    """Fires every `period` ticks of the one clock (integer counting: no drift)."""

    period: int
    next_tick: int = 0

    def due(self, tick: int) -> bool:
        if tick >= self.next_tick:
            self.next_tick = tick + self.period
            return True
        return False


class Mission:
    """One mission on the embedded simulator. Public methods are thread-safe."""

    def __init__(self, config: Config, scenario: Scenario, *, seed: int | None = None):
        self._lock = threading.RLock()
        self.config = config
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else int(seed)
        seeds = np.random.SeedSequence(self.seed).spawn(6)
        self._rng_color = np.random.default_rng(seeds[0])
        self._rng_depth = np.random.default_rng(seeds[1])
        self.world = World(scenario)
        self.color = ColorCamera(self.world, config.camera, dictionary=config.localization.dictionary,
                                 noise_seed=int(seeds[2].generate_state(1)[0]))
        self.depth = DepthCamera(self.world, config.camera, noise_seed=int(seeds[3].generate_state(1)[0]))
        ground_end, vehicle_end = memory_pipe(seed=self.seed)
        self.vehicle = SimulatedPx4(config, scenario, vehicle_end, seed=int(seeds[4].generate_state(1)[0]))
        self.link = UavLink(config, ground_end, on_event=self._link_event)
        self._ids = {u.marker_id: u.name for u in scenario.ugvs}
        self.detector = MarkerDetector(config.localization, self.color.K, expected_ids=self._ids)
        self.localizer = make_estimator(config.localization, self.color.T_uav_camera, self._ids)
        self.obstacles = ObstacleMapper(config.obstacles)
        self.tick_s = config.sim.tick_s
        self.tick = 0
        self.phase = "idle"
        self.last_error = ""
        self._events: list[dict] = []
        self._pending: list = []  # heap of (delivered_s, seq, kind, frame)
        self._seq = 0
        period = lambda hz: max(1, round(1.0 / (hz * self.tick_s)))  # noqa: E731
        self._color_rate = _Rate(period(min(config.mission.color_process_hz, config.camera.color_rate_hz)))
        self._depth_rate = _Rate(period(min(config.mission.depth_process_hz, config.camera.depth_rate_hz)))
        self._uav_path: list[np.ndarray] = []
        self._path_rate = _Rate(period(2.0))
        self._wall = {"aruco": [0, 0.0], "pointcloud": [0, 0.0]}
        self._obstacle_version = 0
        self.plan = None
        self._event("info", "mission", f"scenario {scenario.name} loaded (seed {self.seed})")

    # --- time ---------------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self.tick * self.tick_s

    def step(self) -> None:
        """Advance the world, the vehicle, the ground link and the pipelines by one tick."""
        with self._lock:
            self.tick += 1
            now = self.t
            self.vehicle.step(now)
            self.link.update(now)
            T_map_uav = self.vehicle.true_pose()
            if self.phase == "survey":
                self._capture(T_map_uav)
                self._process_arrived(now)
                if self.link.done:
                    self._end_survey()
            if self._path_rate.due(self.tick) and self.vehicle.armed:
                self._uav_path.append(T_map_uav[:3, 3].copy())

    def _capture(self, T_map_uav: np.ndarray) -> None:
        airborne = T_map_uav[2, 3] > 0.5 * self.config.uav.height_m
        if not airborne:
            return
        now = self.t
        if self._color_rate.due(self.tick):
            # Frames that cannot hold a whole marker give no reading: skip rendering them.
            if self.color.markers_in_view(self.color.T_map_camera(T_map_uav)):
                self._queue("color", self.color.frame(now, T_map_uav, self._rng_color))
        if self._depth_rate.due(self.tick):
            self._queue("depth", self.depth.frame(now, T_map_uav, self._rng_depth))

    def _queue(self, kind: str, frame) -> None:
        self._seq += 1
        heapq.heappush(self._pending, (frame.delivered_s, self._seq, kind, frame))

    def _process_arrived(self, now: float) -> None:
        while self._pending and self._pending[0][0] <= now:
            delivered, _, kind, frame = heapq.heappop(self._pending)
            t0 = time.perf_counter()
            if kind == "color":
                self._process_color(frame, delivered)
                counter = self._wall["aruco"]
            else:
                self._process_depth(frame, delivered)
                counter = self._wall["pointcloud"]
            counter[0] += 1
            counter[1] += time.perf_counter() - t0

    def _process_color(self, frame, now: float) -> None:
        dets = self.detector.detect(frame.image)
        for mid in dets.duplicate_ids:
            self._event("warning", "localization", f"marker id {mid} seen more than once in one frame: not used")
        opened = self.localizer.add(dets, stamp_s=frame.stamp_s, now_s=now, poses=self.link.pose_buffer)
        for mid in opened:
            est = self.localizer.result(mid)
            self._event("info", "localization",
                        f"{self._ids[mid]} localized: x={est.x:.3f} m, y={est.y:.3f} m, "
                        f"yaw={math.degrees(est.yaw):.1f} deg from {est.readings} readings")

    def _ugv_footprints(self) -> list[obst.UgvFootprint]:
        out = []
        for mid, est in self.localizer.results().items():
            out.append(obst.UgvFootprint(self._ids[mid], est.x, est.y, UGV_RADIUS_M))
        return out

    def _process_depth(self, frame, now: float) -> None:
        f = obst.DepthFrame(frame.depth, frame.K, frame.T_uav_camera, frame.stamp_s)
        try:
            self.obstacles.process(f, self.link.pose_buffer, now_s=now, ugvs=self._ugv_footprints())
        except obst.NoPose as exc:
            log.debug("depth frame at %.2f s not placed: %s", frame.stamp_s, exc)
            return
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

    def _end_survey(self) -> None:
        # frames still in flight when the UAV lands are processed before the map is initialised
        self._process_arrived(math.inf)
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
            raise MissionConflict("exploration is not available yet")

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
                            "position": [_finite(v) for v in tel.position_enu], "link_up": tel.link_up},
                    "ugvs": ugvs, "obstacle_count": len(self.obstacles.clusters()),
                    "last_error": self.last_error, "scenario": self.scenario.name}

    def progress(self) -> float:
        if self.phase == "survey":
            return 0.5 * self.link.progress.fraction
        if self.phase in ("map_initialised",):
            return 0.5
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
                    "merged_map": None, "map_version": 0, "frontiers": np.zeros((0, 2)), "paths": {},
                    "raw_cloud": None}

    # --- report -------------------------------------------------------------------------------

    def report(self) -> dict:
        with self._lock:
            loc = self._report_localization()
            obs = self._report_obstacles()
            timing = {k: (round(n / w, 2) if w > 0 else None) for k, (n, w) in self._wall.items()}
            success = {
                "ugvs_localized": all(u["estimated_pose"] is not None for u in loc["ugvs"]),
                "poses_support_merging": bool(loc["ugvs"]) and all(
                    u["position_error_m"] is not None and u["position_error_m"] <= 0.10
                    and u["yaw_error_deg"] <= 5.0 for u in loc["ugvs"]),
                "obstacles_detected": all(o["detected"] for o in obs["truth"]),
                "obstacles_in_costmaps": False,
                "safe_traversal": False,
            }
            success["all"] = all(success.values())
            return {"scenario": self.scenario.name, "seed": self.seed, "phase": self.phase,
                    "config": self.config.as_dict(), "localization": loc, "obstacles": obs,
                    "exploration": None, "timing": {"aruco_hz": timing["aruco"], "pointcloud_hz": timing["pointcloud"]},
                    "survey": self._report_survey(), "success": success,
                    "events": [e for e in self._events if e["level"] != "info"]}

    def _report_survey(self) -> dict | None:
        if self.plan is None:
            return None
        return {"lanes": self.plan.n_lanes, "planned_length_m": round(self.plan.length_m, 3),
                "planned_duration_s": round(self.plan.duration_s, 2),
                "flown_length_m": round(float(np.linalg.norm(np.diff(np.array(self._uav_path), axis=0), axis=1).sum())
                                        if len(self._uav_path) > 1 else 0.0, 3),
                "link_phase": self.link.phase}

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
