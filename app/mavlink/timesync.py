"""MAVLink TIMESYNC (https://mavlink.io/en/services/timesync.html) on the ground link: the offset
between the camera host's clock and the vehicle's (time_boot), so that frame stamps taken on the
host can be looked up in the vehicle's pose history.

As PX4 does with a companion computer (src/modules/mavlink/mavlink_timesync.cpp and
src/lib/timesync/Timesync.cpp): a request carries our time in `ts1` and `tc1 = 0`; the vehicle
answers with its time in `tc1` and our `ts1` echoed. With the round trip `rtt = now - ts1`, one
sample of `vehicle - host` is `tc1 - (ts1 + now) / 2`. Samples whose round trip is long are
dropped (their midpoint is uncertain), the rest are smoothed by an exponential filter that
starts fast and settles, which follows a drift of tens of ppm. An answer to a request we did not
send (unknown `ts1`) is refused.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Callable

_MAX_RTT_S = 0.1  # samples with a longer round trip are not used
_ALPHA_START, _ALPHA_END, _SETTLE = 0.5, 0.05, 10  # filter gain from the first sample to the tenth


class TimeSync:
    """`host_clock(now_s)` reads the host clock [s] at our time `now_s`; `send(tc1, ts1)` sends a
    TIMESYNC [ns]. `offset_s` (vehicle - host) is NaN until the first good sample."""

    def __init__(self, host_clock: Callable[[float], float], send: Callable[[int, int], None], *,
                 period_s: float = 1.0):
        self.host_clock, self.send, self.period_s = host_clock, send, period_s
        self.offset_s = math.nan
        self.samples = 0
        self.rtt_s = math.nan
        self._next = -math.inf
        self._pending: deque[int] = deque(maxlen=8)  # ts1 of our requests in flight [ns]

    def tick(self, now_s: float) -> None:
        if now_s < self._next:
            return
        self._next = now_s + (self.period_s if self.samples >= _SETTLE else self.period_s / 5)
        ts1 = int(round(self.host_clock(now_s) * 1e9))
        self._pending.append(ts1)
        self.send(0, ts1)

    def answer(self, tc1: int, ts1: int, now_s: float) -> bool:
        """A TIMESYNC answer (tc1 != 0); False when it answers no request of ours."""
        if ts1 not in self._pending:
            return False
        self._pending.remove(ts1)
        host_now = self.host_clock(now_s)
        rtt = host_now - ts1 * 1e-9
        if not 0.0 <= rtt <= _MAX_RTT_S:
            return True  # ours, but not precise enough to use
        sample = tc1 * 1e-9 - (ts1 * 1e-9 + host_now) / 2.0
        alpha = _ALPHA_START + (_ALPHA_END - _ALPHA_START) * min(1.0, self.samples / _SETTLE)
        self.offset_s = sample if self.samples == 0 else self.offset_s + alpha * (sample - self.offset_s)
        self.samples += 1
        self.rtt_s = rtt
        return True

    def to_vehicle(self, host_s: float) -> float | None:
        """A host-clock stamp [s] on the vehicle's clock, or None before the first sample."""
        return None if self.samples == 0 else host_s + self.offset_s
