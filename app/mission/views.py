"""What the mission shows the layers above it (app/evaluation, app/viz, app/web, the recorders):
frozen views taken under the mission's lock, so that a reader sees one instant of it.

`MissionSnapshot` (`Mission.snapshot()`) is cheap enough for every step: it holds references to the
mission's newest arrays and frames, not copies (a reader copies what it keeps, e.g. the UAV layer,
which a live parameter change may restamp, and writes none of them). `MissionFindings`
(`Mission.findings()`) is what the report scores: the obstacle clusters and every robot's own map,
computed when asked.
Status and events, the console's JSON, are in app/mission/events.py.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from app.interfaces import ColorImage, DepthImage, FrameCounts, LaserScan, Odometry
from app.mission.events import Phase
from pipeline.frames import GridMap
from pipeline.localization import UgvPoseEstimate
from pipeline.markers import FrameDetections
from pipeline.obstacles import ObstacleCluster, ObstacleParams
from pipeline.occupancy import OccupancyGrid
from pipeline.pose_fusion import PoseBelief, PoseFix
from pipeline.segmentation import LatestDepth
from pipeline.survey import SurveyPlan

Pose2D = tuple[float, float, float]  # x [m], y [m], yaw [rad] in map
MapImage = tuple[GridMap, np.ndarray]  # a grid's geometry and its (H, W) cells


@dataclass(frozen=True)
class MissionGlance:
    """What the runner's pacing, its headless loop and the stop path read without the mission's
    lock (Mission.glance)."""

    phase: Phase
    estopped: bool  # the emergency stop is engaged
    at_rest: bool  # no survey or exploration runs and the UAV is on the ground, disarmed (its telemetry)
    t: float  # mission time [s]
    link_phase: str  # the UAV link's survey phase (as MissionSnapshot.link_phase)
    crashed: bool  # a step raised (as MissionSnapshot.crashed)


@dataclass(frozen=True)
class MissionSnapshot:
    """One instant of the mission as the 3D view, the camera panel, the recordings and the
    evaluation's per-step bookkeeping read it: the mission's own estimates only, never truth."""

    t: float  # mission time [s]
    phase: Phase
    estop: bool  # the emergency stop is engaged
    crashed: bool  # a step raised: the mission failed and handles nothing more (see Mission.crash)
    last_error: str  # why the mission failed, or ""
    T_map_uav: np.ndarray  # (4, 4) the UAV's pose as the vehicle estimates it
    uav_path: np.ndarray  # (N, 3) [m] the flown path in map
    plan: SurveyPlan | None  # the survey being flown (None before the launch)
    link_phase: str  # the UAV link's survey phase (app/mavlink/link.py: connect ... landing, done)
    ugv_estimate: dict[str, Pose2D]  # each localized UGV's initial pose, from the UAV
    ugv_estimate_details: dict[str, UgvPoseEstimate]  # the same with covariance and readings
    obstacle_cloud: np.ndarray  # (N, 3) [m] the obstacle store's cloud, wall bases included
    obstacle_cloud_without_walls: np.ndarray  # the same without its points on the surveyed area's boundary
    obstacle_version: int  # counts the depth frames fused so far (the cloud changes with it)
    obstacle_params: ObstacleParams  # the segmentation parameters in force
    raw_cloud: np.ndarray | None  # the newest depth frame's obstacle points (None before one)
    raw_cloud_stamp: float | None  # that depth frame's capture time [s]
    latest_color: tuple[ColorImage, FrameDetections] | None  # the newest processed colour frame
    latest_depth: LatestDepth | None  # the newest depth frame placed in the map, segmented
    latest_depth_image: DepthImage | None  # the newest depth frame taken in, placed or not
    merged_map: MapImage | None  # the merged map in nav_msgs conventions (None before its first merge)
    map_version: int  # counts the merges (0 before the exploration)
    frontiers: np.ndarray  # (K, 2) [m] the frontiers of the last assignment
    paths: dict[str, np.ndarray]  # each UGV's planned path (M, 2) [m]
    ugv_pose_estimate_live: dict[str, Pose2D]  # each UGV's pose now (initial estimate + scan matching)
    scans: dict[str, LaserScan | None]  # each UGV's newest scan
    odometry: dict[str, Odometry | None]  # each UGV's newest wheel odometry
    uav_layer: MapImage | None  # the UAV obstacle layer of the UGVs' costmaps (uint8 costs)
    exploration_span: tuple[float | None, float | None]  # when the exploration began and ended [s]
    watch_target: str | None = None  # the UGV the watching UAV flies to or hovers over (None: none)
    # each UGV's fused pose during the exploration: (x [m], y [m], yaw [rad], (3, 3) covariance)
    beliefs: dict[str, tuple[float, float, float, np.ndarray]] = field(default_factory=dict)
    # each UGV's newest accepted watch fix and how many were accepted by then (its version): /NAME/uav_pose
    uav_fixes: dict[str, tuple[int, PoseFix]] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """The fields by name, values shared (not copied): the recorders' sample."""
        return {f.name: getattr(self, f.name) for f in fields(self)}



