"""The mission's typed outputs: events (the console's log, the recording) and status (the status bar).

These dataclasses are the one schema of GET /api/status, GET /api/events and the WebSocket's
messages: app/web/server.py hands them to FastAPI as response models, and each field's
description (pydantic's `Field` in `Annotated`, which the dataclass itself ignores) is what
/openapi.json documents. `as_dict()` is the JSON the page reads (static/app.js).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Annotated, Any, Literal

from pydantic import Field

from app.interfaces import FrameCounts

Level = Literal["debug", "info", "warning", "error"]
Phase = Literal["idle", "survey", "map_initialised", "exploration", "done", "aborted", "failed"]
Severity = Literal["warning", "critical"]
CheckName = Literal["battery", "link", "estimate", "camera"]
RECORDED = ("survey", "map_initialised", "exploration")  # the phases in which anything moves (and is recorded)
PHASES: tuple[str, ...] = ("idle", "survey", "map_initialised", "exploration", "done", "aborted", "failed")
RUNNING: tuple[str, ...] = ("survey", "exploration")


@dataclass(frozen=True)
class MissionEvent:
    seq: Annotated[int, Field(description="0, 1, ... in the order they happened")]
    t: Annotated[float, Field(description="the clock's time [s] (as status.sim_time_s); mission time is "
                                          "t - status.launch_t_s")]
    level: Level
    source: Annotated[str, Field(description="mission, uav_link, localization, exploration, params, alarm, robot")]
    message: str
    wall_s: Annotated[float, Field(description="the wall clock when it happened (UTC, unix s), to match other "
                                               "logs of the day")] = 0.0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Check:
    """One preflight check (app/mission/health.py `preflight`)."""

    name: CheckName
    ok: bool
    detail: str

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Alarm:
    """One active alarm (app/mission/health.py `Alarms`)."""

    id: Annotated[str, Field(description="battery_low, px4_failsafe, link_lost, link_untrusted, recording_stopped, "
                                         "ugv_lost:NAME, ugv_retired:NAME, contact:NAME, estop")]
    severity: Severity
    text: str
    since_s: Annotated[float, Field(description="mission time [s] it was raised")]

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Timers:
    survey_s: Annotated[float | None, Field(description="simulated seconds of the survey, frozen when it ended "
                                                        "(null before a launch)")] = None
    exploration_s: Annotated[float | None, Field(description="simulated seconds of the exploration, frozen when "
                                                             "it ended (null before it started)")] = None


Optional3 = tuple[float | None, float | None, float | None]


@dataclass(frozen=True)
class UavStatus:
    mode: Annotated[str | None, Field(description="PX4 flight mode (OFFBOARD, AUTO.LAND, AUTO.RTL, ...)")]
    armed: bool
    landed_state: Annotated[str | None, Field(description="MAV_LANDED_STATE name (ON_GROUND, IN_AIR, ...)")]
    battery_pct: Annotated[float | None, Field(description="remaining charge [%]")]
    altitude_m: Annotated[float | None, Field(description="height above the floor [m]")]
    position: Annotated[Optional3, Field(description="[x, y, z] [m] in map, from the vehicle's estimate "
                                                     "(null parts: no estimate yet)")]
    link_up: bool
    survey_interrupted: Annotated[bool, Field(description="PX4, the operator or a pilot took the survey over "
                                                          "(resume_available says whether it can fly on)")]
    heading_deg: Annotated[float | None, Field(description="ENU yaw [deg] from ATTITUDE (0 = +x, "
                                                           "counter-clockwise)")] = None
    ground_speed_mps: Annotated[float | None, Field(description="horizontal speed [m/s] from "
                                                                "LOCAL_POSITION_NED")] = None


@dataclass(frozen=True)
class UgvStatus:
    name: str
    marker_id: int
    estimated_pose: Annotated[tuple[float, float, float] | None,
                              Field(description="[x m, y m, yaw deg] in map, from the UAV (null: not localized)")]
    readings: Annotated[int, Field(description="marker readings used by the estimate")]
    localization: Annotated[str, Field(description="never_seen | collecting | localized")]
    true_pose: Annotated[tuple[float, float, float] | None,
                         Field(description="[x m, y m, yaw deg] in map: the simulator's truth, added by the "
                                           "console for display (null on real robots)")] = None


@dataclass(frozen=True)
class MissionStatus:
    phase: Phase
    progress: Annotated[float, Field(description="0..1 of the current phase: survey_progress in the survey, "
                                                 "exploration_progress in the exploration, 1 in map_initialised "
                                                 "and done, 0 otherwise")]
    sim_time_s: Annotated[float, Field(description="mission time [s] (the backend's clock)")]
    uav: UavStatus
    ugvs: tuple[UgvStatus, ...]
    obstacle_count: Annotated[int, Field(description="obstacle and hole clusters the UAV found, arena wall "
                                                     "bases excluded")]
    last_error: Annotated[str, Field(description="why the mission failed (\"\" when it did not)")]
    scenario: Annotated[str, Field(description="the site's name")]
    lost_ugvs: Annotated[tuple[str, ...], Field(description="UGVs out of service (stopped, no longer "
                                                            "commanded)")] = field(default=())
    estop: Annotated[bool, Field(description="the emergency stop is engaged: every vehicle held at rest")] = False
    wall_cluster_count: Annotated[int, Field(description="clusters on the surveyed area's boundary: the arena's "
                                                         "wall bases, not obstacles")] = 0
    mission_time_s: Annotated[float | None, Field(description="simulated seconds since the launch (null when "
                                                              "idle), frozen when the mission ended")] = None
    timers: Timers = field(default_factory=Timers)
    alarms: Annotated[tuple[Alarm, ...], Field(description="active alarms only, oldest first; one disappears "
                                                           "when its cause clears")] = ()
    preflight: Annotated[tuple[Check, ...], Field(description="the checks POST /api/survey needs")] = ()
    resume_available: Annotated[bool, Field(description="POST /api/survey/resume would succeed now")] = False
    survey_progress: Annotated[float | None, Field(description="0..1 of the planned survey path flown (lanes and "
                                                               "waypoints passed, the current leg along it), never "
                                                               "decreasing (a Hold does not run it back); null "
                                                               "before a launch")] = None
    exploration_progress: Annotated[float | None, Field(description="0..1 of the surveyed area the merged map "
                                                                    "knows (free or occupied), never decreasing; "
                                                                    "null before the exploration")] = None
    survey_lane: Annotated[int | None, Field(description="the survey lane being flown, from 1 (null on the climb, "
                                                         "the way back and before a launch)")] = None
    survey_lanes: Annotated[int | None, Field(description="lanes in the survey plan (null before a launch)")] = None
    launch_t_s: Annotated[float | None, Field(description="the clock's time [s] (as sim_time_s) at the launch, from "
                                                          "which mission time (T+) counts (null before a launch)")] = None
    frames: Annotated[tuple[FrameCounts, ...], Field(description="per camera stream (a ROS image topic, or the "
                                                                 "simulator's in process): frames received, lost on "
                                                                 "the way and late, since the backend opened")] = ()

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)
