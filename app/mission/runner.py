"""Stepping a mission: to its end as fast as the machine allows, or in a thread at N times real
time for the console. Neither dies silently: a step that raises ends the mission in phase
`failed` with the error in `last_error` and an event (Mission.crash), and the console stays usable.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Protocol

from app.mission.events import RUNNING
from app.mission.mission import Mission, MissionConflict
from pipeline.params import ParamError

log = logging.getLogger(__name__)

Observer = Callable[[Mission], None]


class Session(Protocol):
    """What the runner steps (app/session.py wires a mission to its backend and evaluator)."""

    name: str | None
    mission: Mission
    backend: object  # app.backends.interfaces.Backend: `realtime` says who keeps the time

    def observe(self, mission: Mission) -> None: ...

    def close(self) -> None: ...
MAX_BEHIND_S = 2.0  # a runner this far behind the requested speed lets the clock slip
ACHIEVED_WINDOW_S = 2.0  # [s] of wall time the achieved speed is measured over
# A mission behind its speed steps flat out, holding the GIL for all but the instants it hands it
# over; the web server's event loop in the same process then answers at a crawl. So the stepping
# thread sleeps YIELD_S after every YIELD_EVERY_S of stepping: at most 1/6 of its time, always
# in one piece long enough for the loop to answer what waits.
YIELD_EVERY_S = 0.015
YIELD_S = 0.003


def safe_step(mission: Mission) -> bool:
    """One step; an exception crashes the mission instead of the caller. False when the mission
    cannot be stepped any more (it raised again after crashing)."""
    try:
        mission.step()
        return True
    except Exception as exc:  # noqa: BLE001 - any failure must reach the operator, not kill the runner
        if mission.crashed:
            log.exception("a crashed mission failed to step again: it stops here")
            return False
        mission.crash(exc)
        return True


def run_to_end(mission: Mission, *, max_sim_s: float = 3600.0, observers: list[Observer] = ()) -> None:
    """The launched survey, then (with `mission.explore`) the exploration, to the end."""

    def run(phase: str) -> None:
        while mission.phase == phase and mission.t < max_sim_s and safe_step(mission):
            for observe in observers:
                observe(mission)

    run("survey")
    if mission.phase == "map_initialised" and mission.config.mission.explore:
        try:
            mission.start_exploration()
        except MissionConflict as exc:
            mission.crash(exc)
        run("exploration")
    if mission.phase in RUNNING:
        mission.crash(TimeoutError(f"the {mission.phase} did not finish within {max_sim_s:.0f} s of mission time"))


class MissionRunner:
    """Steps the current session's mission in a background thread at `speed` times real time.

    It keeps stepping in every phase so the world stays live (the UAV's telemetry, the link's
    heartbeats); commands go to `runner.mission`, which `load` and `reset` replace with a new
    session from `opener` (config, name, seed=, adopt_site=) -> Session.
    """

    def __init__(self, opener: Callable[..., Session], config, name: str | None = None, *, seed: int | None = None,
                 speed: float | None = None):
        self._lock = threading.RLock()
        self._opener = opener
        self.session = opener(config, name, seed=seed)
        self.speed = float(speed if speed is not None else config.sim.speed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.behind_s = 0.0  # how far the mission lags the requested speed
        self.achieved_speed = 0.0  # simulated seconds per wall second over the last ACHIEVED_WINDOW_S
        self.halted = False  # the current mission could not be stepped any more
        # called in the stepping thread after every step, after the session's evaluator (the
        # console's recording: sampled on mission time, so a 20x mission is recorded as densely as a 1x one)
        self.observers: list[Observer] = []

    @property
    def mission(self) -> Mission:
        return self.session.mission

    def start(self) -> "MissionRunner":
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="mission", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self.session.close()

    def set_speed(self, speed: float) -> None:
        if not (isinstance(speed, (int, float)) and 0.1 <= speed <= 100.0):
            raise ParamError("speed", speed, "must be a number in [0.1, 100.0]")
        with self._lock:
            self.speed = float(speed)

    def busy(self) -> bool:
        return self.mission.phase in RUNNING

    def load(self, name: str, *, seed: int | None = None) -> Mission:
        """A new session on another scenario or site (MissionConflict while a mission runs)."""
        with self._lock:
            # a new mission would not hold the stop: it is released on the mission that engaged it
            self.mission.check_released("load another scenario")
            if self.busy():
                raise MissionConflict(f"a mission is running (phase {self.mission.phase!r}): abort it first")
            self._replace(self._opener(self.mission.config, name, seed=seed, adopt_site=True))
            return self.mission

    def reset(self) -> Mission:
        """A fresh mission on the same scenario, with the current parameters."""
        with self._lock:
            self.mission.check_released("reset")
            m = self.mission
            if self.busy():
                m.abort()
            self._replace(self._opener(m.config, self.session.name, seed=m.seed))
            return self.mission

    def _replace(self, session: Session) -> None:
        old, self.session, self.halted = self.session, session, False
        old.close()

    def _run(self) -> None:
        wall0 = time.perf_counter()
        session = self.session
        mission, sim0 = session.mission, session.mission.t
        mark = (wall0, sim0)  # start of the achieved-speed window (wall [s], mission [s])
        busy_since = time.perf_counter()
        while not self._stop.is_set():
            with self._lock:
                if self.session is not session:  # replaced: restart the clock
                    session = self.session
                    mission, wall0, sim0 = session.mission, time.perf_counter(), session.mission.t
                    mark = (wall0, sim0)
                # outside a survey or exploration nothing needs more than real time
                speed = self.speed if self.busy() else 1.0
                halted = self.halted
            now = time.perf_counter()
            if now - mark[0] >= ACHIEVED_WINDOW_S:
                self.achieved_speed = (mission.t - mark[1]) / (now - mark[0])
                mark = (now, mission.t)
            if halted:
                self._stop.wait(0.05)
                continue
            if now - busy_since >= YIELD_EVERY_S:
                time.sleep(YIELD_S)
                busy_since = time.perf_counter()
            # a world on its own clock (real robots, another process) is followed, not paced
            target = math.inf if session.backend.realtime else sim0 + (time.perf_counter() - wall0) * speed
            if mission.t < target:
                if not safe_step(mission):
                    self.halted = True
                    continue
                for observe in [session.observe, *self.observers]:
                    try:
                        observe(mission)
                    except Exception:  # an observer (recording, evaluation) must not stop the mission
                        log.exception("mission observer failed")
                self.behind_s = 0.0 if session.backend.realtime else max(0.0, target - mission.t)
                if self.behind_s > MAX_BEHIND_S:  # cannot keep up: let the clock slip instead of spiralling
                    wall0, sim0 = time.perf_counter(), mission.t
            else:
                time.sleep(min(0.005, (mission.t - target) / speed))
                busy_since = time.perf_counter()
            if speed != (self.speed if self.busy() else 1.0):
                wall0, sim0 = time.perf_counter(), mission.t
