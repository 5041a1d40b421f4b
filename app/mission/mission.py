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

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from app.interfaces import Backend, ColorImage, DepthImage, UgvRefused
from app.config import Config
from app.mavlink.link import Refused, UavLink
from app.mavlink.transport import mavlink2 as mav
from app.mission.uav import UavAgent
from app.mission.events import (RUNNING, BatteryPlan, Check, Level, MissionEvent, MissionStatus, Phase, RelookStatus,
                                Timers, UavStatus, UgvStatus, WatchStatus)
from app.mission.fleet import Fleet
from app.mission.relook import Relooks, ShortUgv
from app.mission.watch import Watch
from app.mission import health, sorties
from app.mission.timers import PhaseTimers
from app.mission.views import FleetFigures, GuidedHandle, MapImage, MissionFindings, MissionGlance, MissionSnapshot, UgvLocalization
from app.site import UGV_TOP_RADIUS_M
from pipeline import obstacles as obst
from pipeline.mount_calibration import FloorTilts, MountTilt, calibrated_mount
from pipeline.localization import NotLocalized, UgvPoseEstimate, make_estimator
from pipeline.localization import _Estimator as UgvPoseEstimator  # make_estimator's return type
from pipeline.markers import FrameDetections, MarkerDetector
from pipeline.obstacle_map import ObstacleMapper, TallStructures
from pipeline.obstacles import ObstacleCluster, ObstacleResult
from pipeline.params import ParamError
from pipeline.survey import SurveyPlan
from pipeline.segmentation import LatestDepth

log = logging.getLogger(__name__)

LIVE_SECTIONS = ("obstacles", "costmap", "planning", "exploration")  # applied to the running mission
# Open3D's RANSAC draws from one process-wide generator, seeded per frame by each consumer (the
# mission's depth frames here, the live preview in app/viz/layers.py): held from the seed to the
# result, so that no other thread draws in between and a mission repeats whatever the preview does
OPEN3D_RANDOM = threading.Lock()
Frame = TypeVar("Frame", ColorImage, DepthImage)
Clusters = tuple[ObstacleCluster, ...]


class MissionConflict(Exception):
    """A command that the current phase does not allow (the API answers 409)."""


class GaveUp(Exception):
    """Not a fault: a headless mission ends here for the reason given (a wait nobody will end, a
    refusal); `Mission.crash` shows it as it is, not as an internal error."""


def refuse_while_stopped(estopped: bool, what: str) -> None:
    """MissionConflict while the emergency stop is engaged (`what` is the refused action)."""
    if estopped:
        raise MissionConflict(f"cannot {what}: the emergency stop is engaged (release it first)")


