"""Re-looks: when the survey ends with a UGV short of marker readings (or never seen), the UAV
flies a short pattern over where that marker should be, then the mission decides again.

Where to look, per UGV short of readings, from what the mission itself knows:
- seen at least once: a square of `relook.box_m` centred on the newest reading of its marker;
- never seen: the site file's `expected_area` for it, else the rectangle around the cells of the
  area no processed colour frame covered (frames lost or never taken there: the only places a
  marker can have been missed). Every cell covered and still never seen: nothing to look at again.

A re-look is one flight of the survey's own kind (app/mission/uav.py, app/mavlink/link.py: take-off,
offboard setpoints or a PX4 mission, landing at home) at the survey height and speeds, flown only
while `relook.max_flights` allows and the battery is predicted to keep `relook.min_battery_pct`
at its end: the charge now less the planned duration times the one drain the sorties know
(app/mission/sorties.py: measured in this console's flights across swaps, else nominal). Each flight is kept with why it was flown and the readings before and after,
for the status, the events and the report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from app.site import BOARD_SIZE_M, Site
from pipeline.relook import Coverage, RelookParams, RelookTarget, clipped, ground_footprint, plan_relook, square_at
from pipeline.survey import CameraFov, SurveyParams, SurveyPlan



@dataclass(frozen=True)
class ShortUgv:
    """A UGV the survey left without a pose, as the localization reports it."""

    name: str
    marker_id: int
    readings: int
    reason: str  # the localization's own words ("marker 7: 6 readings, needs at least 10")
    last_seen: tuple[float, float] | None  # [m] its marker's newest reading in map (None: never seen)


@dataclass
class RelookFlight:
    """One re-look flight: what for, over what, and what it gave."""

    number: int  # 1, 2, ...
    ugvs: tuple[str, ...]
    markers: tuple[int, ...]  # their marker ids, in the same order
    why: dict[str, str]  # UGV -> why it was short when the flight was decided
    targets: tuple[RelookTarget, ...]
    plan: SurveyPlan
    started_s: float
    battery_start_pct: float
    battery_needed_pct: float  # predicted use over the plan
    readings_before: dict[str, int]
    ended_s: float | None = None
    battery_end_pct: float | None = None
    readings_after: dict[str, int] = field(default_factory=dict)
    localized: tuple[str, ...] = ()  # of `ugvs`, localized when it ended

    def summary(self) -> str:
        """The flight as one line: for whom, where and why; with its outcome once it ended."""
        text = f"re-look {self.number} for " + " and ".join(f"{t.ugv} ({t.why})" for t in self.targets)
        if self.ended_s is None:
            return text
        counts = ", ".join(f"{n} {self.readings_before[n]} -> {self.readings_after.get(n, 0)} readings"
                           for n in self.ugvs)
        return f"{text} in {self.ended_s - self.started_s:.0f} s: {counts}"

    def as_dict(self) -> dict:
        """The report's `survey.relooks[]` row (lengths in m, times in s)."""
        return {"number": self.number, "ugvs": list(self.ugvs), "markers": list(self.markers), "why": dict(self.why),
                "targets": [{"ugv": t.ugv, "box_m": [round(v, 3) for v in t.box], "why": t.why} for t in self.targets],
                "lanes": self.plan.n_lanes, "planned_length_m": round(self.plan.length_m, 3),
                "planned_duration_s": round(self.plan.duration_s, 2), "started_s": round(self.started_s, 3),
                "ended_s": None if self.ended_s is None else round(self.ended_s, 3),
                "duration_s": None if self.ended_s is None else round(self.ended_s - self.started_s, 3),
                "battery_start_pct": _pct(self.battery_start_pct), "battery_end_pct": _pct(self.battery_end_pct),
                "battery_needed_pct": round(self.battery_needed_pct, 1),
                "readings_before": dict(self.readings_before), "readings_after": dict(self.readings_after),
                "localized": list(self.localized)}


