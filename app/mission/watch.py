"""The watch (issue 24, `uav.watch`): during the exploration the UAV flies over the UGV whose pose
is least certain, hovers while its colour frames re-sight the marker, and each sighting is fused
into that UGV's belief by the fleet (Fleet.on_sighting).

With the exploration to follow (`mission.explore`) the survey's last flight ends in the link's
`hover` instead of a landing (sorties before it still land, for their battery swaps): the UAV
waits there (`hovering`) until the exploration starts, and its first look is flown on from there.
Each look is a flight that ends in a hover (app/mavlink/link.py `fly_survey(hover=True)`), the
next one is flown on from there. It flies home and lands when no look fits the battery above
`uav.watch_reserve_pct` (before the exploration too), after the exploration's closing round (below), or never again
once the link's flight ended otherwise: an abort or the emergency stop (the mission's stop paths
land it where it is), or PX4 taking the vehicle (a battery failsafe, the operator): the watch
never fights it: a hover that ended before the exploration (the reserve, PX4, the operator) is
not flown again. A survey that landed (`mission.explore = false`, the exploration then started by
hand) has the first look take off.

When the exploration ends the UGVs stand: before flying home the watch closes with a round of
looks (`end`), the look under way finished and then each UGV still worth a look (the planner's
choice, battery permitting) looked at once more, at most once each: the UGVs the exploration's
looks did not reach are the ones whose final poses are off most (bench/fusion_fit.py).

Legs, fixes accepted and rejected, re-anchors and the charge at the landing are kept for the
status and the report's `exploration.watch`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from app.site import BOARD_SIZE_M
from pipeline.pose_fusion import FixOutcome, PoseFix
from pipeline.survey import CameraFov, FlightLimits, SurveyParams, SurveyPlan
from pipeline.localization import LocalizationParams, UgvPoseEstimate, marker_in_map, ugv_from_marker
from pipeline.markers import FrameDetections
from pipeline.watch import Belief, Choice, Look, choose_look, fix_covariance, flight_s, home_needed_pct

FLIGHT_PHASES = ("takeoff", "flying", "looking", "waiting", "home")
LAST_FIXES = 20  # the newest fixes kept for the status
# the hover point follows its UGV once the UGV's belief is this share of the colour footprint's
# narrower side away from it: the marker then still lies well inside the frame
FOLLOW_SHARE = 0.25


@dataclass
class Leg:
    """One look flown."""

    number: int
    look: Look
    started_s: float
    battery_start_pct: float
    hover_from_s: float | None = None  # when the link reached the hover
    ended_s: float | None = None
    fixes: int = 0
    accepted: int = 0
    follows: int = 0  # times the hover point moved on after the driving UGV

    def as_dict(self) -> dict:
        lk = self.look
        return {"number": self.number, "ugv": lk.ugv, "hover_xyz_m": [round(v, 3) for v in lk.hover_xyz],
                "sigma_m": round(lk.sigma_m, 4), "planned_flight_s": round(lk.flight_s, 2),
                "started_s": round(self.started_s, 3), "ended_s": None if self.ended_s is None else round(self.ended_s, 3),
                "battery_start_pct": _pct(self.battery_start_pct), "fixes": self.fixes, "accepted": self.accepted,
                "follows": self.follows}


@dataclass
class Watch:
    """One mission's watch; `update` once a tick during the exploration."""

    params: SurveyParams
    camera: CameraFov  # the colour camera, whose footprint must hold the marker
    area: tuple[float, float]
    home_xy: tuple[float, float]
    yaw_rad: float  # the survey's heading, held on every leg
    fly: Callable[[SurveyPlan, bool], None]  # (plan, ends in a hover) to the link
    phase: str = "off"  # off | takeoff | flying | looking | waiting | home | landed
    why: str = ""  # the last decision's reason (why this look, why none, why it landed)
    legs: list[Leg] = field(default_factory=list)
    accepted: int = 0
    rejected: int = 0
    reanchors: int = 0
    last_fixes: list[dict] = field(default_factory=list)
    battery_landed_pct: float | None = None
    ended_s: float | None = None
    newest_fix: dict[str, tuple[int, PoseFix]] = field(default_factory=dict)  # UGV -> (its count, its newest accepted fix)
    _last_fix_s: dict[str, float] = field(default_factory=dict)
    _hover_xyz: tuple[float, ...] = ()  # where the survey's hover was (the way home before any look)
    closing: set[str] | None = None  # after the exploration: the UGVs its closing round looked at (None before)

    def __post_init__(self) -> None:
        self._hover_xyz = (*self.home_xy, self.params.watch_height_m)

    @property
    def flying(self) -> bool:
        return self.phase in FLIGHT_PHASES

    @property
    def looking(self) -> bool:
        """Colour frames now are for a sighting: the UAV hovers over its target."""
        return self.phase == "looking"

    @property
    def target(self) -> str | None:
        return (self.legs[-1].look.ugv or None) if self.legs and self.phase in ("takeoff", "flying", "looking") else None

    def update(self, now: float, *, link_phase: str, here_xyz, beliefs: Mapping[str, Belief] | None,
               battery_pct: float, drain_pct_s: float, battery_low: bool) -> str | None:
        """One tick: what the link did, and the next look when one is due (`beliefs` None: the
        exploration has not started, the UAV hovers where the survey ended). Returns a message for
        the mission's log when something changed."""
        if self.phase in ("off", "landed"):
            return None
        if link_phase in ("done", "aborted", "failed", "interrupted", "interrupted_wait"):
            return self._landed(now, battery_pct, link_phase)
        if self.phase == "home" or link_phase not in ("hover", "survey", "takeoff"):
            return None  # on the way home, or the link taking off / recovering: nothing to decide
        here = np.asarray(here_xyz, float)
        if battery_low:
            return self.go_home(now, "the vehicle reports its battery low")
        if math.isfinite(battery_pct) and battery_pct - home_needed_pct(
                here, self.home_xy, drain_pct_s=drain_pct_s, params=self.params) < self.params.watch_reserve_pct:
            return self.go_home(now, f"battery {battery_pct:.0f} % at uav.watch_reserve_pct = "
                                     f"{self.params.watch_reserve_pct:g} % with the way home")
        if beliefs is None:
            return None
        leg = self.legs[-1] if self.legs else None
        if leg is not None and leg.look.ugv and self.phase in ("flying", "looking") and link_phase in ("hover", "survey"):
            self._follow(leg, beliefs)
        if link_phase != "hover":
            return None
        if self.phase in ("takeoff", "flying") and leg is not None:
            leg.hover_from_s = now
            self.phase = "looking"
            return None
        if self.phase == "looking" and leg is not None:
            if leg.hover_from_s is not None and now - leg.hover_from_s < leg.look.hover_s:
                return None
            leg.ended_s = now
        choice = self._choose(here, beliefs, battery_pct, drain_pct_s)
        if choice.look is None:
            if choice.why.startswith("battery"):
                return self.go_home(now, choice.why)
            if self.closing is not None:
                return self.go_home(now, f"the exploration ended ({choice.why})")
            was, self.phase, self.why = self.phase, "waiting", choice.why
            return None if was == "waiting" else f"watch waits in the air: {choice.why}"
        return self._fly_look(now, choice, battery_pct, start=here)

    def hovering(self, here_xyz) -> str:
        """The survey's last flight ended in a hover at `here_xyz`: the UAV waits there for the
        exploration (`update` with no beliefs keeps the battery's watch meanwhile)."""
        self.phase, self.why = "waiting", "the survey ended in a hover: waiting for the exploration"
        self._hover_xyz = tuple(float(v) for v in here_xyz)
        return f"the UAV hovers where the survey ended, {self._hover_xyz[2]:.2f} m up: waiting for the exploration"

    def begin(self, now: float, *, here_xyz, beliefs: Mapping[str, Belief], battery_pct: float,
              drain_pct_s: float) -> str | None:
        """The exploration started: the first look, flown on from the survey's hover or with a
        take-off (or say why none)."""
        here = np.asarray(here_xyz, float)
        if self.phase in ("home", "landed"):  # the survey's hover ended before the exploration: not taken up again
            return f"watch not flown: {self.why}"
        choice = self._choose(here, beliefs, battery_pct, drain_pct_s)
        if self.phase == "waiting":  # in the air since the survey
            if choice.look is not None:
                return self._fly_look(now, choice, battery_pct, start=here)
            if choice.why.startswith("battery"):
                return self.go_home(now, choice.why)
            self.why = choice.why
            return f"watch waits in the air: {choice.why}"
        if choice.look is None and choice.why.startswith("battery"):
            self.phase, self.why = "landed", choice.why
            return f"watch not flown: {choice.why}"
        if choice.look is None:  # nothing uncertain yet: up above home, the next tick decides
            look = Look("", (self.home_xy[0], self.home_xy[1], self.params.watch_height_m), 0.0, 0.0, 0.0, 0.0,
                        0.0, 0.0)
            choice = Choice(look, choice.why)
        return self._fly_look(now, choice, battery_pct, start=None)

    def end(self, now: float, *, here_xyz, beliefs: Mapping[str, Belief], battery_pct: float,
            drain_pct_s: float) -> str | None:
        """The exploration ended, the UGVs stand: the closing round (the module docstring), then home."""
        if not self.flying or self.phase == "home":
            return None
        self.closing = set()
        if self.phase in ("takeoff", "flying", "looking") and self.target is not None:
            self.closing.add(self.target)
            self.why = f"the exploration ended: the look at {self.target} first"
            return f"the exploration ended: the watch finishes its look at {self.target} before the closing round"
        choice = self._choose(np.asarray(here_xyz, float), beliefs, battery_pct, drain_pct_s)
        if choice.look is None:
            return self.go_home(now, f"the exploration ended ({choice.why})")
        return self._fly_look(now, choice, battery_pct, start=np.asarray(here_xyz, float))

    def go_home(self, now: float, why: str) -> str | None:
        """Fly home and land (the exploration ended, the battery reached the reserve)."""
        if not self.flying or self.phase == "home":
            return None
        if self.legs and self.legs[-1].ended_s is None:
            self.legs[-1].ended_s = now
        self.phase, self.why = "home", why
        here = self.legs[-1].look.hover_xyz if self.legs else self._hover_xyz
        self.fly(self._plan(np.array([self.home_xy[0], self.home_xy[1], here[2]]), np.asarray(here, float)), False)
        return f"watch ends, the UAV flies home and lands: {why}"

    def fixed(self, name: str, fix: PoseFix, outcome: FixOutcome) -> str:
        """A sighting of `name` went to the fleet: `outcome` is its FixOutcome."""
        stamp_s = fix.stamp_s
        leg = self.legs[-1] if self.legs else None
        if leg is not None and leg.look.ugv == name:
            leg.fixes += 1
            leg.accepted += int(outcome.accepted)
        if outcome.accepted:
            self.accepted += 1
            self.newest_fix[name] = (self.accepted, fix)
            self.reanchors += int(bool(outcome.reanchored))
        else:
            self.rejected += 1
        self.last_fixes.append({"ugv": name, "stamp_s": round(stamp_s, 3), "accepted": bool(outcome.accepted),
                                "reason": outcome.reason, "correction_m": _rounded(outcome.correction_m, 4),
                                "correction_deg": _rounded(outcome.correction_deg, 2),
                                "reanchored": bool(outcome.reanchored)})
        del self.last_fixes[:-LAST_FIXES]
        verdict = "accepted" if outcome.accepted else "rejected"
        text = (f"UAV fix of {name} {verdict} ({outcome.reason}): correction {100 * outcome.correction_m:.1f} cm, "
                f"{outcome.correction_deg:.1f} deg")
        return text + ("; merged map re-anchored" if outcome.reanchored else "")

    def sightings(self, dets: FrameDetections, T_map_camera: np.ndarray, stamp_s: float, *, names: Mapping[int, str],
                  estimates: Mapping[int, UgvPoseEstimate], localization: LocalizationParams) -> list[tuple[str, PoseFix]]:
        """The fixes a colour frame of a look makes, each due (`due`): every marker of a UGV in
        `names` (marker id -> UGV) seen once in it and localized in the survey (`estimates`) is a
        single-frame pose of that UGV at the capture `stamp_s`, placed through `T_map_camera`,
        its covariance from the survey's estimate (pipeline/watch.py `fix_covariance`)."""
        out = []
        for d in dets.detections:
            name, est = names.get(d.marker_id), estimates.get(d.marker_id)
            if name is None or est is None or d.marker_id in dets.duplicate_ids:
                continue
            taken = marker_in_map(d, T_map_camera, localization)
            if taken is None or not self.due(name, stamp_s):
                continue
            x, y, yaw = ugv_from_marker(taken[0], localization)
            out.append((name, PoseFix(stamp_s, x, y, yaw, fix_covariance(est.covariance, est.readings, self.params))))
        return out

    def due(self, name: str, stamp_s: float) -> bool:
        """A sighting of `name` captured at `stamp_s` is to be fused (`watch_fix_period_s` since its last)."""
        last = self._last_fix_s.get(name)
        if last is not None and abs(stamp_s - last) < self.params.watch_fix_period_s:
            return False
        self._last_fix_s[name] = stamp_s
        return True

    def report(self) -> dict:
        """The report's `exploration.watch`."""
        return {"legs_flown": sum(1 for leg in self.legs if leg.look.ugv), "fixes_accepted": self.accepted,
                "fixes_rejected": self.rejected, "reanchors": self.reanchors,
                "battery_at_landing_pct": _pct(self.battery_landed_pct), "phase": self.phase, "why": self.why,
                "ended_s": None if self.ended_s is None else round(self.ended_s, 3),
                "legs": [leg.as_dict() for leg in self.legs if leg.look.ugv]}

    def _follow(self, leg: Leg, beliefs: Mapping[str, Belief]) -> None:
        """The target drives on: once its belief is FOLLOW_SHARE of the footprint's narrower side
        away from the hover point, the leg is flown on to where it is now (the same look)."""
        b = beliefs.get(leg.look.ugv)
        if b is None:
            return
        x, y, h = leg.look.hover_xyz
        m = self.params.margin_m
        to = (min(max(b.x, m), self.area[0] - m), min(max(b.y, m), self.area[1] - m))
        if math.hypot(to[0] - x, to[1] - y) < FOLLOW_SHARE * min(self.camera.footprint(h)):
            return
        leg.look = replace(leg.look, hover_xyz=(float(to[0]), float(to[1]), h))
        leg.follows += 1
        self.fly(self._plan(np.array([to[0], to[1], h]), np.array([x, y, h])), True)

    def _choose(self, here: np.ndarray, beliefs: Mapping[str, Belief], battery_pct: float, drain: float) -> Choice:
        if self.closing is not None:  # the closing round looks at each UGV once
            beliefs = {n: b for n, b in beliefs.items() if n not in self.closing}
        return choose_look(beliefs, here_xyz=here, home_xy=self.home_xy, area=self.area, battery_pct=battery_pct,
                           drain_pct_s=drain, params=self.params, camera=self.camera, board_m=BOARD_SIZE_M)

    def _fly_look(self, now: float, choice: Choice, battery_pct: float, *, start: np.ndarray | None) -> str:
        """Fly `choice`'s look on from `start` in the air, or (None) with a take-off at home."""
        look = choice.look
        assert look is not None
        if self.closing is not None:
            self.closing.add(look.ugv)
        self.legs.append(Leg(len(self.legs) + 1, look, now, battery_pct))
        self.phase, self.why = ("flying" if start is not None else "takeoff"), choice.why
        self.fly(self._plan(np.asarray(look.hover_xyz, float),
                            np.array([self.home_xy[0], self.home_xy[1], 0.0]) if start is None else start), True)
        if not look.ugv:
            return f"watch takes off above home: {choice.why}"
        return (f"watch look {len(self.legs)} at {look.ugv}: 1-sigma {100 * look.sigma_m:.1f} cm, hover at "
                f"({look.hover_xyz[0]:.2f}, {look.hover_xyz[1]:.2f}) m, {look.hover_xyz[2]:.2f} m up, "
                f"battery {battery_pct:.0f} % (about {look.needed_pct:.1f} % with the way home)")

    def _plan(self, to: np.ndarray, start: np.ndarray) -> SurveyPlan:
        """A one-waypoint flight to `to` (lane -1: no survey lane), at the transit speed."""
        speed = self.params.transit_speed_mps
        duration = flight_s(start, to, speed, FlightLimits())
        return SurveyPlan(to.reshape(1, 3).copy(), np.array([-1]), np.array([speed]),
                          np.array([start[0], start[1], 0.0]), self.yaw_rad, 0, 0.0, (0.0, 0.0),
                          float(np.linalg.norm(to - start)), duration)

    def _landed(self, now: float, battery_pct: float, link_phase: str) -> str:
        was = self.phase
        if self.legs and self.legs[-1].ended_s is None:
            self.legs[-1].ended_s = now
        self.phase, self.ended_s = "landed", now
        self.battery_landed_pct = battery_pct
        if was != "home":
            self.why = (f"the flight ended in link phase {link_phase} (PX4 or the operator took the vehicle, "
                        "or the mission stopped it)")
        return f"watch over: UAV landed ({self.why}), battery {battery_pct:.0f} %"


def _pct(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), 1)


def _rounded(v, digits: int) -> float | None:
    return None if v is None or not math.isfinite(float(v)) else round(float(v), digits)
