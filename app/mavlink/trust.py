"""What the ground link believes of its vehicle: plausibility checks on telemetry, as a gate in
front of every state change.

Signing (app/mavlink/transport.py) says a packet comes from a holder of the key; a bound UDP peer
says it comes from the vehicle's address. Neither says the content is sane, and an unsigned link
has only this. A message is checked against what was accepted before and the vehicle's limits:
finite values, vehicle time (time_boot_ms) moving forwards and not ahead of our own clock by
more than `max_time_jump_s`, no velocity or jump faster than `max_speed_m_s`. A rejected message
changes nothing but a counter.

A vehicle that reboots (or a console on the wall clock against a vehicle running faster) shows
a time base that stops fitting the old one: after :data:`REANCHOR_AFTER` consecutive rejected
poses that are consistent among themselves, the new base is taken (`reanchored` counts it).
"""

from __future__ import annotations

import math
import numpy as np

from app.mavlink.px4 import length

REANCHOR_AFTER = 25  # consecutive, self-consistent out-of-base poses (0.5 s at 50 Hz)
_NOISE_M = 0.2  # jump allowed on top of max speed x time (estimate noise, EKF resets)
_MAX_ABS_M = 1e5  # no local position is this far from the origin
_LANDED_STATES = range(0, 5)
REASONS = ("wrong_system", "unexpected_ack", "unexpected_timesync", "not_finite", "out_of_limits", "time_not_monotone", "time_jump",
           "position_jump")


class Plausibility:
    """Checks for one vehicle. `cfg` is config.mavlink (max_speed_m_s, max_time_jump_s)."""

    def __init__(self, cfg):
        self.max_speed = float(cfg.max_speed_m_s)
        self.max_jump = float(cfg.max_time_jump_s)
        self.rejected = dict.fromkeys(REASONS, 0)  # reason -> packets refused for it
        self.reanchored = 0
        self._last: tuple[float, float, np.ndarray] | None = None  # (vehicle t [s], our t [s], p)
        self._att_t = -math.inf
        self._chain: list[tuple[float, float, np.ndarray]] = []  # rejected poses that agree with each other

    def reject(self, reason: str) -> bool:
        self.rejected[reason] += 1
        return False

    def _fits(self, prev, t: float, now: float, p: np.ndarray) -> str | None:
        t0, now0, p0 = prev
        if t <= t0:
            return "time_not_monotone"
        if t - t0 > (now - now0) + self.max_jump:
            return "time_jump"
        if length(p - p0) > self.max_speed * (t - t0) + _NOISE_M:
            return "position_jump"
        return None

    def pose(self, t: float, p: np.ndarray, v: np.ndarray, now: float) -> str | None:
        """LOCAL_POSITION_NED at vehicle time `t` [s]: position `p`, velocity `v` (ENU) [m, m/s].
        None when rejected; "ok"; or "rebased" when it starts a new time base (the caller then
        drops what it keeps on the old one)."""
        # the arrays' own all() and max(): numpy's function wrappers around them cost more than
        # the checks on 3-vectors, at 50 Hz
        if not (math.isfinite(t) and np.isfinite(p).all() and np.isfinite(v).all()):
            self.reject("not_finite")
            return None
        if np.abs(p).max() > _MAX_ABS_M or length(v) > self.max_speed:
            self.reject("out_of_limits")
            return None
        result = "ok"
        if self._last is not None:
            why = self._fits(self._last, t, now, p)
            if why is not None:
                if self._chain and self._fits(self._chain[-1], t, now, p) is not None:
                    self._chain.clear()
                self._chain.append((t, now, p))
                if len(self._chain) < REANCHOR_AFTER:
                    self.reject(why)
                    return None
                self.reanchored += 1  # a new time base, consistent for long enough
                self._att_t = -math.inf
                result = "rebased"
        self._chain.clear()
        self._last = (t, now, p)
        return result

    def attitude(self, t: float, angles, now: float) -> bool:
        """ATTITUDE at vehicle time `t` [s]: roll, pitch, yaw [rad] (and rates)."""
        if not (math.isfinite(t) and all(math.isfinite(a) for a in angles)):
            return self.reject("not_finite")
        if any(abs(a) > 2 * math.pi + 1e-3 for a in angles[:3]):
            return self.reject("out_of_limits")
        if t <= self._att_t:
            return self.reject("time_not_monotone")
        if self._last is not None and t - self._last[0] > (now - self._last[1]) + self.max_jump:
            return self.reject("time_jump")
        self._att_t = t
        return True

    def landed_state(self, value: int) -> bool:
        return value in _LANDED_STATES or self.reject("out_of_limits")

    def percent(self, value: int) -> bool:
        """battery_remaining: -1 (unknown) .. 100 [%]."""
        return -1 <= value <= 100 or self.reject("out_of_limits")