class Relooks:
    """The re-looks of one mission: where the colour camera looked, the flights flown, the next one."""

    def __init__(self, params: RelookParams, site: Site, survey: SurveyParams, cameras: list[CameraFov]):
        self.params = params
        self.site = site
        self.survey = survey
        self.cameras = cameras
        # a marker counts as in a frame when its whole board is: half a board in from the footprint's edge
        self.coverage = Coverage(site.area, params.cell_m, inset_m=BOARD_SIZE_M / 2)
        self.flights: list[RelookFlight] = []
        self.refused = ""  # why the last re-look wanted was not flown ("" when none was refused)

    @property
    def active(self) -> RelookFlight | None:
        """The flight under way (decided, not yet ended)."""
        return self.flights[-1] if self.flights and self.flights[-1].ended_s is None else None

    def saw(self, T_map_camera: np.ndarray, K: np.ndarray, width: int, height: int) -> None:
        """A processed colour frame looked at the floor from `T_map_camera`."""
        footprint = ground_footprint(T_map_camera, K, width, height)
        if footprint is not None:
            self.coverage.add(footprint)

    def ended(self, now_s: float, battery_pct: float, readings: dict[str, int], localized: set[str]) -> RelookFlight:
        """The flight under way is over (the link landed): what it gave."""
        flight = self.active
        assert flight is not None  # called only when one flies
        flight.ended_s = now_s
        flight.battery_end_pct = battery_pct
        flight.readings_after = {n: readings.get(n, 0) for n in flight.ugvs}
        flight.localized = tuple(n for n in flight.ugvs if n in localized)
        return flight

    def next_flight(self, short: list[ShortUgv], *, now_s: float, battery_pct: float, drain_pct_s: float | None,
                    here_xy, battery_low: bool = False) -> RelookFlight | None:
        """The re-look to fly now for the UGVs in `short`, or None with `refused` saying why not.
        `drain_pct_s`: the battery's drain [%/s] the sorties measured or took as nominal
        (app/mission/sorties.py endurance; None: not known, the flight is not refused for it);
        `battery_low`: the vehicle itself reports its charge low (BATTERY_STATUS charge_state)."""
        p = self.params
        self.refused = ""
        if len(self.flights) >= p.max_flights:
            self.refused = (f"no re-look left (relook.max_flights = {p.max_flights})" if p.max_flights
                            else "re-looks are off (relook.max_flights = 0)")
            return None
        targets, names, nowhere = self._targets(short)
        if nowhere:  # a UGV with nowhere to look for it cannot be localized: no flight would change the end
            self.refused = "nothing to look at again: " + "; ".join(nowhere)
            return None
        if not math.isfinite(battery_pct):
            self.refused = "re-look not flown: the vehicle reports no battery charge"
            return None
        if battery_low:  # PX4's own threshold: its failsafe would cut the flight short
            self.refused = f"re-look not flown: the vehicle reports its battery low ({battery_pct:.0f} %)"
            return None
        here = np.asarray(here_xy, float)[:2]
        if not np.isfinite(here).all():
            here = np.asarray(self.site.uav_start, float)
        plan = plan_relook(list(targets), self.survey, lanes=p.lanes, cameras=self.cameras, start_xy=here,
                           home_xy=self.site.uav_start)
        needed = (drain_pct_s or 0.0) * plan.duration_s
        if battery_pct - needed < p.min_battery_pct:
            self.refused = (f"re-look not flown: battery {battery_pct:.0f} % would end at about "
                            f"{battery_pct - needed:.0f} % after its {plan.duration_s:.0f} s, under "
                            f"relook.min_battery_pct = {p.min_battery_pct:g} %")
            return None
        ids = {u.name: u.marker_id for u in short}
        flight = RelookFlight(len(self.flights) + 1, tuple(names), tuple(ids[n] for n in names), {u.name: u.reason for u in short if u.name in names},
                              tuple(targets), plan, now_s, battery_pct, needed,
                              {u.name: u.readings for u in short if u.name in names})
        self.flights.append(flight)
        return flight

    def report(self) -> dict:
        """The report's `survey.relooks` (every flight) and `relook_refused` (why the last one wanted was not flown)."""
        return {"relooks": [f.as_dict() for f in self.flights], "relook_refused": self.refused or None}

    def _targets(self, short: list[ShortUgv]) -> tuple[list[RelookTarget], list[str], list[str]]:
        """(rectangles to fly over, the UGVs they serve, why a UGV has none). UGVs never seen share
        the rectangle of the unseen cells: it is flown once for all of them."""
        area, margin = self.site.area, self.survey.margin_m
        expected = {u.name: u.expected_area for u in self.site.ugvs}
        boxes: dict[tuple[float, float, float, float], tuple[list[str], str]] = {}
        nowhere: list[str] = []
        unseen = self.coverage.unseen_box()
        for u in short:
            if u.last_seen is not None:
                x, y = u.last_seen
                box, why = square_at(u.last_seen, self.params.box_m, area, margin), f"last seen at ({x:.2f}, {y:.2f}) m"
            elif (hint := expected.get(u.name)) is not None and (inside := clipped(hint, area, margin)) is not None:
                box, why = inside, "never seen: the site's expected area"
            elif unseen is not None and (inside := clipped(unseen, area, margin)) is not None:
                box, why = inside, f"never seen: the {int((~self.coverage.seen).sum())} cells no processed colour frame covered"
            else:
                nowhere.append(f"{u.name} (marker {u.marker_id}) never seen though processed colour frames "
                               f"covered every {self.params.cell_m:g} m cell of the area")
                continue
            boxes.setdefault(box, ([], why))[0].append(u.name)
        targets = [RelookTarget(", ".join(names), box, why) for box, (names, why) in boxes.items()]
        return targets, [n for names, _ in boxes.values() for n in names], nowhere

    def said(self) -> str:
        """Every flight and why no further one was flown, for a failure's reason."""
        parts = [f.summary() for f in self.flights] + ([self.refused] if self.refused else [])
        n = len(self.flights)
        return f"after {n} re-look{'s' if n != 1 else ''}: " + "; ".join(parts)


def _pct(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), 1)
