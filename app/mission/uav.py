"""The UAV as the mission sees it: its ground link, its cameras, where each frame was taken from,
the path it flew and the survey it flies.

The mission (app/mission/mission.py) is the phase machine over this agent and the UGV fleet: it
takes the frames this agent places and runs the localization and the obstacle mapping on them. A
second UAV is a second agent; a different vehicle stack (MAVSDK, a ROS 2 PX4 bridge) is another
link behind the same methods.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from app.config import Config
from app.interfaces import CameraSource, ColorImage, DepthImage, Endpoint
from app.mavlink import transport
from app.mavlink.link import UavLink
from pipeline.frames import PoseBuffer, pose2d
from pipeline.survey import CameraFov, SurveyPlan, plan_survey

PATH_PERIOD_S = 0.5  # the flown path keeps one estimated position per this


class UavAgent:
    """One UAV: `update` once a tick, `frames` for what its cameras delivered, `place` for where a
    frame was taken from; `fly_survey` plans and flies the survey."""

    def __init__(self, config: Config, mavlink: Endpoint, cameras: CameraSource, *,
                 on_event: Callable[[dict], None]):
        if not isinstance(mavlink, transport.Endpoint):  # the boundary's protocol; the link speaks pymavlink
            raise TypeError(f"the UAV link needs an app.mavlink.transport.Endpoint, got {type(mavlink).__name__}")
        self.config = config
        self.cameras = cameras
        self.link = UavLink(config, mavlink, on_event=on_event, host_clock=cameras.host_clock)
        self.plan: SurveyPlan | None = None
        self.relook_plan: SurveyPlan | None = None  # the re-look flying or flown last
        self.frames_placed_onboard = 0  # frames captured during a link loss (see poses_for)
        self._frames_seen = {"color": math.nan, "depth": math.nan}  # arrival [s] of the newest frame
        self._path = np.empty((64, 3))  # rows [:_path_n] hold the flown path; grown by doubling
        self._path_n = 0
        self._next_path_s = 0.0

    # --- each tick ------------------------------------------------------------------------------

    def update(self, now: float) -> None:
        """The ground link's turn (telemetry, commands, the survey's setpoints)."""
        self.link.update(now)

    def frames(self, now: float) -> tuple[list[ColorImage], list[DepthImage]]:
        """What the cameras delivered since the last call (they stream in every phase)."""
        color, depth = self.cameras.poll()
        if color:
            self._frames_seen["color"] = now
        if depth:
            self._frames_seen["depth"] = now
        return color, depth

    def record_path(self, now: float) -> None:
        """One position of the flown path per PATH_PERIOD_S while armed, from the vehicle's estimate."""
        if not (self.link.telemetry.armed and now >= self._next_path_s):
            return
        self._next_path_s = now + PATH_PERIOD_S
        p = np.asarray(self.link.telemetry.position_enu, float)
        if np.isfinite(p).all():
            # every snapshot (3D view, recording) and the report's survey summary read the path:
            # a list rebuilt into an array each time cost 15 % of a 100 x 100 m survey's process late in the flight
            if self._path_n == len(self._path):
                self._path = np.concatenate([self._path, np.empty_like(self._path)])
            self._path[self._path_n] = p
            self._path_n += 1

    # --- frames ---------------------------------------------------------------------------------

    def high_enough(self) -> bool:
        """Frames count from half the survey height up (the vehicle's own altitude estimate)."""
        alt = self.link.telemetry.altitude_m
        return math.isfinite(alt) and alt >= 0.5 * self.config.uav.height_m

    def vehicle_time(self, stamp_s: float) -> float:
        """A frame's stamp (camera host clock) on the vehicle's clock, through the link's TIMESYNC;
        as it is with `mission.timesync` off, or before the first TIMESYNC answer."""
        if not self.config.mission.timesync:
            return stamp_s
        t = self.link.timesync.to_vehicle(stamp_s)
        return stamp_s if t is None else t

    def poses_for(self, stamp_s: float) -> PoseBuffer:
        """The UAV pose history to place a frame captured at `stamp_s` with: the ground link's,
        unless the frame was captured while the link was down (a gap in that history). The
        companion computer that runs the camera keeps its own log of the vehicle's pose, so such
        frames are placed with that log and none is lost."""
        buf = self.link.pose_buffer
        try:
            buf.at(stamp_s)
            return buf
        except LookupError:
            onboard = self.cameras.onboard_poses()
            if onboard is None:
                return buf
            self.frames_placed_onboard += 1
            return onboard

    def frames_seen(self) -> dict[str, float]:
        """When each camera's newest frame arrived [s] (NaN: none yet), for the preflight."""
        return dict(self._frames_seen)

    # --- the survey -----------------------------------------------------------------------------

    def camera_fovs(self) -> list[CameraFov]:
        """Both cameras' footprints, which the survey's lanes (and a re-look's) must tile."""
        cam = self.config.camera
        return [CameraFov(cam.color_hfov_deg, cam.color_width, cam.color_height),
                CameraFov(cam.depth_hfov_deg, cam.depth_width, cam.depth_height)]

    def plan_survey(self, area: tuple[float, float], start_xy: tuple[float, float]) -> SurveyPlan:
        """The lawnmower survey of `area` for both cameras' footprints (not flown)."""
        return plan_survey(area, self.config.uav, cameras=self.camera_fovs(), start_xy=start_xy)

    def fly_survey(self, plan: SurveyPlan) -> None:
        """`plan` becomes the survey (what the 3D view draws and the report sums up); its flights
        are handed to the link one by one (`fly`)."""
        self.plan = plan
        self.relook_plan = None

    def fly(self, flight: SurveyPlan, *, hover: bool = False) -> None:
        """One flight of the survey (the whole plan, or one sortie of it) to the link; with `hover`
        it ends above its last waypoint (the watch flies on from there) instead of landing."""
        self.link.fly_survey(flight, hover=hover)
        self.cameras.idle(None)  # every frame while it flies (outside a flight the mission streams at the idle rate)
        self.cameras.start()

    def fly_relook(self, plan: SurveyPlan, *, hover: bool = False) -> None:
        """Fly a re-look (app/mission/relook.py) as a flight of its own through the survey's link:
        take-off, offboard setpoints (or a PX4 mission), landing; from the survey's hover it is
        flown on from there, and with `hover` it ends in one too. `plan` stays the survey's."""
        self.relook_plan = plan
        self.fly(plan, hover=hover)

    def fly_watch(self, plan: SurveyPlan, hover: bool) -> None:
        """One leg of the watch (app/mission/watch.py) through the survey's link: from the ground a
        take-off first; from a hover on from there. With `hover` it ends above its waypoint."""
        self.link.fly_survey(plan, hover=hover)

    def pose(self, home_xy: tuple[float, float]) -> np.ndarray:
        """The UAV's pose as the vehicle estimates it (at `home_xy` before it is heard)."""
        try:
            return self.link.pose_buffer.latest()[1]
        except LookupError:
            return pose2d(*home_xy, 0.0)

    def path(self) -> np.ndarray:
        """(N, 3) [m] the flown path in map, from the vehicle's estimate."""
        return self._path[:self._path_n].copy()

    def survey_summary(self) -> dict | None:
        """The flown survey (the report's `survey`), or None before one was launched."""
        if self.plan is None:
            return None
        path = self.path()
        return {"lanes": self.plan.n_lanes, "planned_length_m": round(self.plan.length_m, 3),
                "planned_duration_s": round(self.plan.duration_s, 2),
                "flown_length_m": round(float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
                                        if len(path) > 1 else 0.0, 3),
                "link_phase": self.link.phase, "frames_placed_onboard": self.frames_placed_onboard}
