"""Stepping a mission: to its end as fast as the machine allows, or in a thread at N times real
time for the console. Neither dies silently: a step that raises ends the mission in phase
`failed` with the error in `last_error` and an event (Mission.crash), and the console stays usable.

Stop does not wait for a step. A step holds the mission's lock for as long as it processes a
camera frame or plans (up to seconds on a loaded machine), so Abort and the emergency stop go
around it: `MissionRunner.stop_now` zeroes every UGV at once through the session's `StopHold`
(which also turns every motion command the running step still sends into a stop) and sends the
UAV its NAV_LAND from the caller's thread; the stepping thread then applies the mission's own
abort (phase, events, the link's landing) before its next step. The emergency stop does not even
wait for that: it also marks the mission stopped (`Mission.emergency_stop(now=True)`, no lock), so that no
command moves anything from then on, and returns; its bookkeeping, and a release after it, are
applied in the order they were asked.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Protocol

from app.interfaces import Backend, Ugv, UgvReadings, UgvRefused
from app.mission.events import RUNNING, Phase
from app.mission.mission import GaveUp, Mission, MissionConflict, refuse_while_stopped
from pipeline.params import ParamError

log = logging.getLogger(__name__)

Observer = Callable[[Mission], None]


class Session(Protocol):
    """What the runner steps (app/session.py wires a mission to its backend and evaluator)."""

    name: str | None
    mission: Mission
    backend: Backend  # `realtime` says who keeps the time, `clock` is the mission's

    def observe(self, mission: Mission) -> None: ...

    def close(self) -> None: ...
MAX_BEHIND_S = 2.0  # a runner this far behind the requested speed lets the clock slip
ACHIEVED_WINDOW_S = 2.0  # [s] of wall time the achieved speed is measured over
# A mission behind its speed steps flat out, holding the GIL for all but the instants it hands it
# over; the web server's event loop in the same process then answers at a crawl. So the stepping
# thread sleeps YIELD_S after every YIELD_EVERY_S of stepping: at most 1/6 of its time, always
# in one piece long enough for the loop to answer what waits; only while something does
# (`MissionRunner.contended`): with nothing to answer, the sleeps only slowed the mission down.
YIELD_EVERY_S = 0.015
YIELD_S = 0.003
# A simulated world at rest (nothing launched, or everything landed and stopped) runs its clock
# at this speed: nothing in it moves, its clock need only keep the link's heartbeats and the
# preflight's camera frames coming, and stepping it at 1x cost an idle console most of its CPU.
AT_REST_SPEED = 0.25
# ... and in batches this far apart [s of wall time]: a wake-up that runs one 10 ms tick costs
# twice what the tick does back to back (0.67 against 0.36 ms CPU: the caches gone cold), and
# nothing at rest needs its ticks spread (a request still wakes the thread at once)
AT_REST_BATCH_S = 0.2
MAX_WAIT_S = 0.05  # [s] the longest the stepping thread waits for its next tick (the clock re-read)


def safe_step(mission: Mission) -> bool:
    """One step; an exception crashes the mission instead of the caller. False when the mission
    cannot be stepped any more (it raised again after crashing)."""
    try:
        mission.step()
        return True
    except Exception as exc:  # noqa: BLE001 - any failure must reach the operator, not kill the runner
        if mission.glance().crashed:
            log.exception("a crashed mission failed to step again: it stops here")
            return False
        mission.crash(exc)
        return True


# The UAV link's phases in which it waits for the vehicle or for someone else (app/mavlink/link.py):
# with an operator, the operator ends such a wait; headless, nobody will.
LINK_WAITS = ("warmup", "offboard", "arming", "upload", "recover", "recover_wait", "interrupted_wait", "landing")


class WaitBound:
    """Headless, each of the link's waits is bounded: `why` says what has waited too long."""

    def __init__(self, limit_s: float):
        self.limit_s = limit_s
        self._phase, self._since = "", 0.0

    def why(self, link_phase: str, t: float) -> str | None:
        if link_phase != self._phase:
            self._phase, self._since = link_phase, t
        if link_phase in LINK_WAITS and t - self._since >= self.limit_s:
            return (f"the UAV link waited {t - self._since:.0f} s in phase {link_phase} and nobody is there to end "
                    f"it (mission.headless_wait_s = {self.limit_s:g})")
        return None


