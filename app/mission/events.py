"""The mission's typed outputs: events (the console's log, the recording) and status (the status bar)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

Level = Literal["debug", "info", "warning", "error"]
Phase = Literal["idle", "survey", "map_initialised", "exploration", "done", "aborted", "failed"]
RECORDED = ("survey", "map_initialised", "exploration")  # the phases in which anything moves (and is recorded)
PHASES: tuple[str, ...] = ("idle", "survey", "map_initialised", "exploration", "done", "aborted", "failed")
RUNNING: tuple[str, ...] = ("survey", "exploration")


@dataclass(frozen=True)
class MissionEvent:
    seq: int  # 0, 1, ... in the order they happened
    t: float  # mission time [s]
    level: Level
    source: str  # mission, uav_link, localization, exploration, params, robot
    message: str
    wall_s: float = 0.0  # the wall clock (UTC, unix s) when it happened, to match other logs of the day

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class UavStatus:
    mode: str | None  # PX4 flight mode (OFFBOARD, AUTO.LAND, ...)
    armed: bool
    landed_state: str | None  # MAV_LANDED_STATE name
    battery_pct: float | None
    altitude_m: float | None
    position: tuple[float | None, float | None, float | None]  # [m] in map, from the vehicle's estimate
    link_up: bool
    survey_interrupted: bool
    heading_deg: float | None = None  # ENU yaw [deg] from ATTITUDE
    ground_speed_mps: float | None = None  # horizontal speed [m/s] from LOCAL_POSITION_NED


@dataclass(frozen=True)
class UgvStatus:
    name: str
    marker_id: int
    estimated_pose: tuple[float, float, float] | None  # x [m], y [m], yaw [deg] in map, from the UAV
    readings: int
    localization: str  # never_seen | collecting | localized
    true_pose: tuple[float, float, float] | None = None  # the simulator's, added by the console for display


@dataclass(frozen=True)
class MissionStatus:
    phase: Phase
    progress: float  # 0..1 of the current phase (survey_progress in the survey, exploration_progress in the exploration)
    sim_time_s: float  # mission time [s]
    uav: UavStatus
    ugvs: tuple[UgvStatus, ...]
    obstacle_count: int
    last_error: str
    scenario: str  # the site's name
    lost_ugvs: tuple[str, ...] = field(default=())  # robots out of service (stopped, no longer commanded)
    estop: bool = False  # the emergency stop is engaged (every vehicle held at rest)
    wall_cluster_count: int = 0  # clusters on the surveyed area's boundary: arena wall bases, not obstacles
    mission_time_s: float | None = None  # simulated seconds since the launch (None when idle)
    timers: dict = field(default_factory=lambda: {"survey_s": None, "exploration_s": None})
    alarms: tuple[dict, ...] = ()  # active alarms (app/mission/health.py Alarm)
    preflight: tuple[dict, ...] = ()  # the launch checks (app/mission/health.py Check)
    resume_available: bool = False  # POST /api/survey/resume would succeed now
    survey_progress: float | None = None  # 0..1 of the planned survey path flown, never decreasing; None before a launch
    exploration_progress: float | None = None  # 0..1 of the area the merged map knows, never decreasing; None before
    survey_lane: int | None = None  # the lane being flown, 1-based (None on the climb, the way home, before a launch)
    survey_lanes: int | None = None  # lanes in the plan
    launch_t_s: float | None = None  # the clock's time [s] at the launch: mission time T+ counts from it

    def as_dict(self) -> dict:
        return asdict(self)
