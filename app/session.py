"""One session: a mission on one backend, with the evaluator that scores it.

The backend comes from a provider (app/backends: the embedded simulator's scenarios, or real
robots on a site); the evaluator holds whatever ground truth that provider has for it (none for
real robots). The console and the headless runs open sessions here, so neither knows which
world it talks to.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from app.backends.compose import uses_ros
from app.interfaces import Backend, BackendProvider, TruthDisplay, UgvRefused
from app.config import Config
from app.evaluation.report import Evaluator
from app.export.rosbag import RosbagRecorder
from app.export.sampler import Sampler
from app.mission.events import RECORDED
from app.mission.health import Advisories
from app.mission.sorties import DrainLog
from app.mission.mission import GaveUp, Mission, MissionConflict
from app.mission.runner import run_to_end
from app.mission.views import MissionSnapshot

Observer = Callable[[Mission], None]


@dataclass
class Session:
    name: str | None  # the scenario or site it was opened on (None: the provider's default)
    backend: Backend
    mission: Mission
    evaluator: Evaluator
    display: TruthDisplay | None = None  # the simulator's truth for the console's display, beside the mission
    outputs: Observer | None = None  # what the console publishes for ROS tools (app/ros2/outputs.py)
    rosbag: RosbagRecorder | None = None  # the console's recording as a rosbag2
    _owned: list = field(default_factory=list)  # closed with the session
    _rosbag_ended: bool = False  # the rosbag2 holds the mission's final state: nothing more until it runs again

    def observe(self, mission: Mission) -> None:
        """After each step of `mission`: the evaluator's bookkeeping, the rosbag2, the ROS outputs."""
        snapshot = mission.snapshot()
        self.evaluator.observe(snapshot)
        if self.rosbag is not None:
            self._record(mission, snapshot)
        if self.outputs is not None:
            self.outputs(mission)

    def _record(self, mission: Mission, view: MissionSnapshot) -> None:
        """The rosbag2 keeps what the MCAP recording keeps (app/export/records.py): the phases in which
        anything moves, then the final state once. Idle, or after the end, nothing: its /tf at 10 Hz
        grew an idle console by 0.15 MB a minute without end when the rosbag2 was held in memory,
        and would grow its spool on disk now. `view`: the step's snapshot, read once for all."""
        if view.phase == "idle":
            return
        running = view.phase in RECORDED
        if running or not self._rosbag_ended:
            self.rosbag.observe(mission, final=not running, view=view)
        self._rosbag_ended = not running

    def report(self) -> dict:
        return self.evaluator.report(self.mission)

    def close(self) -> None:
        self.backend.close()
        if self.rosbag is not None:
            self.rosbag.close()
        for thing in self._owned:
            thing.close()


def open_session(provider: BackendProvider, config: Config, name: str | None = None, *, seed: int | None = None,
                 adopt_site: bool = False, record: bool = False, advisories: Advisories | None = None,
                 drain: DrainLog | None = None) -> Session:
    """A new session on `provider`'s `name`. adopt_site: take the site's survey height and speed
    into the config (a scenario loaded from the console); record: keep a rosbag2 of it; drain: the
    battery drain measured in the console's earlier flights."""
    backend = provider.open(name, config, seed=seed)
    if adopt_site:
        site = backend.site
        config = config.with_changes({"uav": {"height_m": site.survey_height_m, "speed_mps": site.survey_speed_mps}})
    session = Session(name, backend, Mission(config, backend, advisories=advisories, drain=drain), Evaluator(provider.truth(backend)),
                      display=provider.display(backend), rosbag=RosbagRecorder.from_config(config.recording) if record else None)
    if _speaks_ros2(config):
        _publish_outputs(session, config)
    return session


def _speaks_ros2(config: Config) -> bool:
    """The console is on ROS 2: a backend part on ROS 2, or the simulator with `ros2.publish`."""
    return uses_ros(config) or config.ros2.publish


def open_ros_estop(config: Config, engage: Callable[[], None], engaged: Callable[[], bool]):
    """/console/estop and /console/estop_state (app/ros2/estop.py) when the console speaks ROS 2, else None:
    an emergency stop that needs no web server (a joystick, a hardware button)."""
    if not _speaks_ros2(config):
        return None
    from app.ros2.estop import RosEstop  # rclpy only when the console speaks ROS 2, as for the outputs

    return RosEstop(engage, engaged, domain=config.ros2.domain_id)


def _publish_outputs(session: Session, config: Config) -> None:
    # rclpy is imported only here: the embedded default (`make run`) runs without ROS at all
    from app.ros2.node import RosNode
    from app.ros2.outputs import RosOutputs

    ros = getattr(session.backend, "ros", None)  # a ROS 2 backend's node serves the outputs too
    robots_tf = ros is None  # robots that are not on ROS (the embedded simulator's): their TF is the outputs'
    if ros is None:
        ros = RosNode("uav_console", domain=config.ros2.domain_id)
        session._owned.append(ros)
    outputs = RosOutputs(ros, [u.name for u in session.backend.site.ugvs], robots_tf=robots_tf)
    session.outputs = Sampler.from_config(config.recording, outputs.add, images=False).observe


def run_headless(session: Session, *, max_sim_s: float = 3600.0) -> dict:
    """A whole mission as fast as the machine allows (survey, then exploration when
    `mission.explore`); returns the report with the run's wall time and real-time factor."""
    mission = session.mission
    t0 = time.perf_counter()
    try:
        mission.launch_survey()
    except (MissionConflict, UgvRefused) as exc:  # a preflight check failed, a UGV nobody could command
        mission.crash(GaveUp(f"the survey was refused: {exc}"))
    run_to_end(mission, max_sim_s=max_sim_s, observers=[session.observe])
    wall = time.perf_counter() - t0
    report = session.report()
    report["wall_time_s"] = round(wall, 2)
    t = session.backend.clock.now()
    report["sim_time_s"] = round(t, 2)
    report["real_time_factor"] = round(t / wall, 2) if wall > 0 else None
    return report