def run_to_end(mission: Mission, *, max_sim_s: float = 3600.0, observers: Sequence[Observer] = ()) -> None:
    """The launched survey, then (with `mission.explore`) the exploration, to the end. A wait of the
    UAV link longer than `mission.headless_wait_s` ends the mission failed, saying which (the crash
    lands the UAV)."""
    bound = WaitBound(mission.config.mission.headless_wait_s)

    def run(phase: Phase) -> Phase:
        while (now := mission.glance()).phase == phase and now.t < max_sim_s and safe_step(mission):
            for observe in observers:
                observe(mission)
            if (why := bound.why(now.link_phase, now.t)) is not None and not now.crashed:
                mission.crash(GaveUp(why))
        return now.phase

    phase = run("survey")
    if phase == "map_initialised" and mission.config.mission.explore:
        try:
            mission.start_exploration()
        except (MissionConflict, UgvRefused) as exc:  # headless, a refusal ends the mission failed, with why
            mission.crash(GaveUp(f"the exploration was refused: {exc}"))
        phase = run("exploration")
    if phase in RUNNING:
        mission.crash(GaveUp(f"the {phase} did not finish within {max_sim_s:.0f} s of mission time"))


class StopHold:
    """Every UGV of one session reached through a `HeldUgv`: `engage` stops each at once, from
    whichever thread calls it, and from then on every motion command (the fleet's, from a step
    still running) becomes a stop, until each reason it was engaged for is released.

    One lock orders the stops against the commands: a command that passed the check before the
    hold was engaged is sent before the hold's stop, never after it.
    """

    def __init__(self, ugvs: dict[str, Ugv]):
        self._lock = threading.Lock()
        self._reasons: set[str] = set()
        self._inner = dict(ugvs)
        self.ugvs: dict[str, Ugv] = {name: HeldUgv(ugv, self) for name, ugv in ugvs.items()}

    @property
    def engaged(self) -> bool:
        return bool(self._reasons)

    def engage(self, reason: str) -> None:
        with self._lock:
            self._reasons.add(reason)
            for ugv in self._inner.values():
                _stop(ugv)

    def release(self, reason: str) -> None:
        with self._lock:
            self._reasons.discard(reason)

    def command(self, ugv: Ugv, v: float, w: float) -> None:
        with self._lock:
            if self._reasons:
                _stop(ugv)
            else:
                ugv.cmd_vel(v, w)

    def stop(self, ugv: Ugv) -> None:
        with self._lock:
            ugv.stop()


def _stop(ugv: Ugv) -> None:
    try:
        ugv.stop()
    except Exception:  # one robot's failure must not keep the others moving
        log.exception("stopping %s failed", ugv.name)


class HeldUgv(Ugv):
    """A backend's UGV behind a StopHold; everything but the commands passes through."""

    def __init__(self, ugv: Ugv, hold: StopHold):
        self._ugv = ugv
        self._hold = hold
        self.name = ugv.name

    def __getattr__(self, name: str):  # what the Ugv interface does not name (a backend part's own attributes)
        if name.startswith("__") or name in ("_ugv", "_hold"):  # copy/pickle probe a bare instance
            raise AttributeError(name)
        return getattr(self._ugv, name)

    def start(self) -> None:
        self._ugv.start()

    def check_commands(self, *, wait: bool = False) -> None:
        self._ugv.check_commands(wait=wait)

    def poll(self) -> UgvReadings:
        return self._ugv.poll()

    def cmd_vel(self, v: float, w: float) -> None:
        self._hold.command(self._ugv, v, w)

    def stop(self) -> None:
        self._hold.stop(self._ugv)


class _Request:
    """A command the stepping thread applies between two steps (or the caller, if that thread
    does not come to it); whoever claims it first runs it, once."""

    def __init__(self, action: Callable[[], None]):
        self._action = action
        self._claimed = threading.Lock()
        self.done = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        if not self._claimed.acquire(blocking=False):
            return
        try:
            self._action()
        except BaseException as exc:  # noqa: BLE001 - handed to the caller, in its thread
            self.error = exc
        finally:
            self.done.set()


def hold_session(session: Session) -> StopHold:
    """Put the session's UGVs behind a StopHold (the mission and its fleet command them through
    `backend.ugvs`, so they get the held ones)."""
    hold = StopHold(session.backend.ugvs)
    session.backend.ugvs = hold.ugvs
    return hold


