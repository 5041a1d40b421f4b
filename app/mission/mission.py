"""The mission: survey flight with live localization and obstacle detection, then exploration.

One `Mission` runs on one backend (app/backends): it sees the world only through it. The UAV is
flown by our MAVLink ground link on the backend's transport; colour frames go to the marker
detector and the UGV pose estimator, depth frames to the obstacle pipeline and its map, both
placed with the UAV pose history on the vehicle's clock; the fleet (app/mission/fleet.py) drives
the UGVs from their scans and odometry. `step()` lets the backend move on by one tick and then
handles what arrived; app/mission/runner.py steps it headless or in a thread for the console.

Phases: idle -> survey -> map_initialised -> exploration -> done, or aborted / failed.
Camera frames reach the mission after their latency; they are processed when they arrive, which
is what separates the thesis's "latest pose" lookups from our time-synchronised ones.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

from app.interfaces import Backend, ColorImage, DepthImage
from app.config import Config
from app.mavlink.link import Refused, UavLink
from app.mission.uav import UavAgent
from app.mission.events import Level, MissionEvent, MissionStatus, UavStatus, UgvStatus
from app.mission.fleet import Fleet
from app.mission import health
from app.site import UGV_TOP_RADIUS_M
from pipeline import obstacles as obst
from pipeline.localization import NotLocalized, make_estimator
from pipeline.markers import MarkerDetector
from pipeline.obstacle_map import ObstacleMapper, TallStructures
from pipeline.params import ParamError
from pipeline.segmentation import LatestDepth
from pipeline.survey import SurveyPlan

log = logging.getLogger(__name__)

LIVE_SECTIONS = ("obstacles", "costmap", "planning", "exploration")  # applied to the running mission
# Open3D's RANSAC draws from one process-wide generator, seeded per frame by each consumer (the
# mission's depth frames here, the live preview in app/viz/layers.py): held from the seed to the
# result, so that no other thread draws in between and a mission repeats whatever the preview does
OPEN3D_RANDOM = threading.Lock()


class MissionConflict(Exception):
    """A command that the current phase does not allow (the API answers 409)."""


class Mission:
    """One mission on one backend. Public methods are thread-safe."""

    def __init__(self, config: Config, backend: Backend):
        self._lock = threading.RLock()
        self.config = config
        self.backend = backend
        self.site = backend.site
        self.clock = backend.clock
        self.seed = backend.seed
        self.uav = UavAgent(config, backend.mavlink(), backend.cameras, on_event=self._link_event)
        self._ids = self.site.marker_ids
        # the colour camera's calibration comes with its frames (camera_info): built on the first
        self.detector: MarkerDetector | None = None
        self.localizer = None
        self.obstacles = ObstacleMapper(config.obstacles)
        self.tall = TallStructures()  # where the UAV saw walls: their bases are not obstacles
        self.fleet: Fleet | None = None
        self._progress_max = {"survey": 0.0, "exploration": 0.0}  # each bar only ever grows (issue 22, 9)
        self.phase = "idle"
        self.last_error = ""
        self.crashed = False  # a step raised: only the world and the link move on (see crash)
        self.estopped = False  # the emergency stop is engaged: every UGV is stopped on every step
        self._events: list[MissionEvent] = []
        self.frames_unplaced = 0  # depth frames no pose history could place
        self.frames_low = 0  # frames captured below half the survey height (take-off, landing)
        self.last_segmentation = None
        # the newest processed frames: the segmentation preview (app/viz/layers.py), the camera panel
        # (app/web/camera.py), the recording's images (app/export/records.py)
        self.latest_color = None  # (ColorImage, FrameDetections)
        self.latest_depth: LatestDepth | None = None  # the last depth frame placed in the map, segmented
        self.latest_depth_image: DepthImage | None = None  # the last one taken in, placed or not
        self.segmented_points = 0  # obstacle points over every processed depth frame
        self._depth_frames = 0  # depth frames taken in for processing (each one's RANSAC seed)
        self._wall = {"aruco": [0, 0.0], "pointcloud": [0, 0.0]}
        self._obstacle_version = 0
        self._explore_t0 = 0.0
        # when each phase began and ended [s of mission time] (None: not yet): timers stop with their phase
        self._launch_t: float | None = None
        self._ended_t: float | None = None  # when the mission reached done, aborted or failed
        self._survey_span: list[float | None] = [None, None]
        self._explore_span: list[float | None] = [None, None]
        self._alarms: dict[str, health.Alarm] = {}
        # why the console does not record this mission (app/export/records.py: its disk budget), or "":
        # raised as the warning alarm recording_stopped
        self.recording_warning = ""
        self._walls_cache: tuple[int, tuple, tuple] | None = None  # (obstacle version, obstacles, walls)
        # The camera streams from the start, as a powered camera does, so that the preflight sees
        # its frames arrive; they are processed during the survey only.
        self.backend.cameras.start()
        self._event("info", "mission", f"site {self.site.name} loaded (seed {self.seed})")

    @property
    def link(self) -> UavLink:
        """The UAV's ground link (its agent's)."""
        return self.uav.link

    @property
    def plan(self) -> SurveyPlan | None:
        """The survey being flown, or None before the launch."""
        return self.uav.plan

    @property
    def lock(self) -> threading.RLock:
        """Held by every step and command: readers that need one consistent instant take it too."""
        return self._lock

    # --- time ---------------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """Mission time [s] (the backend's clock)."""
        return self.clock.now()

    def step(self) -> None:
        """Let the backend move on by one tick, then handle what arrived."""
        with self._lock:
            if self.estopped:  # held on every tick, whatever else commands the robots
                self._stop_ugvs()
            self.backend.step()
            now = self.t
            self.uav.update(now)
            for ev in self.backend.poll_events():
                self._event(ev.level, ev.source, ev.message)
            self._update_alarms(now)
            if self.crashed:
                return
            color, depth = self.uav.frames(now)
            for frame in color:
                self._timed("aruco", self._process_color, frame, now)
            for frame in depth:
                self._timed("pointcloud", self._process_depth, frame, now)
            if self.phase == "survey" and self.link.done:
                self._end_survey()
            elif self.phase == "exploration":
                self._explore(now)
            self.uav.record_path(now)

    def crash(self, exc: BaseException) -> None:
        """A step raised: the mission fails with the error shown, the UGVs stop, the UAV lands.
        The backend and the ground link keep running (heartbeats, the landing); Reset starts anew."""
        with self._lock:
            self.crashed = True
            message = f"internal error in phase {self.phase} at t={self.t:.2f} s: {type(exc).__name__}: {exc}"
            log.error("mission step failed", exc_info=exc)
            self._stop_vehicles()
            self._set_phase("failed")
            self._error(message)

    def _stop_vehicles(self) -> None:
        """Every UGV braked with its goal cancelled (the fleet's and the backend's own stop, each
        robot on its own so that one failure leaves none moving), and the UAV landed."""
        if self.fleet is not None:
            try:
                self.fleet.halt()
            except Exception:
                log.exception("halting the fleet failed")
        self._stop_ugvs()
        if not self.link.done:
            self.link.abort()

    def _stop_ugvs(self) -> None:
        for ugv in self.backend.ugvs.values():
            try:
                ugv.stop()
            except Exception:  # one robot's failure must not keep the others moving
                log.exception("stopping %s failed", ugv.name)

    def _timed(self, kind: str, fn, frame, now: float) -> None:
        if self.phase != "survey":
            return  # the camera streams in every phase; the survey's frames are the ones used
        if not self._high_enough():
            self.frames_low += 1
            return
        t0 = time.perf_counter()
        fn(frame, now)
        counter = self._wall[kind]
        counter[0] += 1
        counter[1] += time.perf_counter() - t0

    def _high_enough(self) -> bool:
        return self.phase == "survey" and self.uav.high_enough()

    def _localization_for(self, frame: ColorImage) -> MarkerDetector:
        if self.detector is None or not np.array_equal(self.detector.K, frame.K):
            self.detector = MarkerDetector(self.config.localization, frame.K, frame.dist_coeffs, expected_ids=self._ids)
        if self.localizer is None:
            self.localizer = make_estimator(self.config.localization, frame.T_uav_camera, self._ids)
        return self.detector

    def _process_color(self, frame: ColorImage, now: float) -> None:
        dets = self._localization_for(frame).detect(frame.image)
        for mid in dets.duplicate_ids:
            self._event("warning", "localization", f"marker id {mid} seen more than once in one frame: not used")
        stamp = self.uav.vehicle_time(frame.stamp_s)
        self.latest_color = (frame, dets)
        opened = self.localizer.add(dets, stamp_s=stamp, now_s=now, poses=self.uav.poses_for(stamp))
        for mid in opened:
            est = self.localizer.result(mid)
            self._event("info", "localization",
                        f"{self._ids[mid]} localized: x={est.x:.3f} m, y={est.y:.3f} m, "
                        f"yaw={math.degrees(est.yaw):.1f} deg from {est.readings} readings")

    def _ugv_footprints(self) -> list[obst.UgvFootprint]:
        if self.localizer is None:
            return []
        return [obst.UgvFootprint(self._ids[mid], est.x, est.y, UGV_TOP_RADIUS_M)
                for mid, est in self.localizer.results().items()]

    def _process_depth(self, frame: DepthImage, now: float) -> None:
        self.latest_depth_image = frame
        self._depth_frames += 1
        stamp = self.uav.vehicle_time(frame.stamp_s)
        f = obst.DepthFrame(frame.depth, frame.K, frame.T_uav_camera, stamp)
        try:
            ugvs = tuple(self._ugv_footprints())
            with OPEN3D_RANDOM:
                result = self.obstacles.process(f, self.uav.poses_for(stamp), now_s=now, ugvs=ugvs,
                                                seed=_frame_seed(self.seed, self._depth_frames))
        except obst.NoPose as exc:
            self.frames_unplaced += 1
            log.debug("depth frame at %.2f s not placed: %s", stamp, exc)
            return
        self.tall.add(result.layers.above_cap, self.obstacles.params.max_height_m)
        self.last_segmentation = result  # the current frame's obstacle points (the console's raw cloud)
        self.segmented_points += len(result.points)
        self._obstacle_version += 1
        self.latest_depth = LatestDepth(f, result, ugvs, self.obstacles.params, now, self._obstacle_version)

    # --- commands -----------------------------------------------------------------------------

    def check_released(self, what: str) -> None:
        """MissionConflict while the emergency stop is engaged (`what` is the refused action)."""
        if self.estopped:
            raise MissionConflict(f"cannot {what}: the emergency stop is engaged (release it first)")

    def preflight(self) -> list[health.Check]:
        """The checks a launch needs (battery, link, estimate, camera), from what the backends report."""
        with self._lock:
            mcfg = self.config.mission
            return health.preflight(self.link.telemetry, now_s=self.t, min_battery_pct=mcfg.min_launch_battery_pct,
                                    link_timeout_s=self.config.mavlink.heartbeat_timeout_s,
                                    frames_seen_s=self.uav.frames_seen(), camera_timeout_s=mcfg.preflight_camera_s)

    def launch_survey(self, *, preflight: bool = False) -> None:
        """Plan and fly the survey. With `preflight` (the console) a failed preflight check refuses
        the launch (MissionConflict naming every failed check); headless runs launch at t=0, before
        the vehicle is heard, and the link waits for it."""
        with self._lock:
            self.check_released("launch a survey")
            if self.phase not in ("idle",):
                raise MissionConflict(f"cannot launch a survey in phase {self.phase!r}")
            if preflight:
                failed = health.failed_checks(self.preflight())
                if failed:
                    self._event("warning", "mission", f"launch refused by the preflight checks: {failed}")
                    raise MissionConflict(f"preflight failed: {failed}")
            plan = self.uav.fly_survey(self.site.area, self.site.uav_start)
            self._launch_t = self.t
            self._survey_span = [self.t, None]
            self._set_phase("survey")
            self._event("info", "mission", f"survey launched: {plan.n_lanes} lanes, "
                                           f"{plan.length_m:.1f} m, about {plan.duration_s:.0f} s")

    def why_not_resume(self) -> str | None:
        """Why `resume_survey` would refuse now (None: it would succeed): the console offers
        Resume exactly when this is None."""
        with self._lock:
            if self.estopped:
                return "the emergency stop is engaged (release it first)"
            if self.phase not in ("survey", "failed") or self.crashed or self.plan is None:
                return f"no interrupted survey to resume (mission {self.phase!r}, link {self.link.phase!r})"
            return self.link.why_not_continue()

    def resume_survey(self) -> None:
        """Fly an interrupted survey on (PX4 returned the UAV, the operator held it, or a pilot took
        it): its readings and obstacle map are kept. MissionConflict naming why when it cannot."""
        with self._lock:
            self.check_released("resume the survey")
            why = self.why_not_resume()
            if why is not None:
                raise MissionConflict(f"cannot resume the survey: {why}")
            try:
                self.link.continue_survey()
            except Refused as exc:
                raise MissionConflict(f"cannot resume the survey: {exc}") from None
            self.backend.cameras.start()
            self._survey_span[1] = None  # the survey's timer runs on
            self._set_phase("survey")
            self.last_error = ""
            self._event("info", "mission", f"survey resumed by the operator at lane {self.link.lane}")

    def _end_survey(self) -> None:
        self.backend.cameras.stop()
        if self.link.phase == "interrupted":
            ev = next((e for e in reversed(self.link.events) if e["type"] == "survey_interrupted"), {})
            self._set_phase("failed")
            self._error(f"survey interrupted ({ev.get('reason', 'unknown')}, {ev.get('mode', '?')}) at lane "
                        f"{ev.get('lane', '?')}: resume it (readings kept) or reset")
            return
        if self.link.phase != "done":
            self._set_phase("aborted" if self.link.phase == "aborted" else "failed")
            self._error(f"survey ended in phase {self.link.phase}")
            return
        missing = []
        for mid, name in self._ids.items():
            try:
                self._result(mid)
            except NotLocalized as exc:
                missing.append(f"{name} (marker {mid}): {exc.reason}")
        if missing:
            self._set_phase("failed")
            self._error("survey done but not every UGV was localized: " + "; ".join(missing))
            return
        self._set_phase("map_initialised")
        self._event("info", "mission", "every UGV localized: merged map initialised")

    def _result(self, marker_id: int):
        if self.localizer is None:
            raise NotLocalized(marker_id, f"marker {marker_id} never seen: no colour frame was processed")
        return self.localizer.result(marker_id)

    def start_exploration(self) -> None:
        with self._lock:
            self.check_released("start the exploration")
            if self.phase != "map_initialised":
                raise MissionConflict(f"exploration needs an initialised map (phase is {self.phase!r})")
            estimates = {self._ids[m]: e.T_map_base for m, e in self.localizer.results().items()}
            cloud = self.obstacles.cloud() if self.config.mission.uav_obstacles else None
            self.fleet = Fleet(self.config, self.backend.ugvs, estimates, uav_obstacles=cloud,
                               area=self.site.area, t0=self.t)
            self._explore_t0 = self.t
            self._explore_span = [self.t, None]
            self._set_phase("exploration")
            n = 0 if cloud is None else len(cloud)
            self._event("info", "mission", f"exploration started with {len(estimates)} UGVs; "
                                           f"{n} UAV obstacle points in every costmap")

    def _explore(self, now: float) -> None:
        fleet = self.fleet
        fleet.on_readings()
        fleet.step(now)
        for level, message in fleet.events:
            self._event(level, "exploration", message)
        fleet.events.clear()
        if fleet.done:
            self._set_phase("done")
            self._event("info", "mission", "mission complete")
        elif now - self._explore_t0 > self.config.mission.exploration_timeout_s:
            fleet.halt()
            self._set_phase("done")
            self._event("warning", "mission", f"exploration stopped after {self.config.mission.exploration_timeout_s:.0f} s "
                                              "with frontiers left")

    def abort(self) -> None:
        """Stop every vehicle: the UAV lands where it is, every UGV stops."""
        with self._lock:
            if self.phase in ("done", "aborted", "failed", "idle"):
                return
            self._stop_vehicles()
            self.backend.cameras.stop()
            self._set_phase("aborted")
            self._event("warning", "mission", "aborted by the operator")

    def emergency_stop(self) -> None:
        """Stop everything now and hold it: every UGV braked and its goal cancelled, the UAV
        landed, a running mission aborted; from then on every step stops every UGV again, and
        no command moves anything until `release_stop`."""
        with self._lock:
            first = not self.estopped
            self.estopped = True
            self._stop_vehicles()
            self.backend.cameras.stop()
            if self.phase in ("survey", "map_initialised", "exploration"):
                self._set_phase("aborted")
            self._update_alarms(self.t)
            if first:
                self._event("error", "mission", "EMERGENCY STOP engaged: every vehicle stopped and held")

    def release_stop(self) -> None:
        """Release the emergency stop; the vehicles stay at rest until the operator starts anew."""
        with self._lock:
            if self.estopped:
                self.estopped = False
                self._event("warning", "mission", "emergency stop released: vehicles at rest; reset to start anew")
                self._update_alarms(self.t)
                if self.phase == "idle":
                    self.backend.cameras.start()  # the stop switched it off; the preflight needs it again

    def guided(self, action: str) -> int:
        """The operator's Hold, Return or Land for the flying UAV (app/mavlink/link.py `guided`).
        A survey in flight is interrupted: Hold keeps it resumable in the air, Return and Land end
        it as interrupted (resumable once landed). Returns the ticket of the vehicle's answer
        (`self.link.guided_answer`). MissionConflict when the UAV is not flying, or (Hold, Return)
        while the emergency stop holds every vehicle."""
        with self._lock:
            if action != "land":
                self.check_released(f"{action} the UAV")
            try:
                ticket = self.link.guided(action)
            except Refused as exc:
                raise MissionConflict(f"cannot {action}: {exc}") from None
            self._event("warning", "mission", f"operator: UAV {action}")
            return ticket

    def set_params(self, changes: dict[str, dict]) -> Config:
        """Change live parameters; all-or-nothing (ParamError names the first bad value)."""
        with self._lock:
            for section in changes:
                if section not in LIVE_SECTIONS:
                    # the keys, not the values: a refused section may hold a secret
                    keys = sorted(changes[section]) if isinstance(changes[section], dict) else changes[section]
                    raise ParamError(section, keys, "not a live section; live: " + ", ".join(LIVE_SECTIONS))
            new = self.config.with_changes(changes)
            if "obstacles" in changes:
                self.obstacles.set_params(changes["obstacles"])
            if self.fleet is not None:
                self.fleet.set_config(new)
            self.config = new
            self._event("info", "params", f"parameters changed: {changes}")
            return new

    # --- phases, timers, alarms ------------------------------------------------------------------

    def _set_phase(self, phase: str) -> None:
        """Every phase change goes here: the timer of the phase left stops at this instant."""
        if phase == self.phase:
            return
        if self.phase == "survey":
            self._survey_span[1] = self.t
        if self.phase == "exploration":
            self._explore_span[1] = self.t
        self._ended_t = self.t if phase in ("done", "aborted", "failed") else None  # a resume runs on
        self.phase = phase

    @staticmethod
    def _span_s(span: list[float | None], now: float) -> float | None:
        start, end = span
        return None if start is None else round((now if end is None else end) - start, 3)

    def timers(self) -> dict[str, float | None]:
        """Simulated seconds of the survey and of the exploration, each frozen when its phase ended."""
        with self._lock:
            return {"survey_s": self._span_s(self._survey_span, self.t),
                    "exploration_s": self._span_s(self._explore_span, self.t)}

    @property
    def exploration_end_t(self) -> float | None:
        """Mission time [s] the exploration ended (None while it runs or before it began)."""
        return self._explore_span[1]

    def mission_time_s(self) -> float | None:
        """Simulated seconds since the launch (None before it), frozen when the mission ended."""
        if self._launch_t is None:
            return None
        return round((self.t if self._ended_t is None else self._ended_t) - self._launch_t, 3)

    def _update_alarms(self, now: float) -> None:
        """Raise the alarms whose cause is active, clear the others; each change is an event."""
        want = health.wanted_alarms(self.link.telemetry, now_s=now, estopped=self.estopped, fleet=self.fleet)
        if self.link.trust_warning:
            want["link_untrusted"] = ("warning", self.link.trust_warning)
        if self.recording_warning:
            want["recording_stopped"] = ("warning", self.recording_warning)
        for aid in [a for a in self._alarms if a not in want]:
            gone = self._alarms.pop(aid)
            self._event("info", "alarm", f"cleared: {gone.text}")
        for aid, (severity, text) in want.items():
            old = self._alarms.get(aid)
            if old is None or old.severity != severity:
                self._event("error" if severity == "critical" else "warning", "alarm", text)
            self._alarms[aid] = health.Alarm(aid, severity, text, now if old is None else old.since_s)

    def alarms(self) -> list[health.Alarm]:
        """The active alarms, oldest first."""
        with self._lock:
            return sorted(self._alarms.values(), key=lambda a: a.since_s)

    def obstacle_split(self) -> tuple[tuple, tuple]:
        """(obstacle clusters, wall clusters) of the obstacle store: a cluster on the surveyed
        area's boundary is a base of the arena's walls (`mission.wall_margin_m`)."""
        with self._lock:
            version = self._obstacle_version
            if self._walls_cache is None or self._walls_cache[0] != version:
                margin = self.config.mission.wall_margin_m
                obstacles, walls = [], []
                for c in self.obstacles.clusters():
                    (walls if health.is_wall(c, self.site.area, margin, self.tall) else obstacles).append(c)
                self._walls_cache = (version, tuple(obstacles), tuple(walls))
            return self._walls_cache[1], self._walls_cache[2]

    def obstacle_cloud_without_walls(self) -> np.ndarray:
        """The obstacle cloud without the points on the surveyed area's boundary (the walls)."""
        with self._lock:
            cloud = self.obstacles.cloud()
            return cloud[~health.wall_mask(cloud[:, :2], self.site.area, self.config.mission.wall_margin_m, self.tall)] \
                if len(cloud) else cloud

    # --- events -------------------------------------------------------------------------------

    def _event(self, level: Level, source: str, message: str) -> None:
        self._events.append(MissionEvent(len(self._events), round(self.t, 3), level, source, message,
                                         round(time.time(), 3)))
        log.log(logging.WARNING if level == "warning" else logging.ERROR if level == "error" else logging.INFO,
                "[%s t=%.2f] %s", source, self.t, message)

    def _error(self, message: str) -> None:
        self.last_error = message
        self._event("error", "mission", message)

    def _link_event(self, ev: dict) -> None:
        kind = ev.get("event", ev.get("type", "link"))
        level = "warning" if any(w in str(kind) for w in ("lost", "reject", "failsafe", "abort")) else "info"
        detail = ", ".join(f"{k}={v}" for k, v in ev.items() if k not in ("event", "type", "t"))
        self._event(level, "uav_link", f"{kind}" + (f" ({detail})" if detail else ""))

    def events(self, since: int = 0) -> list[MissionEvent]:
        with self._lock:
            return list(self._events[since:])

    # --- what it knows ------------------------------------------------------------------------

    def ugv_estimates(self) -> dict[str, tuple[float, float, float]]:
        """Estimated initial pose per localized UGV: (x [m], y [m], yaw [rad]) in map."""
        if self.localizer is None:
            return {}
        return {self._ids[m]: (e.x, e.y, e.yaw) for m, e in self.localizer.results().items()}

    def ugv_estimate_details(self) -> dict:
        """UGV name -> its UgvPoseEstimate (pipeline/localization.py: pose, covariance, readings)."""
        if self.localizer is None:
            return {}
        return {self._ids[m]: e for m, e in self.localizer.results().items()}

    @property
    def obstacle_version(self) -> int:
        """Counts the depth frames fused so far (the cloud changes with it)."""
        return self._obstacle_version

    def localization_status(self, marker_id: int) -> tuple[int, str, str]:
        """(readings, state, reason) of one UGV's estimate."""
        if self.localizer is None:
            return 0, "never_seen", f"marker {marker_id} never seen: no colour frame was processed"
        st = self.localizer.status(marker_id)
        return st.readings, st.state, st.reason

    def status(self) -> MissionStatus:
        with self._lock:
            tel = self.link.telemetry
            est = self.ugv_estimates()
            ugvs = []
            for u in self.site.ugvs:
                readings, state, _ = self.localization_status(u.marker_id)
                e = est.get(u.name)
                ugvs.append(UgvStatus(u.name, u.marker_id, None if e is None else (e[0], e[1], math.degrees(e[2])),
                                      readings, state))
            uav = UavStatus(tel.mode, tel.armed, tel.landed_state, _finite(tel.battery_pct), _finite(tel.altitude_m),
                            tuple(_finite(v) for v in tel.position_enu), tel.link_up,
                            self.link.phase in ("interrupted_wait", "interrupted"),
                            _rounded(tel.heading_deg, 1), _rounded(tel.ground_speed_mps, 3))
            lost = () if self.fleet is None else tuple(a.name for a in self.fleet.agents.values() if not a.active)
            obstacles, walls = self.obstacle_split()
            lanes = None if self.plan is None else self.plan.n_lanes
            lane = self.link.progress.lane
            lane = None if lanes is None or lane < 0 else lane + 1  # 1-based, None on the climb and the way home
            return MissionStatus(self.phase, self.progress(), round(self.t, 3), uav, tuple(ugvs),
                                 len(obstacles), self.last_error, self.site.name, lost,
                                 self.estopped, wall_cluster_count=len(walls),
                                 mission_time_s=self.mission_time_s(), timers=self.timers(),
                                 alarms=tuple(a.as_dict() for a in self.alarms()),
                                 preflight=tuple(c.as_dict() for c in self.preflight()),
                                 resume_available=self.why_not_resume() is None,
                                 survey_progress=self.survey_progress(),
                                 exploration_progress=self.exploration_progress(),
                                 survey_lane=lane, survey_lanes=lanes, launch_t_s=self._launch_t)

    def _grown(self, key: str, value: float) -> float:
        """The largest `value` seen for this bar: a Hold's drift or a resumed leg never runs it back."""
        self._progress_max[key] = max(self._progress_max[key], min(max(value, 0.0), 1.0))
        return self._progress_max[key]

    def survey_progress(self) -> float | None:
        """0..1 of the planned survey path flown (lanes and waypoints passed, the current leg
        along it), None before a launch; 1 once the link says the survey is complete."""
        with self._lock:
            if self.plan is None:
                return None
            p = self.link.progress
            return self._grown("survey", 1.0 if p.phase == "done" else p.fraction)

    def exploration_progress(self) -> float | None:
        """0..1 of the surveyed area the merged map knows (free or occupied), None before the
        exploration started; never less than it was."""
        with self._lock:
            if self.fleet is None:
                return None
            return self._grown("exploration", self.fleet.known_fraction())

    def progress(self) -> float:
        """0..1 of the current phase (status.progress): the survey's or the exploration's own bar."""
        if self.phase == "survey":
            return self.survey_progress() or 0.0
        if self.phase == "exploration":
            return self.exploration_progress() or 0.0
        if self.phase in ("map_initialised", "done"):
            return 1.0
        return 0.0

    def T_map_uav(self) -> np.ndarray:
        """The UAV's pose as the vehicle estimates it (the take-off point before it is heard)."""
        return self.uav.pose(self.site.uav_start)

    def uav_path(self) -> np.ndarray:
        """(N, 3) [m] the flown path in map, from the vehicle's estimate."""
        return self.uav.path()

    def timing(self) -> dict[str, float | None]:
        """Processing rates of this run [frames/s of wall time] (the report's `timing`)."""
        rates = {k: (round(n / w, 2) if w > 0 else None) for k, (n, w) in self._wall.items()}
        return {"aruco_hz": rates["aruco"], "pointcloud_hz": rates["pointcloud"]}

    def obstacle_cloud(self) -> np.ndarray:
        with self._lock:
            return self.obstacles.cloud()

    def snapshot(self) -> dict:
        """What the 3D view and the recording draw: the mission's own estimates only."""
        with self._lock:
            fleet = self.fleet
            return {"T_map_uav": self.T_map_uav(), "uav_path": self.uav_path(),
                    "ugv_estimate": self.ugv_estimates(),
                    "obstacle_cloud": self.obstacles.cloud(), "obstacle_version": self._obstacle_version,
                    "merged_map": self.merged_map(),
                    "map_version": 0 if fleet is None else fleet.map_version,
                    "frontiers": np.zeros((0, 2)) if fleet is None else fleet.frontiers,
                    "paths": {} if fleet is None else {n: a.nav.path_xy for n, a in fleet.agents.items()},
                    "ugv_pose_estimate_live": {} if fleet is None else {n: a.pose() for n, a in fleet.agents.items()},
                    "raw_cloud": None if self.last_segmentation is None else self.last_segmentation.points}

    def merged_map(self):
        """(GridMap, int8 data) of the merged map in nav_msgs conventions, or None before its first merge."""
        with self._lock:
            return None if self.fleet is None else self.fleet.merged_with_origin()

    def survey_summary(self) -> dict | None:
        """The flown survey (the report's `survey`), or None before one was launched."""
        summary = self.uav.survey_summary()
        return None if summary is None else {**summary, "frames_unplaced": self.frames_unplaced}


def _frame_seed(seed: int, k: int) -> int:
    """The RANSAC seed of the mission's k-th depth frame: a run repeats, frames differ."""
    return (seed * 1_000_003 + k) % 2 ** 31


def _finite(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _rounded(v, digits: int) -> float | None:
    v = _finite(v)
    return None if v is None else round(v, digits)
