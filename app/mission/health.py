"""What the operator must see before and during a mission: preflight checks and alarms.

Both read only what the backends report (the vehicle's MAVLink telemetry, the camera source's
frames, the UGVs' own sensor events, the fleet's bookkeeping), never the simulator's truth, so
they mean the same on real robots. The arena's walls are told apart from obstacles by the one
thing the mission knows about them: the surveyed area's boundary (app/site.py).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import numpy as np

from app.mavlink.transport import mavlink2 as mav
from app.mission.events import Alarm, Check, Level, Severity
from pipeline.obstacle_map import TallStructures

CONTACT_HOLD_S = 5.0  # a bumper reports presses, not releases: its alarm holds this long after the last one


def preflight(tel, *, now_s: float, min_battery_pct: float, link_timeout_s: float,
              frames_seen_s: dict[str, float], camera_timeout_s: float,
              commands: dict[str, str | None]) -> list[Check]:
    """The checks before a launch, from the link's telemetry `tel` (app/mavlink/link.Telemetry,
    its times on our clock), when colour and depth frames last arrived (`frames_seen_s`) and, per
    UGV, why it could not be commanded (`commands`, None: it can; Ugv.check_commands)."""
    pct = tel.battery_pct
    if not math.isfinite(pct):
        battery = Check("battery", False, "no battery report from the vehicle")
    else:
        battery = Check("battery", pct >= min_battery_pct,
                        f"{pct:.0f} % ({'>=' if pct >= min_battery_pct else 'below'} {min_battery_pct:.0f} % "
                        "needed to launch)")
    hb = now_s - tel.heartbeat_heard_s if math.isfinite(tel.heartbeat_heard_s) else math.inf
    link = Check("link", bool(tel.link_up and hb <= link_timeout_s),
                 f"heartbeat {hb:.1f} s ago" if math.isfinite(hb) else "no heartbeat from the vehicle yet")
    pos_age = now_s - tel.position_heard_s if math.isfinite(tel.position_heard_s) else math.inf
    est_ok = pos_age <= link_timeout_s and bool(np.isfinite(tel.position_enu).all())
    estimate = Check("estimate", est_ok,
                     f"local position {pos_age:.1f} s old" if math.isfinite(pos_age)
                     else "PX4 reports no local position estimate yet")
    ages = {k: now_s - t if math.isfinite(t) else math.inf for k, t in frames_seen_s.items()}
    stale = [k for k, a in ages.items() if a > camera_timeout_s]
    camera = Check("camera", not stale,
                   "; ".join(f"{k} {'last frame %.1f s ago' % a if math.isfinite(a) else 'no frame yet'}"
                             for k, a in ages.items()))
    refused = [why for why in commands.values() if why is not None]
    drivable = Check("commands", not refused, "; ".join(refused) if refused else
                     f"{', '.join(commands) or 'no UGV'}: commands would be heard")
    return [battery, link, estimate, camera, drivable]


def failed_checks(checks: list[Check]) -> str:
    """The 409 detail of a refused launch: every failed check by name."""
    return "; ".join(f"{c.name}: {c.detail}" for c in checks if not c.ok)


def wanted_alarms(tel, *, now_s: float, estopped: bool, fleet) -> dict[str, tuple[Severity, str]]:
    """Alarm id -> (severity, text) for every cause active now."""
    out: dict[str, tuple[Severity, str]] = {}
    if estopped:
        out["estop"] = ("critical", "emergency stop engaged: every vehicle held at rest")
    if tel.connected and not tel.link_up:
        out["link_lost"] = ("critical", f"UAV link lost: nothing heard for {now_s - tel.last_heard_s:.0f} s")
    if tel.failsafe:
        out["px4_failsafe"] = ("critical", f"PX4 failsafe ({tel.mode})" + (f": {tel.failsafe_text}"
                                                                         if tel.failsafe_text else ""))
    if tel.link_up and tel.battery_charge_state >= mav.MAV_BATTERY_CHARGE_STATE_LOW:
        critical = tel.battery_charge_state >= mav.MAV_BATTERY_CHARGE_STATE_CRITICAL
        pct = f"{tel.battery_pct:.0f} %" if math.isfinite(tel.battery_pct) else "?"
        out["battery_low"] = ("critical" if critical else "warning",
                              f"UAV battery {'critical' if critical else 'low'}: {pct}")
    if fleet is not None:
        for a in fleet.agents.values():
            if a.lost:
                out[f"ugv_lost:{a.name}"] = ("critical", f"{a.name} lost: nothing heard from it")
            elif a.not_following:  # nothing it is told moves it, a stop included
                out[f"ugv_not_following:{a.name}"] = ("critical", f"{a.name} {a.out_reason}")
            elif not a.active:
                out[f"ugv_retired:{a.name}"] = ("warning", f"{a.name} out of the exploration: {a.out_reason}")
            if a.contact_s is not None and now_s - a.contact_s <= CONTACT_HOLD_S:
                out[f"contact:{a.name}"] = ("critical", f"{a.name} bumper pressed")
    return out


class Advisories:
    """Alarms raised from outside the mission, by what runs beside it (the console's recordings
    and their disk budget, app/export/records.py): the mission shows them among its own, with
    their events in its log. Shared by the console's missions, so a warning about the next
    mission stands on the new one. Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._wanted: dict[str, tuple[Severity, str]] = {}

    def raise_(self, aid: str, severity: Severity, text: str) -> None:
        with self._lock:
            self._wanted[aid] = (severity, text)

    def clear(self, aid: str) -> None:
        with self._lock:
            self._wanted.pop(aid, None)

    def wanted(self) -> dict[str, tuple[Severity, str]]:
        with self._lock:
            return dict(self._wanted)


class Alarms:
    """The active alarms: `update` raises those whose cause is active and clears the others, and
    tells each change to `event(level, source, message)` (the mission's log)."""

    def __init__(self, event: Callable[[Level, str, str], None]):
        self._active: dict[str, Alarm] = {}
        self._event = event

    def update(self, want: dict[str, tuple[Severity, str]], now_s: float) -> None:
        for aid in [a for a in self._active if a not in want]:
            gone = self._active.pop(aid)
            self._event("info", "alarm", f"cleared: {gone.text}")
        for aid, (severity, text) in want.items():
            old = self._active.get(aid)
            if old is None or old.severity != severity:
                self._event("error" if severity == "critical" else "warning", "alarm", text)
            self._active[aid] = Alarm(aid, severity, text, now_s if old is None else old.since_s)

    def active(self) -> list[Alarm]:
        """The active alarms, oldest first."""
        return sorted(self._active.values(), key=lambda a: a.since_s)


def wall_mask(xy: np.ndarray, area: tuple[float, float], margin_m: float,
              tall: TallStructures | None = None) -> np.ndarray:
    """(N,) bool: planar points within `margin_m` of the surveyed area's boundary, or outside it
    (the arena's walls stand on that boundary), or of a structure the UAV saw standing taller
    than the height cap (`tall`: the inner walls)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    inner = np.minimum.reduce([xy[:, 0], area[0] - xy[:, 0], xy[:, 1], area[1] - xy[:, 1]])
    out = inner <= margin_m
    if tall is not None:
        out |= tall.under(xy, margin_m)
    return out


def is_wall(cluster, area: tuple[float, float], margin_m: float, tall: TallStructures | None = None) -> bool:
    """A cluster most of whose points lie on the area's boundary or under a wall is a wall base,
    not an obstacle."""
    return bool(len(cluster.xy)) and float(wall_mask(cluster.xy, area, margin_m, tall).mean()) >= 0.5
