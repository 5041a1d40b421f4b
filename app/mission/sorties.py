"""The survey against the battery: its flight time, the battery's endurance, and sorties.

The plan's estimated flight time (pipeline/survey.py) is set against what the battery gives:
the charge the vehicle reports (BATTERY_STATUS), down to a reserve kept for the way home and the
landing, at the drain measured in this console's flights (battery % per second in the air), or,
before any flight, a nominal drain from the airframe's hover current on the pack's capacity
(PX4's BAT1_CAPACITY, read over MAVLink with the failsafe thresholds BAT_LOW_THR and BAT_CRIT_THR,
app/mavlink/link.py). A plan that does not fit is flown as sorties: each a whole flight from the
take-off point over consecutive lanes and home, then a wait for a battery swap (the operator
confirms it on the console; a headless mission takes off again as soon as the vehicle reports the
charge the next sortie needs), then the next sortie. Readings and the obstacle map live in the
mission and are kept. PX4's failsafes are not overruled: a battery failsafe in a sortie interrupts
the survey as it always did.

Everything here reads only the link's telemetry and parameters and the mission's clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from app.config import Config
from app.mavlink.link import UavLink
from app.mission.events import BatteryPlan, Check, Level, SortieInfo
from pipeline.survey import (CameraFov, Sortie, SortieError, SurveyPlan, endurance_s, fit_hints, sortie_plan,
                            split_sorties)

# the reserve is never under PX4's low-battery threshold plus this [%]: a planned sortie must land
# before PX4's low-battery failsafe fires (it would take the vehicle over on the way home)
FAILSAFE_MARGIN_PCT = 5.0
# a measured drain is used once the reported charge fell this much [%] in the air: the charge
# comes in whole percent, so a shorter record is mostly rounding
MIN_MEASURED_DROP_PCT = 3.0


@dataclass
class DrainLog:
    """The battery's drain measured in flight: charge lost [%] over time in the air [s], between
    steps of the reported charge (whole percent) so that the rounding cancels. One per console,
    shared by its missions (the same vehicle), so that the preflight of the next mission uses it."""

    drop_pct: float = 0.0
    air_s: float = 0.0

    def drain_pct_s(self) -> float | None:
        return self.drop_pct / self.air_s if self.drop_pct >= MIN_MEASURED_DROP_PCT and self.air_s > 0 else None


@dataclass(frozen=True)
class Endurance:
    """What the battery gives now: `first_s` [s] of flight from the pack in the vehicle, `full_s`
    from a full one, each down to `reserve_pct`; None where the drain is not known."""

    charge_pct: float
    drain_pct_s: float | None
    source: str  # where the drain comes from
    reserve_pct: float
    first_s: float | None
    full_s: float | None


def endurance(link: UavLink, config: Config, log: DrainLog) -> Endurance | None:
    """The battery's endurance from the link's battery report and PX4's parameters (None before a
    battery report)."""
    charge = link.telemetry.battery_pct
    if not math.isfinite(charge):
        return None
    m = config.mission
    low = link.params.get("BAT_LOW_THR")
    reserve = m.battery_reserve_pct if low is None else max(m.battery_reserve_pct, 100 * low + FAILSAFE_MARGIN_PCT)
    drain, source = log.drain_pct_s(), ""
    if drain is not None:
        source = f"measured over {log.air_s / 60:.1f} min in the air"
    else:
        cap = link.params.get("BAT1_CAPACITY")
        if cap is not None and cap > 0:
            drain = m.hover_current_a / (cap / 1000.0) / 3600.0 * 100.0
            source = f"nominal: mission.hover_current_a {m.hover_current_a:g} A on BAT1_CAPACITY {cap:.0f} mAh"
        else:
            source = ("unknown: BAT1_CAPACITY not read from the vehicle" if cap is None
                      else "unknown: BAT1_CAPACITY not set on the vehicle") + ", no flight measured yet"
    if drain is None:
        return Endurance(charge, None, source, reserve, None, None)
    return Endurance(charge, drain, source, reserve, endurance_s(charge, drain, reserve),
                     endurance_s(100.0, drain, reserve))


def split(plan: SurveyPlan, e: Endurance | None) -> tuple[list[Sortie], str | None]:
    """The plan's sorties for endurance `e`, and a warning (or None). One sortie when the drain is
    not known. When the pack in the vehicle cannot fly the first sortie the split is made for full
    packs and the warning says that PX4's battery failsafe will end the first; SortieError when a
    lane alone needs more than a full pack."""
    if e is None or e.first_s is None or e.full_s is None or e.drain_pct_s is None:
        return split_sorties(plan, math.inf, math.inf), None
    try:
        return split_sorties(plan, e.first_s, e.full_s), None
    except SortieError:
        sorties = split_sorties(plan, e.full_s, e.full_s)  # raises when even a full pack is short
        need = e.reserve_pct + sorties[0].plan.duration_s * e.drain_pct_s
        return sorties, (f"the battery reads {e.charge_pct:.0f} %, sortie 1 needs {need:.0f} %: "
                         "PX4's battery failsafe will end it (swap the battery first)")


def _minutes(s: float) -> str:
    return f"{s / 60:.0f} min" if s >= 120 else f"{s:.0f} s"


def _lanes(lanes: tuple[int, ...]) -> str:
    return f"lane {lanes[0] + 1}" if len(lanes) == 1 else f"lanes {lanes[0] + 1}-{lanes[-1] + 1}"


@dataclass
class _Flown:
    """One sortie as flown: its times on the mission clock and the charge at take-off and landing."""

    sortie: Sortie
    armed_s: float | None = None
    disarmed_s: float | None = None
    charge_start: float | None = None
    charge_end: float | None = None

    def info(self) -> SortieInfo:
        flown = None if self.armed_s is None or self.disarmed_s is None else round(self.disarmed_s - self.armed_s, 1)
        return SortieInfo(self.sortie.number, tuple(k + 1 for k in self.sortie.lanes),
                          round(self.sortie.plan.duration_s, 1), flown,
                          None if self.armed_s is None else round(self.armed_s, 3),
                          None if self.disarmed_s is None else round(self.disarmed_s, 3),
                          self.charge_start, self.charge_end)


@dataclass
class Sorties:
    """The survey's flights. `launch` takes the whole plan; `update` (each tick while the survey
    runs) splits it once the vehicle has reported its battery and parameters, flies each sortie
    and waits for a swap between them; `between` tells the mission that the link's end is a
    sortie's, not the survey's."""

    config: Config
    link: UavLink
    log: DrainLog
    fly: Callable[[SurveyPlan, bool], None]  # (a flight, it is the survey's last) to the link; starts the cameras
    event: Callable[[Level, str], None]  # (level, message) to the mission's log
    attended: bool = False  # an operator confirms each swap (the console); else the charge alone decides
    plan: SurveyPlan | None = None
    sorties: list[Sortie] = field(default_factory=list)
    flown: list[_Flown] = field(default_factory=list)
    state: str = "idle"  # idle | pending (battery not yet known) | flying | swap (waiting for one) | done
    swap_confirmed: bool = False
    _launched_s: float = 0.0
    _step: tuple[float, float] | None = None  # (time, charge) of the newest step of the charge in the air
    _armed: bool = False
    _memo: tuple | None = None  # (key, sorties and warning, or the SortieError's text) of the last split_cached

    def split_cached(self, plan: SurveyPlan, e: Endurance | None) -> tuple[list[Sortie], str | None]:
        """`split` remembered for the plan and the endurance to the second: the status (20 Hz on the
        console) asks for it on every sample, and a 50-lane plan takes tens of ms to split."""
        key = (id(plan), plan.duration_s, None if e is None else
               (None if e.first_s is None else round(e.first_s), None if e.full_s is None else round(e.full_s)))
        if self._memo is None or self._memo[0] != key:
            try:
                self._memo = (key, split(plan, e), None)
            except SortieError as exc:
                self._memo = (key, None, str(exc))
        if self._memo[2] is not None:
            raise SortieError(self._memo[2])
        return self._memo[1]

    # --- commands -------------------------------------------------------------------------------

    def launch(self, plan: SurveyPlan, now: float) -> None:
        self.plan, self.sorties, self.flown = plan, [], []
        self.state, self.swap_confirmed, self._launched_s = "pending", False, now

    def confirm_swap(self) -> str | None:
        """The operator says the battery was swapped: None when the next sortie takes off, else why
        it cannot (not waiting for a swap; the charge the vehicle reports is short of what it needs)."""
        if self.state != "swap":
            return f"no battery swap is awaited (sorties {self.state})"
        need = self.needed_pct()
        charge = self.link.telemetry.battery_pct
        if need is not None and not (charge >= need):
            return (f"the vehicle reports {charge:.0f} %, sortie {len(self.flown) + 1} needs {need:.0f} %: "
                    "swap the battery (or wait for its report)")
        self.swap_confirmed = True
        return None

    # --- each tick ------------------------------------------------------------------------------

    def update(self, now: float) -> None:
        self._measure(now)
        if self.state == "pending" and self._battery_known(now):
            self._split()
        elif self.state == "swap":
            need = self.needed_pct()
            charge = self.link.telemetry.battery_pct
            ready = self.swap_confirmed if self.attended else (need is None or charge >= need)
            if ready and self.link.telemetry.link_up and not self.link.telemetry.armed:
                self._fly_next()

    def between(self) -> bool:
        """The link's flight is over: True when another sortie follows (the survey goes on)."""
        # the last flight may end in a hover (the watch takes it on): the others land for their swap
        if self.state == "flying" and self.link.phase in ("done", "hover") and len(self.flown) == len(self.sorties):
            self.state = "done"
        elif self.state == "flying" and self.link.phase == "done":
            self.state = "swap"
            self.swap_confirmed = False
            self._resplit()
            last = self.flown[-1]
            nxt = self.sorties[len(self.flown)]
            need = self.needed_pct()
            who = "confirm the swap on the console" if self.attended else "taking off when the vehicle reports it"
            self.event("warning", f"sortie {last.sortie.number} of {len(self.sorties)} landed ({_lanes(last.sortie.lanes)}, "
                                  f"{last.sortie.plan.duration_s:.0f} s planned): swap the battery for sortie "
                                  f"{nxt.number} ({_lanes(nxt.lanes)}" + (f", needs {need:.0f} %" if need else "")
                                  + f"); {who}")
        return self.state in ("pending", "swap")

    # --- what it knows --------------------------------------------------------------------------

    def needed_pct(self) -> float | None:
        """The charge [%] the next sortie needs (None: the drain is not known)."""
        e = endurance(self.link, self.config, self.log)
        if e is None or e.drain_pct_s is None or len(self.flown) >= len(self.sorties):
            return None
        return min(100.0, e.reserve_pct + self.sorties[len(self.flown)].plan.duration_s * e.drain_pct_s)

    def fraction(self, link_fraction: float) -> float:
        """0..1 of the whole survey flown: the sorties landed, the current one's share by its plan."""
        if not self.sorties:
            return link_fraction if self.state != "pending" else 0.0
        total = sum(s.plan.duration_s for s in self.sorties)
        done = sum(f.sortie.plan.duration_s for f in self.flown[:-1])
        if self.flown:
            current = self.flown[-1].sortie.plan.duration_s
            done += current if self.state == "swap" else link_fraction * current
        return done / total if total > 0 else 0.0

    def status(self, *, survey_plan: SurveyPlan | None, hints: tuple[str, ...]) -> BatteryPlan | None:
        """The battery plan the status shows: the launched survey's sorties, or before a launch the
        plan the console would fly (`survey_plan`) split by the battery now."""
        e = endurance(self.link, self.config, self.log)
        plan = self.plan or survey_plan
        if plan is None:
            return None
        if self.sorties:
            infos = tuple(f.info() for f in self.flown) + tuple(
                _Flown(s).info() for s in self.sorties[len(self.flown):])
        else:
            try:
                infos = tuple(_Flown(s).info() for s in self.split_cached(plan, e)[0])
            except SortieError:
                infos = ()
        return BatteryPlan(round(plan.duration_s, 1), None if e is None or e.first_s is None else round(e.first_s, 1),
                           None if e is None or e.full_s is None else round(e.full_s, 1),
                           None if e is None else round(e.reserve_pct, 1),
                           None if e is None or e.drain_pct_s is None else round(e.drain_pct_s, 5),
                           "no battery report" if e is None else e.source, infos, hints,
                           len(self.flown) if self.flown else None, self.state == "swap", self.needed_pct()
                           if self.state == "swap" else None)

    def summary(self) -> dict:
        """The report's `survey.sorties` and the drain it used."""
        e = endurance(self.link, self.config, self.log)
        return {"sorties": [f.info().as_dict() for f in self.flown],
                "sorties_planned": len(self.sorties),
                "drain_pct_s": None if e is None or e.drain_pct_s is None else round(e.drain_pct_s, 5),
                "drain_source": None if e is None else e.source,
                "reserve_pct": None if e is None else round(e.reserve_pct, 1)}

    # --- inside ---------------------------------------------------------------------------------

    def _battery_known(self, now: float) -> bool:
        """A battery report, and each battery parameter answered or given up; or the vehicle not
        heard within the connect time-out (the link then fails the flight as it always did)."""
        if now - self._launched_s > self.config.mavlink.connect_timeout_s:
            return True
        tel = self.link.telemetry
        return math.isfinite(tel.battery_pct) and self.link.params_settled()

    def _split(self) -> None:
        assert self.plan is not None
        e = endurance(self.link, self.config, self.log)
        try:
            self.sorties, warning = split(self.plan, e)
        except SortieError as exc:
            self.sorties, warning = split_sorties(self.plan, math.inf, math.inf), f"{exc}: flown as one flight"
        if warning:
            self.event("warning", warning)
        if len(self.sorties) > 1:
            self.event("info", f"survey in {len(self.sorties)} sorties (" + ", ".join(
                f"{s.number}: {_lanes(s.lanes)}, {s.plan.duration_s:.0f} s" for s in self.sorties)
                + f"); battery {describe(e)}")
        self._fly_next()

    def _resplit(self) -> None:
        """The lanes left, split again for full packs at the drain known now (a flight has just
        measured it): the first split may have used the nominal one."""
        e = endurance(self.link, self.config, self.log)
        if self.plan is None or e is None or e.full_s is None:
            return
        left = [k for s in self.sorties[len(self.flown):] for k in s.lanes]
        try:
            again = split_sorties(sortie_plan(self.plan, left), e.full_s, e.full_s)
        except SortieError:
            return  # the split made before still stands: PX4's failsafe guards a sortie that runs short
        n = len(self.flown)
        renumbered = [Sortie(n + s.number, s.lanes, s.plan) for s in again]
        if [s.lanes for s in renumbered] != [s.lanes for s in self.sorties[n:]]:
            self.event("info", f"lanes left split again at the measured drain ({e.drain_pct_s:.3f} %/s): "
                               + ", ".join(f"{s.number}: {_lanes(s.lanes)}" for s in renumbered))
        self.sorties = self.sorties[:n] + renumbered

    def _fly_next(self) -> None:
        sortie = self.sorties[len(self.flown)]
        self.flown.append(_Flown(sortie))
        self.state = "flying"
        self.fly(sortie.plan, len(self.flown) == len(self.sorties))
        if len(self.sorties) > 1:
            self.event("info", f"sortie {sortie.number} of {len(self.sorties)} taking off ({_lanes(sortie.lanes)})")

    def _measure(self, now: float) -> None:
        """The flown sorties' times and charges, and the drain in the air (DrainLog)."""
        tel = self.link.telemetry
        if self.flown and tel.armed != self._armed:
            f = self.flown[-1]
            if tel.armed and f.armed_s is None:
                f.armed_s, f.charge_start = now, _charge(tel.battery_pct)
            elif not tel.armed and f.armed_s is not None:
                f.disarmed_s, f.charge_end = now, _charge(tel.battery_pct)
        self._armed = tel.armed
        pct = tel.battery_pct
        if not (tel.airborne and math.isfinite(pct)):
            self._step = None
            return
        if self._step is None:
            self._step = (math.nan, pct)  # the first step in the air starts the record
        elif pct != self._step[1]:
            t0, p0 = self._step
            if pct < p0 and math.isfinite(t0):
                self.log.drop_pct += p0 - pct
                self.log.air_s += now - t0
            self._step = (now, pct)


