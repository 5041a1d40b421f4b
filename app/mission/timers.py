"""The mission's clocks: how long the survey, the exploration and the whole mission took, each
stopped when its phase ended (simulated seconds, the backend's clock)."""

from __future__ import annotations

from app.mission.events import Phase

TIMED: tuple[Phase, ...] = ("survey", "exploration")  # the phases with a timer of their own
ENDED: tuple[Phase, ...] = ("done", "aborted", "failed")


class PhaseTimers:
    """`launched` at the survey's launch, `changed` at every phase change, `resumed` when an
    interrupted phase runs on; the readings take the mission time now."""

    def __init__(self) -> None:
        self._launch_t: float | None = None
        self._ended_t: float | None = None  # when the mission reached done, aborted or failed
        self._spans: dict[str, list[float | None]] = {p: [None, None] for p in TIMED}

    def began(self, phase: Phase, t: float) -> None:
        """`phase` starts its timer at `t` (the survey's start is the mission's launch)."""
        if phase == "survey":
            self._launch_t = t
        self._spans[phase] = [t, None]

    def resumed(self, phase: Phase) -> None:
        """`phase` runs on after an interruption: its timer with it."""
        self._spans[phase][1] = None

    def ended(self, phase: Phase, t: float) -> None:
        """`phase`'s work ended at `t` before the phase itself does (the UGVs are done while a
        watching UAV still flies home): its timer stops there."""
        self._spans[phase][1] = t

    def changed(self, old: Phase, new: Phase, t: float) -> None:
        """The phase changed at `t`: the timer of the one left stops (unless it had ended)."""
        if old in self._spans and self._spans[old][1] is None:
            self._spans[old][1] = t
        self._ended_t = t if new in ENDED else None  # a resume runs on

    def span(self, phase: Phase) -> tuple[float | None, float | None]:
        """When `phase` began and ended [s] (None: not yet)."""
        start, end = self._spans[phase]
        return start, end

    def timers(self, now: float) -> dict[str, float | None]:
        """Simulated seconds of the survey and of the exploration, each frozen when its phase ended."""
        return {f"{p}_s": _span_s(self._spans[p], now) for p in TIMED}

    @property
    def launch_t(self) -> float | None:
        """The clock's time [s] at the launch (None before it): mission time counts from it."""
        return self._launch_t

    def mission_time_s(self, now: float) -> float | None:
        """Simulated seconds since the launch (None before it), frozen when the mission ended."""
        if self._launch_t is None:
            return None
        return round((now if self._ended_t is None else self._ended_t) - self._launch_t, 3)


def _span_s(span: list[float | None], now: float) -> float | None:
    start, end = span
    return None if start is None else round((now if end is None else end) - start, 3)
