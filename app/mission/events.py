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
CheckName = Literal["battery", "endurance", "link", "estimate", "camera", "commands"]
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
                                         "ugv_lost:NAME, ugv_not_following:NAME, ugv_retired:NAME, contact:NAME, estop")]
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


@dataclass(frozen=True)
class SortieInfo:
    """One flight of the survey (app/mission/sorties.py), planned or flown."""

    number: Annotated[int, Field(description="1, 2, ... in flight order")]
    lanes: Annotated[tuple[int, ...], Field(description="the survey lanes it flies, from 1")]
    planned_s: Annotated[float, Field(description="estimated flight time [s]: climb, transits, lanes, the way "
                                                  "home, landing")]
    flown_s: Annotated[float | None, Field(description="armed time measured [s] (null until it landed)")] = None
    started_s: Annotated[float | None, Field(description="the clock's time [s] at arming (null: not yet)")] = None
    ended_s: Annotated[float | None, Field(description="the clock's time [s] at disarming (null: not yet)")] = None
    battery_start_pct: Annotated[float | None, Field(description="charge reported at arming [%]")] = None
    battery_end_pct: Annotated[float | None, Field(description="charge reported at disarming [%]")] = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class BatteryPlan:
    """The survey's flight time against the battery, and its sorties (app/mission/sorties.py)."""

    survey_s: Annotated[float, Field(description="the whole survey's estimated flight time [s]")]
    endurance_s: Annotated[float | None, Field(description="flight time the pack in the vehicle gives down to the "
                                                           "reserve [s] (null: drain unknown)")]
    full_endurance_s: Annotated[float | None, Field(description="the same for a full pack [s]")]
    reserve_pct: Annotated[float | None, Field(description="charge kept at each landing [%]")]
    drain_pct_s: Annotated[float | None, Field(description="battery drain in the air [%/s]")]
    drain_source: Annotated[str, Field(description="where the drain comes from (measured or nominal)")]
    sorties: Annotated[tuple[SortieInfo, ...], Field(description="the flights, flown then planned")]
    hints: Annotated[tuple[str, ...], Field(description="what would make the survey fit one battery")]
    sortie: Annotated[int | None, Field(description="the sortie flying or last flown, from 1 (null before a "
                                                    "launch)")] = None
    waiting_swap: Annotated[bool, Field(description="landed between sorties: POST /api/survey/swap after the "
                                                    "battery swap takes off again")] = False
    swap_needed_pct: Annotated[float | None, Field(description="charge the next sortie needs [%]")] = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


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
    belief: Annotated[tuple[float, float, float] | None,
                      Field(description="[x m, y m, yaw deg] in map: the fleet's fused pose during the "
                                        "exploration (odometry, scan matching and the UAV's fixes; null before)")] = None
    belief_covariance: Annotated[tuple[tuple[float, float, float], ...] | None,
                                 Field(description="its 3x3 covariance over x [m], y [m], yaw [rad] (null before)")] = None


@dataclass(frozen=True)
class RelookStatus:
    """The survey's re-looks (app/mission/relook.py): flights over where a UGV short of readings should be."""

    flights: Annotated[int, Field(description="re-look flights decided so far (the one under way included)")]
    max_flights: Annotated[int, Field(description="relook.max_flights: how many the mission may fly")]
    active: Annotated[bool, Field(description="a re-look is being flown now")]
    ugvs: Annotated[tuple[str, ...], Field(description="the UGVs the newest re-look is for")]
    markers: Annotated[tuple[int, ...], Field(description="their marker ids, in the same order")]
    why: Annotated[str, Field(description="the newest re-look: for whom, over what, and what it gave once over")]
    progress: Annotated[float | None, Field(description="0..1 of the re-look's path flown (null when none flies)")]
    lane: Annotated[int | None, Field(description="its lane being flown, from 1 (null on the climb and the way "
                                                  "back)")] = None
    lanes: Annotated[int | None, Field(description="lanes in the newest re-look")] = None
    refused: Annotated[str, Field(description="why a re-look wanted was not flown (\"\" when none was refused)")] = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class WatchStatus:
    """The UAV's watch during the exploration (uav.watch, app/mission/watch.py)."""

    phase: Annotated[str, Field(description="off | takeoff | flying | looking | waiting | home | landed")]
    target: Annotated[str | None, Field(description="the UGV the UAV flies to or hovers over (null: none)")]
    why: Annotated[str, Field(description="the last decision: why this look, why none, why it landed")]
    legs: Annotated[int, Field(description="looks flown so far (the one under way included)")]
    fixes_accepted: Annotated[int, Field(description="sightings the fleet fused")]
    fixes_rejected: Annotated[int, Field(description="sightings the fleet's gate refused")]
    reanchors: Annotated[int, Field(description="fixes that re-anchored a UGV's part of the merged map")]
    last_fix: Annotated[dict[str, Any] | None, Field(description="the newest fix: ugv, stamp_s, accepted, reason, "
                                                                 "correction_m, correction_deg, reanchored")] = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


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
    relook: Annotated[RelookStatus | None, Field(description="the survey's re-looks (null until one was "
                                                             "wanted)")] = None
    battery_plan: Annotated[BatteryPlan | None, Field(description="the survey against the battery: its time, the "
                                                                  "endurance, the sorties (null before the vehicle "
                                                                  "is heard)")] = None
    frames: Annotated[tuple[FrameCounts, ...], Field(description="per camera stream (a ROS image topic, or the "
                                                                 "simulator's in process): frames received, lost on "
                                                                 "the way and late, since the backend opened")] = ()
    watch: Annotated[WatchStatus | None, Field(description="the UAV's watch during the exploration (null with "
                                                           "uav.watch off)")] = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)
