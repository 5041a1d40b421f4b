"""The console service: the mission runner and the actions shared by the REST API and the viser GUI."""

from __future__ import annotations

import functools
import itertools
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from app.interfaces import BackendProvider
from app.config import Config
from app.export.mcap_sink import McapStream
from app.export.console_topics import ConsoleTopics
from app.mission.health import Advisories
from app.mission.sorties import DrainLog
from app.mission.mission import Mission, refuse_while_stopped
from app.mission.runner import MissionRunner
from app.mission.views import MissionSnapshot
from app.session import open_ros_estop, open_session
from app.export.records import MissionRecords
from pipeline.params import ParamError, updated

log = logging.getLogger(__name__)

PRESSES_KEPT = 256  # stop presses remembered, each page's newest (bounded: nothing grows)
AT_REST_STATUS_HZ = 2.0  # [Hz of wall time] publications while the world rests (app/mission/runner.py AT_REST_SPEED)
GUIDED_POLL_S = 0.02  # how often a guided command's caller looks for the vehicle's answer [s]


@dataclass(frozen=True)
class _Published:
    """What the readers get of one mission: its status and snapshot, taken together."""

    ticket: int  # the newer publication wins
    mission: Mission
    status: dict
    view: MissionSnapshot


class Console:
    """One operator console: the mission runner and the actions shared by the REST API and the viser GUI.

    Thread-safe: the web server's threads and viser's callback thread call it concurrently.
    The status and the snapshot (app/mission/views.py) are published: by the stepping thread
    between two steps, at most `status_hz` (of wall time; AT_REST_STATUS_HZ while the world rests),
    and right after every command. A reader (a GET route, the 3D view, the WebSocket) gets the newest one at once instead of
    waiting for the mission's lock, which its stepping thread holds while it processes a camera
    frame or plans (tens of milliseconds to seconds); the emergency stop shows at once.
    """

    def __init__(self, config: Config, provider: BackendProvider, name: str | None = None, *, seed: int | None = None,
                 status_hz: float = 20.0):
        self._status_lock = threading.Lock()
        self.provider = provider
        # alarms the recordings raise on every mission of this console (app/export/records.py)
        self.advisories = Advisories()
        # the battery drain its flights measured: the next mission's preflight and sorties use it
        self.drain = DrainLog()
        self.runner = MissionRunner(functools.partial(open_session, provider, record=True, advisories=self.advisories,
                                                      drain=self.drain), config, name, seed=seed)
        self._status_period_s = 1.0 / status_hz
        self._tickets = itertools.count()
        self._presses: deque[str] = deque(maxlen=PRESSES_KEPT)  # the page's stop presses applied
        self._sample: _Published | None = None
        self._next_publish = 0.0  # [s, time.monotonic] the stepping thread publishes again then
        self.records = MissionRecords(config.recording, self.advisories)
        self.records.extra.append(ConsoleTopics(self.refresh_status, self.report))  # /console/status and /console/report
        self.runner.observers.append(self._on_step)
        # refresh_status reads it: a true that comes while RosEstop is being built finds None here, and
        # its state goes out with the first poll
        self._ros_estop = None
        self._ros_estop = open_ros_estop(config, self.emergency_stop, lambda: self.mission.glance().estopped)

    @property
    def mission(self) -> Mission:
        return self.runner.mission

    # --- status --------------------------------------------------------------------------------

    def refresh_status(self) -> dict:
        """Take the mission's status and snapshot now (with the runner's speed) and publish them
        unless a newer pair won; the newest status. It waits for a step in progress."""
        ticket = next(self._tickets)
        session = self.runner.session
        mission = session.mission
        view = mission.snapshot()
        status = mission.status().as_dict()
        ghosts = None if session.display is None else session.display.ghosts()  # beside the estimates
        if ghosts is not None:
            for u in status["ugvs"]:
                x, y, yaw = ghosts.ugv_poses[u["name"]]
                u["true_pose"] = [x, y, math.degrees(yaw)]
        previous = self.records.previous
        status.update(speed=self.runner.speed, behind_s=round(self.runner.behind_s, 2),
                      achieved_speed=round(self.runner.achieved_speed, 2),
                      previous_mission=None if previous is None else previous.scenario)
        with self._status_lock:
            if self._sample is None or ticket > self._sample.ticket:
                self._sample = _Published(ticket, mission, status, view)
            newest = self._sample.status
        if self._ros_estop is not None:  # every command and every publication samples here: the E-stop's state too
            self._ros_estop.sync()
        return newest

    def _published(self) -> "_Published":
        """The newest publication; taken now only before the first one. A command that replaces
        the mission publishes the new one before it returns, so a reader sees the old mission's
        only while the replacement is under way."""
        sample = self._sample
        if sample is None:
            self.refresh_status()
            sample = self._sample
            assert sample is not None
        return sample

    def status(self) -> dict:
        """The newest published status (at most about one publication period old), the emergency
        stop as it is now: it is engaged before the mission's step in progress ends."""
        status = self._published().status
        if self.mission.glance().estopped and not status["estop"]:
            return {**status, "estop": True}
        return status

    def view(self) -> MissionSnapshot:
        """The newest published snapshot (app/mission/views.py) of the current mission."""
        return self._published().view

    # --- recording ----------------------------------------------------------------------------

    def _on_step(self, mission: Mission) -> None:
        """After each mission step (the runner's thread): the recording (app/export/records.py),
        and the status and snapshot published when due."""
        if mission is not self.mission:
            return
        published = self._sample
        try:
            self.records.observe(mission, lambda view: self.snapshot(mission, view))
        except Exception:  # a failed sample must not end the recording, nor the mission
            log.exception("recording sample failed")
        now = time.monotonic()
        if self._sample is not published:
            # the recording's /console/status took (and published) this step's status: not taken twice
            # (at 20x, once a simulated second is 20 a wall second, the publication's own rate)
            self._next_publish = now + self._publish_period(mission)
        elif now >= self._next_publish:
            self._next_publish = now + self._publish_period(mission)
            try:
                self.refresh_status()
            except Exception:  # a failed publication must not stop the mission; the next one is due soon
                log.exception("status sample failed")

    def _publish_period(self, mission: Mission) -> float:
        """A world at rest (its clock slower than real time) changes slower: published at
        AT_REST_STATUS_HZ, what the time and the preflight shown need (a command publishes at once)."""
        resting = not self.runner.busy() and mission.glance().at_rest
        return 1.0 / AT_REST_STATUS_HZ if resting else self._status_period_s

    def recording(self) -> McapStream | None:
        """The current mission's recording (None before its survey)."""
        return self.records.current(self.mission)

    def snapshot(self, mission: Mission | None = None, view: MissionSnapshot | None = None) -> dict:
        """The mission's snapshot (app/mission/views.py MissionSnapshot, by field name; `view`: one
        taken of it already), with the simulator's ghosts (true poses) where there are any."""
        session = self.runner.session
        mission = mission or session.mission
        snap = (view or mission.snapshot()).as_dict()
        ghosts = session.display.ghosts() if mission is session.mission and session.display is not None else None
        snap["ugv_truth"] = {} if ghosts is None else dict(ghosts.ugv_poses)
        snap["T_map_uav_true"] = None if ghosts is None else ghosts.T_map_uav
        return snap

    def ghost_scene(self):
        display = self.runner.session.display
        return None if display is None else display.ghost_scene()

    def report(self) -> dict:
        """The current mission's report (scored against ground truth where the backend has it)."""
        return self.runner.session.report()

    def start(self) -> None:
        self.runner.start()

    def stop(self) -> None:
        if self._ros_estop is not None:  # before the session closes: no stop is then sent to a closed backend
            self._ros_estop.close()
        self.runner.stop()
        self.records.close()

    # --- commands (each one refreshes the status, so the next read sees its effect) -------------

    def _command(self, action: Callable[[], Any]) -> Any:
        try:
            return action()
        finally:
            self.refresh_status()

    def launch_survey(self) -> None:
        self._command(lambda: self.mission.launch_survey(preflight=True))  # an operator's launch: preflight first

    def guided(self, action: str, *, answer_s: float, wall_s: float) -> tuple[int, str | None]:
        """Send the UAV's Hold, Return or Land and wait for the vehicle's answer, as a ground
        station does: up to `answer_s` of mission time (the vehicle answers on its clock), and
        never more than `wall_s` of wall time (a slow simulated clock holds no request). Returns
        the command's ticket and "ACCEPTED", why it refused, or None (no answer yet: it comes as
        the link's `guided_answer` event with this ticket)."""
        mission = self.mission
        handle = self._command(lambda: mission.guided(action))
        deadline = time.monotonic() + wall_s
        while (answer := handle.answer()) is None and handle.waited_s() < answer_s \
                and time.monotonic() < deadline and mission is self.mission:
            time.sleep(GUIDED_POLL_S)
        return handle.ticket, answer

    def resume_survey(self) -> None:
        self._command(lambda: self.mission.resume_survey())

    def confirm_swap(self) -> None:
        self._command(lambda: self.mission.resume_survey(battery_swapped=True))

    def start_exploration(self) -> None:
        self._command(lambda: self.mission.start_exploration())

    # Abort and the emergency stop reach the vehicles before any step in progress ends (the
    # runner's stop_now); the mission's bookkeeping follows between two steps.
    def abort(self) -> None:
        self._command(lambda: self.runner.stop_now("abort"))

    def emergency_stop(self, press: str | None = None) -> bool:
        """Engage the emergency stop; it returns without waiting for the mission's step in
        progress (nor its lock): `status()` shows it engaged at once, the published status the
        mission's bookkeeping once the stepping thread applied it. `press` names one press of the
        page's stop, which every try of it carries: a try that arrives after that press was
        applied (its first answer was late, the operator has released since) engages nothing
        again. True when applied."""
        if press is not None:
            if press in self._presses:
                return False
            self._presses.append(press)  # before the stop: a concurrent try of it is one already
        try:
            self.runner.stop_now("estop")
        except BaseException:
            if press is not None:
                self._presses.remove(press)  # not applied: its next try must apply it
            raise
        if self._ros_estop is not None:
            self._ros_estop.sync()
        return True

    def release_stop(self) -> None:
        self._command(self.runner.release_stop)

    def scenarios(self) -> list[str]:
        return self.provider.names()

    def load_scenario(self, name: str) -> Mission:
        """Load a scenario (or site) by name into a new mission; MissionConflict while one runs."""
        available = self.scenarios()
        if name not in available:
            raise ParamError("name", name, "must be one of " + ", ".join(available))
        return self._command(lambda: self._replace(lambda: self.runner.load(name), "load another scenario"))

    def reset(self) -> None:
        """Abort whatever runs and start a new mission on the same scenario."""
        self._command(lambda: self._replace(self.runner.reset, "reset", abort=True))

    def _replace(self, replace: Callable[[], Mission], what: str, *, abort: bool = False) -> Mission:
        """Replace the mission, keeping the old one's report and recording (app/export/records.py);
        `abort` first, so that the report kept says how the mission ended."""
        refuse_while_stopped(self.mission.glance().estopped, what)
        if abort:
            self.mission.abort()
        session = self.runner.session
        report = session.report() if session.mission.snapshot().phase != "idle" else {}
        new = replace()
        self.records.retire(session.mission, report)
        return new

    def set_speed(self, speed: float) -> float:
        updated(self.mission.config.sim.world, {"speed": speed}, prefix="sim.world.")  # same check as config.toml
        self._command(lambda: self.runner.set_speed(float(speed)))
        return float(speed)

    def set_params(self, changes: dict[str, dict[str, Any]]) -> Config:
        return self._command(lambda: self.mission.set_params(changes))