class MissionRunner:
    """Steps the current session's mission in a background thread at `speed` times real time.

    It keeps stepping in every phase so the world stays live (the UAV's telemetry, the link's
    heartbeats); commands go to `runner.mission`, which `load` and `reset` replace with a new
    session from `opener` (config, name, seed=, adopt_site=) -> Session.
    """

    def __init__(self, opener: Callable[..., Session], config, name: str | None = None, *, seed: int | None = None,
                 speed: float | None = None):
        self._lock = threading.RLock()
        # the requests' own: the stop path queues behind nothing slow (`load` holds `_lock` while it
        # opens a backend)
        self._requests_lock = threading.Lock()
        self._opener = opener
        self.session = opener(config, name, seed=seed)
        self.hold = hold_session(self.session)
        self._requests: list[_Request] = []  # applied by the stepping thread before its next step
        self.speed = float(speed if speed is not None else config.sim.world.speed)
        self._stop = threading.Event()
        self._wake = threading.Event()  # ends the stepping thread's wait for its next tick: a request came
        self._thread: threading.Thread | None = None
        self.behind_s = 0.0  # how far the mission lags the requested speed
        self.achieved_speed = 0.0  # simulated seconds per wall second over the last ACHIEVED_WINDOW_S
        self.halted = False  # the current mission could not be stepped any more
        # called in the stepping thread after every step, after the session's evaluator (the
        # console's recording: sampled on mission time, so a 20x mission is recorded as densely as a 1x one)
        self.observers: list[Observer] = []
        # whether another thread of this process waits for work the GIL keeps from it (the web
        # server sets it: requests in flight); the stepping thread yields only then
        self.contended: Callable[[], bool] = lambda: True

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
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self.session.close()

    def set_speed(self, speed: float) -> None:
        if not (isinstance(speed, (int, float)) and 0.1 <= speed <= 100.0):
            raise ParamError("speed", speed, "must be a number in [0.1, 100.0]")
        with self._lock:
            self.speed = float(speed)
        self._wake.set()

    def busy(self) -> bool:
        return self.mission.glance().phase in RUNNING

    def pace(self) -> tuple[float, bool]:
        """(speed, at rest): the speed the stepping thread keeps: the one asked for while a survey
        or exploration runs; otherwise real time, or AT_REST_SPEED while nothing moves (a world on
        its own clock, real robots, is followed whatever this says)."""
        if self.busy():
            return self.speed, False
        return (AT_REST_SPEED, True) if self.mission.glance().at_rest else (1.0, False)

    def load(self, name: str, *, seed: int | None = None) -> Mission:
        """A new session on another scenario or site (MissionConflict while a mission runs)."""
        with self._lock:
            # a new mission would not hold the stop: it is released on the mission that engaged it
            refuse_while_stopped(self.mission.glance().estopped, "load another scenario")
            if self.busy():
                raise MissionConflict(f"a mission is running (phase {self.mission.snapshot().phase!r}): abort it first")
            self._replace(self._opener(self.mission.config, name, seed=seed, adopt_site=True))
            return self.mission

    def reset(self) -> Mission:
        """A fresh mission on the same scenario, with the current parameters."""
        with self._lock:
            refuse_while_stopped(self.mission.glance().estopped, "reset")
            m = self.mission
            if self.busy():
                m.abort()
            self._replace(self._opener(m.config, self.session.name, seed=m.seed))
            return self.mission

    def _replace(self, session: Session) -> None:
        hold = hold_session(session)
        old, self.session, self.hold, self.halted = self.session, session, hold, False
        old.close()

    # --- stop without waiting for a step ------------------------------------------------------

    def stop_now(self, kind: str = "abort", *, timeout_s: float = 30.0) -> None:
        """Abort (`kind` "abort") or engage the emergency stop ("estop") without waiting for the
        step in progress: every UGV is told zero velocity and the UAV NAV_LAND before this
        returns (and before that step does); the mission's own abort or emergency stop follows
        between two steps. An abort returns once it did (or after `timeout_s`, applying it here);
        the emergency stop at once, the mission held stopped already (`Mission.emergency_stop(now=True)`)."""
        session, hold = self.session, self.hold
        mission = session.mission
        hold.engage(kind)
        try:
            (mission.emergency_stop if kind == "estop" else mission.abort)(now=True)  # the hold, then NAV_LAND
        except Exception:  # the UGVs are stopped whatever the link does
            log.exception("sending NAV_LAND failed")
        if kind == "estop":
            def bookkeeping() -> None:
                try:
                    mission.emergency_stop()
                except Exception:  # nobody waits for it: said here (every vehicle was told to stop above)
                    log.exception("the emergency stop's bookkeeping failed")
                    raise

            self._queue(_Request(bookkeeping))
            return
        phase: list[Phase] = []  # the phase it left the mission in (read where it ran: no wait for a step)

        def stop() -> None:
            (mission.abort if kind == "abort" else mission.emergency_stop)()
            phase.append(mission.snapshot().phase)

        self._apply(stop, timeout_s=timeout_s)
        # an abort that ended nothing (idle, done, a failed survey that can still be resumed)
        # leaves the robots free for what comes next; an aborted mission never drives them again
        if kind == "abort" and phase[-1] != "aborted":
            hold.release("abort")

    def release_stop(self, *, timeout_s: float = 30.0) -> None:
        """Release the emergency stop (the vehicles stay at rest): after the mission applied the
        stop it releases (queued by `stop_now`), never before it."""
        mission, hold = self.mission, self.hold

        def release() -> None:
            mission.release_stop()
            hold.release("estop")

        self._apply(release, timeout_s=timeout_s)

    def _stepping(self) -> bool:
        """A stepping thread other than the caller's runs: it applies what is queued."""
        thread = self._thread
        return thread is not None and thread.is_alive() and thread is not threading.current_thread()

    def _queue(self, request: _Request) -> None:
        """For the stepping thread, before its next step; applied here when nobody steps."""
        if self._stepping():
            with self._requests_lock:
                self._requests.append(request)
            self._wake.set()
        else:
            self._take_requests()  # what is queued first comes first
            request.run()

    def _apply(self, action: Callable[[], None], *, timeout_s: float) -> None:
        request = _Request(action)
        self._queue(request)
        if not request.done.wait(timeout_s):
            self._take_requests()  # the stepping thread did not come to it in time: here, in order
            request.run()
        request.done.wait()
        if request.error is not None:
            raise request.error

    def _take_requests(self) -> None:
        with self._requests_lock:
            requests, self._requests = self._requests, []
        for request in requests:
            request.run()

    def _run(self) -> None:
        wall0 = time.perf_counter()
        session = self.session
        mission, clock = session.mission, session.backend.clock
        sim0 = clock.now()
        mark = (wall0, sim0)  # start of the achieved-speed window (wall [s], mission [s])
        busy_since = time.perf_counter()
        batching = False  # stepping a batch of a world at rest
        while not self._stop.is_set():
            self._take_requests()
            with self._lock:
                if self.session is not session:  # replaced: restart the clock
                    session = self.session
                    mission, clock = session.mission, session.backend.clock
                    wall0, sim0 = time.perf_counter(), clock.now()
                    mark = (wall0, sim0)
                speed, at_rest = self.pace()
                halted = self.halted
            now = time.perf_counter()
            if now - mark[0] >= ACHIEVED_WINDOW_S:
                self.achieved_speed = (clock.now() - mark[1]) / (now - mark[0])
                mark = (now, clock.now())
            if halted:
                self._stop.wait(0.05)
                continue
            if now - busy_since >= YIELD_EVERY_S:
                if self.contended():
                    time.sleep(YIELD_S)
                busy_since = time.perf_counter()
            # a world on its own clock (real robots, another process) is followed, not paced
            target = math.inf if session.backend.realtime else sim0 + (time.perf_counter() - wall0) * speed
            # a world at rest is stepped in batches: its steps once due run back to back
            resting = at_rest and not session.backend.realtime
            lead = AT_REST_BATCH_S * speed if resting and not batching else 0.0
            due = clock.now() + lead < target
            batching = resting and due
            if due:
                if not safe_step(mission):
                    self.halted = True
                    continue
                for observe in [session.observe, *self.observers]:
                    try:
                        observe(mission)
                    except Exception:  # an observer (recording, evaluation) must not stop the mission
                        log.exception("mission observer failed")
                self.behind_s = 0.0 if session.backend.realtime else max(0.0, target - clock.now())
                if self.behind_s > MAX_BEHIND_S:  # cannot keep up: let the clock slip instead of spiralling
                    wall0, sim0 = time.perf_counter(), clock.now()
            else:  # until the next tick (batch) is due: one wake-up per tick, not a poll; a request ends it
                self._wake.wait(min(AT_REST_BATCH_S if resting else MAX_WAIT_S, (clock.now() + lead - target) / speed))
                self._wake.clear()
                busy_since = time.perf_counter()
            if (speed, at_rest) != self.pace():
                wall0, sim0 = time.perf_counter(), clock.now()