@dataclass(frozen=True)
class UgvLocalization:
    """One UGV's localization from the UAV: its estimate, or why there is none yet."""

    name: str
    marker_id: int
    estimate: Pose2D | None
    readings: int  # marker readings the estimate uses
    state: str  # never_seen | collecting | localized
    reason: str  # why it is not localized ("" once it is)


@dataclass(frozen=True)
class RobotMap:
    """One UGV's own occupancy map and where its odometry frame sits in map."""

    name: str
    grid: OccupancyGrid
    T_map_odom: np.ndarray
    belief: PoseBelief  # its fused pose now and its covariance (an ellipse on the page)


@dataclass(frozen=True)
class FleetFigures:
    """What the fleet did (the exploration's figures, no truth): its maps and its bookkeeping."""

    t0: float  # exploration start [s]
    map_grid: GridMap  # the merged map's geometry
    merged: np.ndarray | None  # (H, W) int8 merged map (None before the first merge)
    map_version: int
    robots: tuple[RobotMap, ...]
    contacts: tuple[tuple[str, str, float], ...]  # (robot, bumper | cliff, t [s]) as its sensors said
    summary: dict[str, Any]  # the fleet's own part of the report's `exploration`
    # robot -> per obstacle asked about (MissionFindings.obstacles' order): the share of its points'
    # cells the robot's costmap UAV layer marks lethal
    uav_shares: dict[str, tuple[float, ...]]


@dataclass(frozen=True)
class MissionFindings:
    """What the mission found, as the report scores it (app/evaluation/report.py)."""

    t: float
    phase: Phase
    last_error: str  # why the mission failed, or ""
    resume_available: bool  # an interrupted survey can still fly on
    estimator: str  # the localization estimator in force
    obstacle_mode: str  # the obstacle store in force
    uav_obstacles: bool  # the UAV's obstacles were put in the UGVs' costmaps
    localization: tuple[UgvLocalization, ...]
    clusters: tuple[ObstacleCluster, ...]  # every cluster of the obstacle store
    obstacles: tuple[ObstacleCluster, ...]  # obstacle and hole clusters, the arena's wall bases apart
    walls: tuple[ObstacleCluster, ...]  # clusters on the surveyed area's boundary
    cloud_points: int  # points of the obstacle cloud, wall bases included
    cloud_without_walls: np.ndarray  # (N, 3) [m] the cloud without its points on the area's boundary
    fleet: FleetFigures | None  # None before the exploration
    exploration_end_t: float | None  # None while it runs or before it began
    timing: dict[str, float | None]  # processing rates [frames/s of wall time]
    timers: dict[str, float | None]  # survey_s, exploration_s (simulated, frozen when each ended)
    mission_time_s: float | None
    frames: tuple[FrameCounts, ...]  # per camera stream: received, lost on the way, late
    survey: dict[str, Any] | None  # the flown survey, None before a launch


@dataclass(frozen=True)
class GuidedHandle:
    """A guided command sent to the UAV (`Mission.guided`): its ticket and the vehicle's answer."""

    ticket: int
    _answer: Callable[[int], str | None]
    sent_t: float  # the mission clock's time [s] when it was sent
    _clock: Callable[[], float]  # the mission clock now [s]

    def answer(self) -> str | None:
        """"ACCEPTED", why the vehicle refused, or None while it has not answered."""
        return self._answer(self.ticket)

    def waited_s(self) -> float:
        """Mission seconds since it was sent: the vehicle answers on that clock, not the wall's."""
        return self._clock() - self.sent_t