def _charge(pct: float) -> float | None:
    return pct if math.isfinite(pct) else None


def describe(e: Endurance | None) -> str:
    if e is None:
        return "not reported yet"
    if e.first_s is None:
        return f"{e.charge_pct:.0f} %, endurance {e.source}"
    return (f"{_minutes(e.first_s)} with {e.reserve_pct:.0f} % reserve ({e.charge_pct:.0f} % now, "
            f"drain {e.drain_pct_s:.3f} %/s, {e.source})")


def preflight_check(plan: SurveyPlan, e: Endurance | None,
                    splitter: Callable[[SurveyPlan, Endurance | None], tuple[list[Sortie], str | None]] = split) -> Check:
    """The `endurance` preflight check: the survey's time against the battery's, the sorties it
    takes. Fails when the pack in the vehicle cannot fly the first sortie or a lane alone needs more
    than a full pack; an unknown drain passes (one flight, PX4's failsafes guard it). `splitter`:
    `split`, or one that remembers (Sorties.split_cached)."""
    head = f"survey {_minutes(plan.duration_s)}; battery "
    if e is None:
        return Check("endurance", False, head + "not reported yet")
    if e.first_s is None:
        return Check("endurance", True, head + f"endurance {e.source}: one flight, PX4's battery failsafe guards it")
    try:
        sorties, warning = splitter(plan, e)
    except SortieError as exc:
        return Check("endurance", False, head + f"{_minutes(e.first_s)} with {e.reserve_pct:.0f} % reserve: {exc}")
    text = head + f"{_minutes(e.first_s)} with {e.reserve_pct:.0f} % reserve"
    if len(sorties) > 1:
        text += f": {len(sorties)} sorties (" + ", ".join(_lanes(s.lanes) for s in sorties) + ") with battery swaps"
    return Check("endurance", warning is None, text + (f"; {warning}" if warning else ""))


def hints(config: Config, area, start_xy, cameras: list[CameraFov], plan: SurveyPlan,
          e: Endurance | None) -> tuple[str, ...]:
    """What would make the survey fit one battery (empty when it does, or the drain is unknown)."""
    if e is None or e.full_s is None or plan.duration_s <= e.full_s:
        return ()
    loc = config.localization
    return tuple(h.text for h in fit_hints(area, config.uav, cameras=cameras, start_xy=start_xy, budget_s=e.full_s,
                                           min_readings=loc.min_readings, min_seconds=loc.min_seconds,
                                           limits=plan.limits))