class Mission:
    """One mission on one backend. Public methods are thread-safe.

    Commands change it; `status`, `snapshot`, `findings` and `events` are what every other layer
    reads of it (app/mission/events.py, app/mission/views.py). `config` (the parameters in force,
    replaced by `set_params`), `site` and `seed` are its given setup."""

    def __init__(self, config: Config, backend: Backend, *, advisories: health.Advisories | None = None,
                 drain: sorties.DrainLog | None = None):
        """`advisories`: alarms that what runs beside the mission raises (the console's recordings);
        `drain`: the battery drain measured in earlier flights of this vehicle (the console's)."""
        self._lock = threading.RLock()
        self.config = config
        self.site = backend.site
        self.seed = backend.seed
        self._backend = backend
        self._uav = UavAgent(config, backend.mavlink(), backend.cameras, on_event=self._link_event)
        self._relooks = Relooks(config.relook, self.site, config.uav, self._uav.camera_fovs())
        self._sorties = sorties.Sorties(config, self._uav.link, drain or sorties.DrainLog(), fly=self._fly_survey,
                                        event=lambda level, message: self._event(level, "mission", message))
        self._site_plan = self._uav.plan_survey(self.site.area, self.site.uav_start)  # what a launch flies
        # the watch during the exploration (uav.watch, app/mission/watch.py): None when off
        self._watch = Watch(config.uav, self._uav.camera_fovs()[0], self.site.area, self.site.uav_start,
                            self._site_plan.yaw_rad, self._uav.fly_watch) if config.uav.watch else None
        # the survey's last flight ends in a hover when the watch takes it on into the exploration
        self._survey_hovers = self._watch is not None and config.mission.explore
        self._watch_looking = False  # the cameras stream at full rate for the look under way
        self._hints: tuple[tuple[float, float], tuple[str, ...]] | None = None  # (key, hints) of the last status
        self._ids = self.site.marker_ids
        # the colour camera's calibration comes with its frames (camera_info): built on the first
        self._detector: MarkerDetector | None = None
        self._localizer: UgvPoseEstimator | None = None
        self._obstacles = ObstacleMapper(config.obstacles)
        self._tall = TallStructures()  # where the UAV saw walls: their bases are not obstacles
        self._fleet: Fleet | None = None
        self._ending: tuple[Level, str] | None = None  # the exploration's end, said once the watching UAV landed
        self._progress_max = {"survey": 0.0, "exploration": 0.0, "relook": 0.0}  # each bar only ever grows (issue 22, 9)
        self._phase: Phase = "idle"
        self._last_error = ""
        self._crashed = False  # a step raised: only the world and the link move on (see crash)
        # the emergency stop is engaged: every UGV is stopped on every step and no command moves
        # anything; set at once from any thread (emergency_stop(now=True)), cleared under the lock (release_stop)
        self._estopped = False
        self._estop_said = False  # "EMERGENCY STOP engaged" logged for this engagement
        self._events: list[MissionEvent] = []
        self._frames_unplaced = 0  # depth frames no pose history could place
        self._frames_low = 0  # frames captured below half the survey height (take-off, landing)
        self._last_segmentation: ObstacleResult | None = None
        # the newest processed frames: the segmentation preview (app/viz/layers.py), the camera panel
        # (app/web/camera.py), the recording's images (app/export/records.py)
        self._latest_color: tuple[ColorImage, FrameDetections] | None = None
        self._latest_depth: LatestDepth | None = None  # the last depth frame placed in the map, segmented
        self._latest_depth_image: DepthImage | None = None  # the last one taken in, placed or not
        self._depth_frames = 0  # depth frames taken in for processing (each one's RANSAC seed)
        self._segmented_points = 0  # obstacle points over every processed depth frame
        self._wall: dict[str, list[float]] = {"aruco": [0, 0.0], "pointcloud": [0, 0.0]}
        self._obstacle_version = 0
        self._floor = FloorTilts()  # the depth frames' floor, for the mount's self-calibration
        self._mount_tilt: MountTilt | None = None  # the tilt taken out at the survey's end
        self._timers = PhaseTimers()
        self._alarms = health.Alarms(self._event)
        self._advisories = advisories or health.Advisories()
        # the obstacle store's cloud and its split into obstacles and walls, for one obstacle version
        self._cloud_cache: tuple[int, np.ndarray, np.ndarray] | None = None  # (version, cloud, without walls)
        self._walls_cache: tuple[int, Clusters, Clusters, Clusters] | None = None  # (version, all, obstacles, walls)
        # The camera streams from the start, as a powered camera does, so that the preflight sees
        # its frames arrive; they are processed during the survey only.
        self._stream_cameras(survey=False)
        self._event("info", "mission", f"site {self.site.name} loaded (seed {self.seed})")

    def _stream_cameras(self, *, survey: bool) -> None:
        """Start the cameras: at their configured rate for a survey; otherwise (idle, nothing
        processes them) one frame of each kind per half `mission.preflight_camera_s`, all the
        preflight's camera check needs, so that a camera that dies still fails it in time."""
        cameras = self._backend.cameras
        cameras.idle(None if survey else self.config.mission.preflight_camera_s / 2)
        cameras.start()

    @property
    def _link(self) -> UavLink:
        return self._uav.link

    @property
    def _t(self) -> float:
        """Mission time [s] (the backend's clock)."""
        return self._backend.clock.now()

    # --- each tick ------------------------------------------------------------------------------

    def step(self) -> None:
        """Let the backend move on by one tick, then handle what arrived."""
        with self._lock:
            if self._estopped:  # held on every tick, whatever else commands the robots
                self._stop_ugvs()
            self._backend.step()
            now = self._t
            self._uav.update(now)
            for ev in self._backend.poll_events():
                self._event(ev.level, ev.source, ev.message)
            self._update_alarms(now)
            if self._crashed:
                return
            color, depth = self._uav.frames(now)
            for frame in color:
                self._timed("aruco", self._process_color, frame, now)
            for image in depth:
                self._timed("pointcloud", self._process_depth, image, now)
            if self._phase == "survey":
                self._sorties.update(now)
                if self._link.done or self._link.phase == "hover":  # a hover only ends a flight that asked for it
                    self._end_survey()
            elif self._phase == "exploration":
                self._explore(now)
            elif self._watch is not None and self._watch.flying:
                # before the exploration: the survey's hover, battery permitting; stopped (abort,
                # emergency stop, a failed survey): its landing, for the report
                self._keep_watch(now)
            self._uav.record_path(now)

    def crash(self, exc: BaseException) -> None:
        """A step raised, or (`GaveUp`) a cause the mission knows ended it (a refusal, a time limit,
        a wait nobody ends): the mission fails with the error shown, the UGVs stop, the UAV lands.
        The backend and the ground link keep running (heartbeats, the landing); Reset starts anew."""
        with self._lock:
            if isinstance(exc, GaveUp):  # a cause the mission knows: said in one line, the mission not broken
                message = str(exc)
                log.error("mission failed: %s", message)
            else:
                self._crashed = True
                message = f"internal error in phase {self._phase}: {type(exc).__name__}: {exc}"
                log.error("mission step failed", exc_info=exc)
            self._stop_vehicles()
            self._set_phase("failed")
            self._error(message)

    def _stop_vehicles(self) -> None:
        """Every UGV braked with its goal cancelled (the fleet's and the backend's own stop, each
        robot on its own so that one failure leaves none moving), and the UAV landed."""
        if self._fleet is not None:
            try:
                self._fleet.halt()
            except Exception:
                log.exception("halting the fleet failed")
        self._stop_ugvs()
        if not self._link.done:
            self._link.abort()

    def _stop_ugvs(self) -> None:
        for ugv in self._backend.ugvs.values():
            try:
                ugv.stop()
            except Exception:  # one robot's failure must not keep the others moving
                log.exception("stopping %s failed", ugv.name)

    def _timed(self, kind: str, process: Callable[[Frame, float], None], frame: Frame, now: float) -> None:
        if self._phase == "exploration" and kind == "aruco" and self._watch is not None and self._watch.looking:
            process = self._process_sighting  # type: ignore[assignment]  # a look's colour frames: fixes
        elif self._phase != "survey":
            return  # the camera streams in every phase; the survey's frames (and the watch's looks) are the ones used
        if not self._uav.high_enough():
            self._frames_low += 1
            return
        t0 = time.perf_counter()
        process(frame, now)
        counter = self._wall[kind]
        counter[0] += 1
        counter[1] += time.perf_counter() - t0

    def _localization_for(self, frame: ColorImage) -> tuple[MarkerDetector, UgvPoseEstimator]:
        if self._detector is None or not np.array_equal(self._detector.K, frame.K):
            self._detector = MarkerDetector(self.config.localization, frame.K, frame.dist_coeffs, expected_ids=self._ids)
        if self._localizer is None:
            self._localizer = make_estimator(self.config.localization, frame.T_uav_camera, self._ids)
        return self._detector, self._localizer

    def _process_color(self, frame: ColorImage, now: float) -> None:
        detector, localizer = self._localization_for(frame)
        dets = detector.detect(frame.image)
        for mid in dets.duplicate_ids:
            self._event("warning", "localization", f"marker id {mid} seen more than once in one frame: not used")
        stamp = self._uav.vehicle_time(frame.stamp_s)
        self._latest_color = (frame, dets)
        poses = self._uav.poses_for(stamp)
        opened = localizer.add(dets, stamp_s=stamp, now_s=now, poses=poses)
        try:  # where this frame looked: a marker never seen is looked for where no frame did
            self._relooks.saw(poses.at(stamp) @ frame.T_uav_camera, frame.K, frame.image.shape[1], frame.image.shape[0])
        except LookupError:
            pass  # no pose for it: the localizer counted it too
        for mid in opened:
            est = localizer.result(mid)
            self._event("info", "localization",
                        f"{self._ids[mid]} localized: x={est.x:.3f} m, y={est.y:.3f} m, "
                        f"yaw={math.degrees(est.yaw):.1f} deg from {est.readings} readings")

    def _process_sighting(self, frame: ColorImage, now: float) -> None:
        """A colour frame of a watch look: each UGV marker in it is a single-frame pose of that UGV
        at the frame's capture, placed through the UAV's pose then (the survey's pose history and
        the localizer's mount, self-calibrated or not), fused by the fleet."""
        detector, localizer = self._localization_for(frame)
        dets = detector.detect(frame.image)
        self._latest_color = (frame, dets)
        stamp = self._uav.vehicle_time(frame.stamp_s)
        try:
            T_map_camera = self._uav.poses_for(stamp).at(stamp) @ localizer.T_uav_camera
        except LookupError:
            self._frames_unplaced += 1
            return
        watch, fleet = self._watch, self._fleet
        assert watch is not None and fleet is not None  # a look flies only in the exploration
        names = {mid: name for mid, name in self._ids.items() if name in fleet.agents}
        # the fleet's clock is the UGVs' (the camera host's in every backend): the capture stamp as taken
        for name, fix in watch.sightings(dets, T_map_camera, float(frame.stamp_s), names=names,
                                         estimates=self._estimates(), localization=self.config.localization):
            outcome = fleet.on_sighting(name, fix)
            self._event("info" if outcome.accepted else "warning", "watch", watch.fixed(name, fix, outcome))

    def _estimates(self) -> dict[int, UgvPoseEstimate]:
        return {} if self._localizer is None else self._localizer.results()

    def _T_map_uav(self) -> np.ndarray:
        """The UAV's pose as the vehicle estimates it (the take-off point before it is heard)."""
        return self._uav.pose(self.site.uav_start)

    def _merged_map(self) -> MapImage | None:
        return None if self._fleet is None else self._fleet.merged_with_origin()

    def _ugv_footprints(self) -> list[obst.UgvFootprint]:
        return [obst.UgvFootprint(self._ids[mid], est.x, est.y, UGV_TOP_RADIUS_M)
                for mid, est in self._estimates().items()]

    def _process_depth(self, frame: DepthImage, now: float) -> None:
        self._latest_depth_image = frame
        self._depth_frames += 1
        stamp = self._uav.vehicle_time(frame.stamp_s)
        mount = frame.T_uav_camera if self._mount_tilt is None else calibrated_mount(frame.T_uav_camera, self._mount_tilt)
        f = obst.DepthFrame(frame.depth, frame.K, mount, stamp)
        try:
            ugvs = tuple(self._ugv_footprints())
            with OPEN3D_RANDOM:
                result = self._obstacles.process(f, self._uav.poses_for(stamp), now_s=now, ugvs=ugvs,
                                                 seed=_frame_seed(self.seed, self._depth_frames))
        except obst.NoPose as exc:
            self._frames_unplaced += 1
            log.debug("depth frame at %.2f s not placed: %s", stamp, exc)
            return
        self._tall.add(result.layers.above_cap, self._obstacles.params.max_height_m)
        if result.ground_plane is not None:
            self._floor.add(result.T_map_camera @ np.linalg.inv(f.T_uav_camera), result.ground_plane,
                            camera_z_m=float(result.T_map_camera[2, 3]))
        self._last_segmentation = result  # the current frame's obstacle points (the console's raw cloud)
        self._segmented_points += len(result.points)
        self._obstacle_version += 1
        self._latest_depth = LatestDepth(f, result, ugvs, self._obstacles.params, now, self._obstacle_version)

    # --- commands -----------------------------------------------------------------------------

    def _preflight(self) -> list[Check]:
        """The checks a launch needs (battery, link, estimate, camera, commands), from what the backends report."""
        mcfg = self.config.mission
        checks = health.preflight(self._link.telemetry, now_s=self._t, min_battery_pct=mcfg.min_launch_battery_pct,
                                  link_timeout_s=self.config.mavlink.heartbeat_timeout_s,
                                  frames_seen_s=self._uav.frames_seen(), camera_timeout_s=mcfg.preflight_camera_s,
                                  commands=self._commands(wait=False))
        endurance = sorties.preflight_check(self._site_plan, self._endurance(), self._sorties.split_cached)
        return checks[:1] + [endurance] + checks[1:]

    def _commands(self, *, wait: bool) -> dict[str, str | None]:
        """Per UGV, why it could not be commanded (None: it can), from its backend (Ugv.check_commands)."""
        out: dict[str, str | None] = {}
        for name, ugv in self._backend.ugvs.items():
            try:
                ugv.check_commands(wait=wait)
                out[name] = None
            except UgvRefused as exc:
                out[name] = str(exc)
        return out

    def _endurance(self) -> sorties.Endurance | None:
        return sorties.endurance(self._link, self.config, self._sorties.log)

    def _battery_plan(self) -> BatteryPlan | None:
        """The status's battery plan, with the hints that would make the survey fit one battery
        (re-planned only when the plan or the full pack's endurance changes)."""
        plan = self._uav.plan or self._site_plan
        e = self._endurance()
        key = (plan.duration_s, -1.0 if e is None or e.full_s is None else round(e.full_s))
        if self._hints is None or self._hints[0] != key:
            self._hints = (key, sorties.hints(self.config, self.site.area, self.site.uav_start,
                                              self._uav.camera_fovs(), plan, e))
        return self._sorties.status(survey_plan=plan, hints=self._hints[1])

    def launch_survey(self, *, preflight: bool = False) -> None:
        """Plan and fly the survey. With `preflight` (the console) a failed preflight check refuses
        the launch (MissionConflict naming every failed check); headless runs launch at t=0, before
        the vehicle is heard, and the link waits for it, but a UGV that could not be commanded
        refuses the launch (UgvRefused) once its backend's time-out to be heard has passed: the
        exploration would refuse it after the whole survey."""
        with self._lock:
            refuse_while_stopped(self._estopped, "launch a survey")
            if self._phase not in ("idle",):
                raise MissionConflict(f"cannot launch a survey in phase {self._phase!r}")
            if preflight:
                failed = health.failed_checks(self._preflight())
                if failed:
                    self._event("warning", "mission", f"launch refused by the preflight checks: {failed}")
                    raise MissionConflict(f"preflight failed: {failed}")
            else:
                refused = [why for why in self._commands(wait=True).values() if why is not None]
                if refused:
                    raise UgvRefused("; ".join(refused))
            self._stream_cameras(survey=True)
            plan = self._site_plan
            self._uav.fly_survey(plan)
            self._sorties.attended = preflight  # an operator at the console confirms each battery swap
            self._sorties.launch(plan, self._t)
            self._timers.began("survey", self._t)
            self._set_phase("survey")
            self._event("info", "mission", f"survey launched: {plan.n_lanes} lanes, "
                                           f"{plan.length_m:.1f} m, about {plan.duration_s:.0f} s")

    def _why_not_resume(self) -> str | None:
        """Why `resume_survey` would refuse now (None: it would succeed): the console offers
        Resume exactly when this is None."""
        if self._estopped:
            return "the emergency stop is engaged (release it first)"
        if self._phase not in ("survey", "failed") or self._crashed or self._uav.plan is None:
            return f"no interrupted survey to resume (mission {self._phase!r}, link {self._link.phase!r})"
        return self._link.why_not_continue()

    def resume_survey(self, *, battery_swapped: bool = False) -> None:
        """Fly an interrupted survey on (PX4 returned the UAV, the operator held it, or a pilot took
        it): its readings and obstacle map are kept. With `battery_swapped`, the operator says the
        battery was swapped between two sorties: the next one takes off. MissionConflict naming why
        when it cannot."""
        with self._lock:
            if battery_swapped:
                self._confirm_swap()
                return
            refuse_while_stopped(self._estopped, "resume the survey")
            why = self._why_not_resume()
            if why is not None:
                raise MissionConflict(f"cannot resume the survey: {why}")
            try:
                self._link.continue_survey()
            except Refused as exc:
                raise MissionConflict(f"cannot resume the survey: {exc}") from None
            self._stream_cameras(survey=True)
            self._timers.resumed("survey")
            self._set_phase("survey")
            self._last_error = ""
            self._event("info", "mission", f"survey resumed by the operator at lane {self._link.lane}")

    def _confirm_swap(self) -> None:
        """The next sortie after the operator's battery swap; MissionConflict naming why when no
        swap is awaited or the charge the vehicle reports is short."""
        refuse_while_stopped(self._estopped, "fly the next sortie")
        why = self._sorties.confirm_swap() if self._phase == "survey" else f"no survey flies (phase {self._phase!r})"
        if why is not None:
            raise MissionConflict(f"cannot fly the next sortie: {why}")
        self._event("info", "mission", "operator: battery swapped")

    def _fly_survey(self, flight: SurveyPlan, last: bool) -> None:
        """One flight of the survey to the link (Sorties.fly): the last one ends in a hover when
        the watch takes it on (`_survey_hovers`); the others land, for a battery swap."""
        self._uav.fly(flight, hover=last and self._survey_hovers)

    def _end_survey(self) -> None:
        if self._sorties.between():
            return  # a sortie landed: a battery swap, then the next one
        self._backend.cameras.stop()
        link = self._link
        if link.phase == "interrupted":
            ev: dict[str, Any] = next((e for e in reversed(link.events) if e["type"] == "survey_interrupted"), {})
            self._set_phase("failed")
            self._error(f"survey interrupted ({ev.get('reason', 'unknown')}, {ev.get('mode', '?')}) at lane "
                        f"{ev.get('lane', '?')}: resume it (readings kept) or reset")
            return
        if link.phase not in ("done", "hover"):
            self._set_phase("aborted" if link.phase == "aborted" else "failed")
            # the link's own reason (no heartbeat, an upload refused...), else its phase alone
            ev = next((e for e in reversed(link.events) if e["type"] == "survey_failed"), {})
            why = f": {ev['reason']} (lane {ev.get('lane', '?')}, waypoint {ev.get('waypoint', '?')})" if ev else ""
            self._error(f"survey ended in phase {link.phase}{why}")
            return
        self._self_calibrate()
        missing = []
        for mid, name in self._ids.items():
            try:
                self._result(mid)
            except NotLocalized as exc:
                missing.append(f"{name} (marker {mid}): {exc.reason}")
        if self._relooks.active is not None:
            self._relook_ended()
        if missing:
            if self._look_again():
                return
            self._set_phase("failed")
            self._error("survey done but not every UGV was localized: " + "; ".join(missing)
                        + "; " + self._relooks.said())
            if self._watch is not None and link.phase == "hover":
                self._watch.hovering(self._here())
                self._event("info", "watch", self._watch.go_home(self._t, "the survey failed") or "")
            return
        self._set_phase("map_initialised")
        self._event("info", "mission", "every UGV localized: merged map initialised")
        if self._watch is not None and link.phase == "hover":
            self._event("info", "watch", self._watch.hovering(self._here()))

    def _self_calibrate(self) -> None:
        """With `localization.self_calibrate`, the camera's tilt from the survey's floor taken out of
        every marker reading (pipeline/mount_calibration.py)."""
        p = self.config.localization
        if not p.self_calibrate or self._localizer is None or self._mount_tilt is not None:
            return  # once: the end of a re-look must not tilt the calibrated mount again
        if len(self._floor) < p.self_calibration_min_frames:
            self._event("warning", "localization", f"mount not self-calibrated: {len(self._floor)} depth frames "
                                                   f"with a floor, needs {p.self_calibration_min_frames}")
            return
        tilt = self._floor.tilt()
        self._localizer.remount(calibrated_mount(self._localizer.T_uav_camera, tilt))
        self._obstacles.moved(lambda points: self._floor.replaced(points, tilt))  # and later frames through it
        self._obstacle_version += 1
        self._mount_tilt = tilt
        self._event("info", "localization",
                    f"camera tilt self-calibrated from {tilt.frames} depth frames: roll {tilt.roll_deg:.2f} "
                    f"± {tilt.roll_sigma_deg:.2f} deg, pitch {tilt.pitch_deg:.2f} ± {tilt.pitch_sigma_deg:.2f} deg "
                    f"(yaw is not observable from the floor); every marker reading and obstacle placed again")

    def _look_again(self) -> bool:
        """Fly a re-look for the UGVs short of readings if one is allowed (app/mission/relook.py); False when not."""
        short = [ShortUgv(u.name, u.marker_id, u.readings, u.reason,
                          None if self._localizer is None else self._localizer.last_seen(u.marker_id))
                 for u in self._localization() if u.state != "localized"]
        tel = self._link.telemetry
        flight = self._relooks.next_flight(short, now_s=self._t, battery_pct=tel.battery_pct, drain_pct_s=self._drain(),
                                           here_xy=tel.position_enu[:2],
                                           battery_low=tel.battery_charge_state >= mav.MAV_BATTERY_CHARGE_STATE_LOW)
        if flight is None:
            return False
        self._uav.fly_relook(flight.plan, hover=self._survey_hovers)
        self._progress_max["relook"] = 0.0  # each re-look's bar its own
        self._event("warning", "mission", f"{flight.summary()}: {'; '.join(flight.why.values())}; "
                                          f"{flight.plan.n_lanes} lanes, about {flight.plan.duration_s:.0f} s, "
                                          f"battery {tel.battery_pct:.0f} % (about {flight.battery_needed_pct:.0f} % "
                                          f"needed) [{len(self._relooks.flights)} of {self.config.relook.max_flights}]")
        return True

    def _relook_ended(self) -> None:
        loc = self._localization()
        flight = self._relooks.ended(self._t, self._link.telemetry.battery_pct, {u.name: u.readings for u in loc},
                                     {u.name for u in loc if u.state == "localized"})
        done = len(flight.localized) == len(flight.ugvs)
        self._event("info" if done else "warning", "mission",
                    flight.summary() + (": localized" if done else ": still short"))

    def _result(self, marker_id: int) -> UgvPoseEstimate:
        if self._localizer is None:
            raise NotLocalized(marker_id, f"marker {marker_id} never seen: no colour frame was processed")
        return self._localizer.result(marker_id)

    def start_exploration(self) -> None:
        """Explore with every localized UGV from its estimated pose (needs an initialised map)."""
        with self._lock:
            refuse_while_stopped(self._estopped, "start the exploration")
            if self._phase != "map_initialised":
                raise MissionConflict(f"exploration needs an initialised map (phase is {self._phase!r})")
            estimates = {self._ids[m]: e.T_map_base for m, e in self._estimates().items()}
            cloud = self._obstacles.cloud() if self.config.mission.uav_obstacles else None
            self._fleet = Fleet(self.config, self._backend.ugvs, estimates, uav_obstacles=cloud,
                                area=self.site.area, t0=self._t)
            self._timers.began("exploration", self._t)
            self._set_phase("exploration")
            n = 0 if cloud is None else len(cloud)
            self._event("info", "mission", f"exploration started with {len(estimates)} UGVs; "
                                           f"{n} UAV obstacle points in every costmap")
            if self._watch is not None:
                tel = self._link.telemetry
                said = self._watch.begin(self._t, here_xyz=self._here(), beliefs=self._fleet.beliefs(),
                                         battery_pct=tel.battery_pct, drain_pct_s=self._drain())
                if said:
                    self._event("info", "watch", said)

    def _here(self) -> np.ndarray:
        """The UAV's estimated position (home on the floor before it is heard)."""
        p = np.asarray(self._link.telemetry.position_enu, float)
        return p if np.isfinite(p).all() else np.array([*self.site.uav_start, 0.0])

    def _drain(self) -> float:
        """The battery's drain in flight [%/s]: measured, else the nominal one (0 when neither is known)."""
        e = self._endurance()
        return 0.0 if e is None or e.drain_pct_s is None else e.drain_pct_s

    def _keep_watch(self, now: float) -> None:
        """The watch's turn (app/mission/watch.py), and the cameras at full rate only for a look;
        no beliefs outside the exploration (the survey's hover, a stop: only the battery and the
        landing are watched)."""
        watch = self._watch
        if watch is None:
            return
        tel = self._link.telemetry
        beliefs = None if self._fleet is None or self._phase != "exploration" else self._fleet.beliefs()
        message = watch.update(now, link_phase=self._link.phase, here_xyz=self._here(), beliefs=beliefs,
                               battery_pct=tel.battery_pct, drain_pct_s=self._drain(),
                               battery_low=tel.battery_charge_state >= mav.MAV_BATTERY_CHARGE_STATE_LOW)
        if message:
            self._event("info", "watch", message)
        if watch.looking != self._watch_looking:
            self._watch_looking = watch.looking
            if watch.looking:
                self._backend.cameras.idle(None)
                self._backend.cameras.start()
            else:
                self._backend.cameras.stop()

    def _explore(self, now: float) -> None:
        fleet = self._fleet
        assert fleet is not None  # the exploration phase begins with its fleet
        if self._ending is not None:  # the UGVs are done: the exploration ends once the UAV has landed
            self._keep_watch(now)
            if self._watch is None or not self._watch.flying:
                level, message = self._ending
                self._set_phase("done")
                self._event(level, "mission", message)
            return
        fleet.on_readings()
        fleet.step(now)
        for level, message in fleet.events:
            self._event(level, "exploration", message)
        fleet.events.clear()
        self._keep_watch(now)
        start, _ = self._timers.span("exploration")
        timeout_s = self.config.mission.exploration_timeout_s
        if fleet.done:
            self._end_exploration(now, "info", "mission complete")
        elif start is not None and now - start > timeout_s:
            fleet.halt()
            self._end_exploration(now, "warning", f"exploration stopped after {timeout_s:.0f} s with frontiers left")

    def _end_exploration(self, now: float, level: Level, message: str) -> None:
        """The UGVs are done (the exploration's time ends here); a watching UAV first flies its
        closing round, home, and lands."""
        self._ending = (level, message)
        self._timers.ended("exploration", now)
        if self._watch is not None and self._watch.flying and self._fleet is not None:
            tel = self._link.telemetry
            said = self._watch.end(now, here_xyz=self._here(), beliefs=self._fleet.beliefs(),
                                   battery_pct=tel.battery_pct, drain_pct_s=self._drain())
            if said:
                self._event("info", "watch", said)
            return
        self._set_phase("done")
        self._event(level, "mission", message)

    def abort(self, *, now: bool = False) -> None:
        """Stop every vehicle: the UAV lands where it is, every UGV stops. `now`: only NAV_LAND to
        the UAV, at once, from any thread, without waiting for a step in progress (the runner's stop
        path, app/mission/runner.py; the abort itself follows between two steps)."""
        if now:
            self._link.land_now()
            return
        with self._lock:
            if self._phase in ("done", "aborted", "failed", "idle"):
                return
            self._stop_vehicles()
            self._backend.cameras.stop()
            self._set_phase("aborted")
            self._event("warning", "mission", "aborted by the operator")

    def glance(self) -> MissionGlance:
        """The phase, the stop and whether anything moves, read without the lock (the runner's
        pacing and its headless loop ask every step, the stop path waits for no step; a snapshot
        for it cost an idle console most of its CPU, a headless mission about 4 % of its samples). Each
        field is one read of one value: none is torn."""
        tel = self._link.telemetry
        phase = self._phase
        return MissionGlance(phase, self._estopped,
                             phase not in RUNNING and tel.landed_state == "ON_GROUND" and not tel.armed,
                             self._t, self._link.phase, self._crashed)

    def emergency_stop(self, *, now: bool = False) -> None:
        """Stop everything now and hold it: every UGV braked and its goal cancelled, the UAV
        landed, a running mission aborted; from then on every step stops every UGV again, and
        no command moves anything until `release_stop`. `now`: from any thread, without the lock
        or a step in progress (the runner's stop path): the hold engaged (one store of a bool,
        atomic: every command that would move a vehicle is refused from here on and the next step
        stops every UGV) and NAV_LAND sent; the rest follows with a call without `now`."""
        self._estopped = True
        if now:
            self._link.land_now()
            return
        with self._lock:
            self._stop_vehicles()
            self._backend.cameras.stop()
            if self._phase in ("survey", "map_initialised", "exploration"):
                self._set_phase("aborted")
            self._update_alarms(self._t)
            if not self._estop_said:
                self._estop_said = True
                self._event("error", "mission", "EMERGENCY STOP engaged: every vehicle stopped and held")

    def release_stop(self) -> None:
        """Release the emergency stop; the vehicles stay at rest until the operator starts anew."""
        with self._lock:
            if self._estopped:
                self._estopped = self._estop_said = False
                self._event("warning", "mission", "emergency stop released: vehicles at rest; reset to start anew")
                self._update_alarms(self._t)
                if self._phase == "idle":
                    self._stream_cameras(survey=False)  # the stop switched it off; the preflight needs it again

    def guided(self, action: str) -> GuidedHandle:
        """The operator's Hold, Return or Land for the flying UAV (app/mavlink/link.py `guided`).
        A survey in flight is interrupted: Hold keeps it resumable in the air, Return and Land end
        it as interrupted (resumable once landed). Returns the handle of the vehicle's answer.
        MissionConflict when the UAV is not flying, or (Hold, Return) while the emergency stop
        holds every vehicle."""
        with self._lock:
            if action != "land":
                refuse_while_stopped(self._estopped, f"{action} the UAV")
            try:
                ticket = self._link.guided(action)
            except Refused as exc:
                raise MissionConflict(f"cannot {action}: {exc}") from None
            self._event("warning", "mission", f"operator: UAV {action}")
            return GuidedHandle(ticket, self._link.guided_answer, self._t, self._backend.clock.now)

    def set_params(self, changes: dict[str, dict[str, Any]]) -> Config:
        """Change live parameters; all-or-nothing (ParamError names the first bad value)."""
        with self._lock:
            for section in changes:
                if section not in LIVE_SECTIONS:
                    # the keys, not the values: a refused section may hold a secret
                    keys = sorted(changes[section]) if isinstance(changes[section], dict) else changes[section]
                    raise ParamError(section, keys, "not a live section; live: " + ", ".join(LIVE_SECTIONS))
            new = self.config.with_changes(changes)
            if "obstacles" in changes:
                self._obstacles.set_params(changes["obstacles"])
                self._cloud_cache = self._walls_cache = None  # the cloud and the clusters follow the parameters
            if self._fleet is not None:
                self._fleet.set_config(new)
            self.config = new
            self._event("info", "params", f"parameters changed: {changes}")
            return new

    # --- phases, alarms, events ---------------------------------------------------------------

    def _set_phase(self, phase: Phase) -> None:
        """Every phase change goes here: the timer of the phase left stops at this instant."""
        if phase != self._phase:
            self._timers.changed(self._phase, phase, self._t)
            self._phase = phase

    def _update_alarms(self, now: float) -> None:
        """Raise the alarms whose cause is active, clear the others; each change is an event."""
        want = health.wanted_alarms(self._link.telemetry, now_s=now, estopped=self._estopped, fleet=self._fleet)
        if self._link.trust_warning:
            want["link_untrusted"] = ("warning", self._link.trust_warning)
        want.update(self._advisories.wanted())
        self._alarms.update(want, now)

    def _event(self, level: Level, source: str, message: str) -> None:
        self._events.append(MissionEvent(len(self._events), round(self._t, 3), level, source, message,
                                         round(time.time(), 3)))
        log.log(logging.WARNING if level == "warning" else logging.ERROR if level == "error" else logging.INFO,
                "[%s t=%.2f] %s", source, self._t, message)

    def _error(self, message: str) -> None:
        self._last_error = message
        self._event("error", "mission", message)

    def _link_event(self, ev: dict[str, Any]) -> None:
        kind = ev.get("event", ev.get("type", "link"))
        level: Level = "warning" if any(w in str(kind) for w in ("lost", "reject", "fail", "abort")) else "info"
        detail = ", ".join(f"{k}={v}" for k, v in ev.items() if k not in ("event", "type", "t"))
        self._event(level, "uav_link", f"{kind}" + (f" ({detail})" if detail else ""))

    # --- what it knows ------------------------------------------------------------------------

    def _cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """The obstacle store's cloud, and the same without the points on the surveyed area's
        boundary (the walls), computed once per obstacle version."""
        version = self._obstacle_version
        if self._cloud_cache is None or self._cloud_cache[0] != version:
            cloud = self._obstacles.cloud()
            self._cloud_cache = (version, cloud, self._without_walls(cloud))
        return self._cloud_cache[1], self._cloud_cache[2]

    def _clusters(self) -> tuple[Clusters, Clusters, Clusters]:
        """(every cluster, obstacle clusters, wall clusters) of the obstacle store: a cluster on the
        surveyed area's boundary is a base of the arena's walls (`mission.wall_margin_m`)."""
        version = self._obstacle_version
        if self._walls_cache is None or self._walls_cache[0] != version:
            margin = self.config.mission.wall_margin_m
            clusters = self._obstacles.clusters()
            obstacles: list[ObstacleCluster] = []
            walls: list[ObstacleCluster] = []
            for c in clusters:
                (walls if health.is_wall(c, self.site.area, margin, self._tall) else obstacles).append(c)
            self._walls_cache = (version, tuple(clusters), tuple(obstacles), tuple(walls))
        return self._walls_cache[1], self._walls_cache[2], self._walls_cache[3]

    def _without_walls(self, cloud: np.ndarray) -> np.ndarray:
        """`cloud` without its points on the surveyed area's boundary (the walls)."""
        if not len(cloud):
            return cloud
        return cloud[~health.wall_mask(cloud[:, :2], self.site.area, self.config.mission.wall_margin_m, self._tall)]

    def _localization(self) -> tuple[UgvLocalization, ...]:
        rows = []
        for u in self.site.ugvs:
            if self._localizer is None:
                readings, state = 0, "never_seen"
                reason = f"marker {u.marker_id} never seen: no colour frame was processed"
            else:
                st = self._localizer.status(u.marker_id)
                readings, state, reason = st.readings, st.state, st.reason
            e = self._estimates().get(u.marker_id)
            rows.append(UgvLocalization(u.name, u.marker_id, None if e is None else (e.x, e.y, e.yaw),
                                        readings, state, reason))
        return tuple(rows)

    def _grown(self, key: str, value: float) -> float:
        """The largest `value` seen for this bar: a Hold's drift or a resumed leg never runs it back."""
        self._progress_max[key] = max(self._progress_max[key], min(max(value, 0.0), 1.0))
        return self._progress_max[key]

    def _survey_progress(self) -> float | None:
        """0..1 of the planned survey path flown (lanes and waypoints passed, the current leg
        along it), None before a launch; 1 once the link says the survey is complete."""
        if self._uav.plan is None:
            return None
        p = self._link.progress
        return self._grown("survey", self._sorties.fraction(1.0 if p.phase == "done" else p.fraction))

    def _exploration_progress(self) -> float | None:
        """0..1 of the surveyed area the merged map knows (free or occupied), None before the
        exploration started; never less than it was."""
        if self._fleet is None:
            return None
        return self._grown("exploration", self._fleet.known_fraction())

    def _progress(self, survey: float | None, exploration: float | None) -> float:
        """0..1 of the current phase (status.progress): the survey's or the exploration's own bar."""
        if self._phase == "survey":
            return survey or 0.0
        if self._phase == "exploration":
            return exploration or 0.0
        return 1.0 if self._phase in ("map_initialised", "done") else 0.0

    def _timing(self) -> dict[str, float | None]:
        """Processing rates of this run [frames/s of wall time] (the report's `timing`)."""
        rates = {k: (round(n / w, 2) if w > 0 else None) for k, (n, w) in self._wall.items()}
        return {"aruco_hz": rates["aruco"], "pointcloud_hz": rates["pointcloud"]}

    # --- the views ----------------------------------------------------------------------------

    def events(self, since: int = 0) -> list[MissionEvent]:
        """The mission's log from event `since` on (MissionEvent.seq counts from 0)."""
        with self._lock:
            return list(self._events[since:])

    def status(self) -> MissionStatus:
        """The status bar's view (GET /api/status, the WebSocket's updates)."""
        with self._lock:
            tel = self._link.telemetry
            beliefs = {} if self._fleet is None else self._fleet.beliefs()
            ugvs = tuple(UgvStatus(u.name, u.marker_id,
                                   None if u.estimate is None else (u.estimate[0], u.estimate[1],
                                                                    math.degrees(u.estimate[2])),
                                   u.readings, u.state,
                                   belief=None if (b := beliefs.get(u.name)) is None else
                                   (round(b.x, 4), round(b.y, 4), round(math.degrees(b.yaw), 2)),
                                   belief_covariance=None if b is None else
                                   tuple((float(r[0]), float(r[1]), float(r[2])) for r in np.asarray(b.covariance)))
                         for u in self._localization())
            uav = UavStatus(tel.mode, tel.armed, tel.landed_state, _finite(tel.battery_pct), _finite(tel.altitude_m),
                            (_finite(tel.position_enu[0]), _finite(tel.position_enu[1]), _finite(tel.position_enu[2])),
                            tel.link_up, self._link.phase in ("interrupted_wait", "interrupted"),
                            _rounded(tel.heading_deg, 1), _rounded(tel.ground_speed_mps, 3))
            fleet = self._fleet
            lost = () if fleet is None else tuple(a.name for a in fleet.agents.values() if not a.active)
            _, obstacles, walls = self._clusters()
            plan = self._uav.plan
            lanes = None if plan is None else plan.n_lanes
            lane: int | None = self._link.progress.lane
            lane = None if lanes is None or lane is None or lane < 0 else lane + 1  # 1-based, None on the climb and the way home
            relook = self._relook_status(lane)
            if relook is not None and relook.active:
                lane = None  # the link flies the re-look's lanes now, not the survey's
            survey, exploration = self._survey_progress(), self._exploration_progress()
            now = self._t
            return MissionStatus(self._phase, self._progress(survey, exploration), round(now, 3), uav, ugvs,
                                 len(obstacles), self._last_error, self.site.name, lost,
                                 self._estopped, wall_cluster_count=len(walls),
                                 mission_time_s=self._timers.mission_time_s(now), timers=Timers(**self._timers.timers(now)),
                                 alarms=tuple(self._alarms.active()), preflight=tuple(self._preflight()),
                                 resume_available=self._why_not_resume() is None,
                                 survey_progress=survey, exploration_progress=exploration,
                                 survey_lane=lane, survey_lanes=lanes, launch_t_s=self._timers.launch_t,
                                 relook=relook, battery_plan=self._battery_plan(),
                                 frames=self._backend.cameras.frame_counts(), watch=self._watch_status())

    def _fleet_figures(self, obstacles: list) -> FleetFigures:
        """The fleet's figures, with the watch's part of the report's `exploration` (`watch`)."""
        assert self._fleet is not None
        figures = self._fleet.figures(obstacles)
        if self._watch is None:
            return figures
        return dataclasses.replace(figures, summary={**figures.summary, "watch": self._watch.report()})

    def _watch_status(self) -> WatchStatus | None:
        w = self._watch
        if w is None:
            return None
        return WatchStatus(w.phase, w.target, w.why, len(w.legs), w.accepted, w.rejected, w.reanchors,
                           w.last_fixes[-1] if w.last_fixes else None)

    def _relook_status(self, lane: int | None) -> RelookStatus | None:
        """The re-looks for the status (None until one was wanted); `lane`: the link's, from 1."""
        r = self._relooks
        if not r.flights and not r.refused:
            return None
        last = r.flights[-1] if r.flights else None
        active = r.active is not None and self._phase == "survey"
        return RelookStatus(len(r.flights), self.config.relook.max_flights, active,
                            () if last is None else last.ugvs, () if last is None else last.markers,
                            "" if last is None else last.summary(),
                            self._grown("relook", self._link.progress.fraction) if active else None,
                            lane if active else None,
                            None if last is None else last.plan.n_lanes, r.refused)

    def snapshot(self) -> MissionSnapshot:
        """One instant of what the mission knows (the 3D view, the recordings, the camera panel);
        cheap enough for every step."""
        with self._lock:
            fleet = self._fleet
            agents = {} if fleet is None else fleet.agents
            est = self._estimates()
            cloud, without_walls = self._cloud()
            return MissionSnapshot(
                t=self._t, phase=self._phase, estop=self._estopped, crashed=self._crashed,
                last_error=self._last_error,
                T_map_uav=self._T_map_uav(), uav_path=self._uav.path(), plan=self._uav.plan,
                link_phase=self._link.phase,
                ugv_estimate={self._ids[m]: (e.x, e.y, e.yaw) for m, e in est.items()},
                ugv_estimate_details={self._ids[m]: e for m, e in est.items()},
                obstacle_cloud=cloud, obstacle_cloud_without_walls=without_walls,
                obstacle_version=self._obstacle_version,
                obstacle_params=self._obstacles.params,
                raw_cloud=None if self._last_segmentation is None else self._last_segmentation.points,
                raw_cloud_stamp=None if self._last_segmentation is None else self._last_segmentation.stamp_s,
                latest_color=self._latest_color, latest_depth=self._latest_depth,
                latest_depth_image=self._latest_depth_image,
                merged_map=self._merged_map(),
                map_version=0 if fleet is None else fleet.map_version,
                frontiers=np.zeros((0, 2)) if fleet is None else fleet.frontiers,
                paths={n: a.nav.path_xy for n, a in agents.items()},
                ugv_pose_estimate_live={n: a.pose() for n, a in agents.items()},
                scans={n: a.scan for n, a in agents.items()},
                odometry={n: a.odom for n, a in agents.items()},
                uav_layer=None if fleet is None else fleet.uav_layer(),
                exploration_span=self._timers.span("exploration"),
                watch_target=None if self._watch is None else self._watch.target,
                uav_fixes={} if self._watch is None else dict(self._watch.newest_fix),
                beliefs={} if fleet is None else {n: (b.x, b.y, b.yaw, np.asarray(b.covariance))
                                                  for n, b in fleet.beliefs().items()})

    def findings(self) -> MissionFindings:
        """What the mission found, as the report scores it (computed when asked: the clusters,
        every robot's own map)."""
        with self._lock:
            clusters, obstacles, walls = self._clusters()
            cloud, without_walls = self._cloud()
            now = self._t
            survey = self._uav.survey_summary()
            if survey is not None and self._mount_tilt is not None:
                survey = {**survey, "mount_calibration": self._mount_tilt.as_dict()}
            return MissionFindings(
                t=now, phase=self._phase, last_error=self._last_error, resume_available=self._why_not_resume() is None,
                estimator=self.config.localization.estimator, obstacle_mode=self.config.obstacles.mode,
                uav_obstacles=self.config.mission.uav_obstacles, localization=self._localization(),
                clusters=clusters, obstacles=obstacles, walls=walls, cloud_points=len(cloud),
                cloud_without_walls=without_walls,
                fleet=None if self._fleet is None else self._fleet_figures([c.xy for c in obstacles]),
                exploration_end_t=self._timers.span("exploration")[1], timing=self._timing(),
                timers=self._timers.timers(now), mission_time_s=self._timers.mission_time_s(now),
                frames=self._backend.cameras.frame_counts(),
                survey=None if survey is None else {**survey, "frames_unplaced": self._frames_unplaced,
                                                    **self._relooks.report(), **self._sorties.summary()})


def _frame_seed(seed: int, k: int) -> int:
    """The RANSAC seed of the mission's k-th depth frame: a run repeats, frames differ."""
    return (seed * 1_000_003 + k) % 2 ** 31


def _finite(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _rounded(v: float, digits: int) -> float | None:
    f = _finite(v)
    return None if f is None else round(f, digits)
