"""A backend put together from parts, one per device kind, each chosen in config (`[backend]`).

The kinds are the interfaces of app/interfaces.py: the clock, the camera source, the vehicle
transport (MAVLink) and the UGV source. `PARTS` names what each kind may be; `mission.backend`
is a preset (`PRESETS`) that fills every part left empty, so `mission.backend = "sim"` and
`"ros2"` keep meaning what they meant. Parts on one world share its host, created once: the
simulated world (app/backends/sim.py `SimBackend`: its parts run in lockstep on its clock) or
the console's ROS 2 node (app/ros2/backend.py `RosGraph`).

What combines: the simulated world's parts render the cameras from its own vehicle and step the
robots on its own clock, so either every part is `sim` or none is; any other mix of the real
parts works (e.g. `clock = "wall"` with ROS cameras and UGVs and the vehicle on MAVLink). A
refused combination is a ParamError at startup naming the keys and what combines.

A new part (say a Zenoh UGV source) is one class behind the interface and one entry in `PARTS`.

The composed backend holds no truth: `PartsProvider.truth` and `.display` hand the simulated
world's truth to the evaluation and the console's display, beside the backend the mission holds.
"""

from __future__ import annotations

import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from app.backends.sim import SimBackend, SimDisplay, find_scenario, scenario_names, sim_truth
from app.config import Config
from app.interfaces import (Backend, BackendEvent, BackendProvider, CameraSource, Clock, Endpoint, RealtimeClock,
                            TruthDisplay, Ugv)
from app.mavlink.transport import mavlink_endpoint
from app.site import Site, load_site
from pipeline.params import ParamError

KINDS = ("clock", "cameras", "vehicle", "ugvs")  # the [backend] keys, in the order the parts are made
PRESETS = {"sim": {"clock": "sim", "cameras": "sim", "vehicle": "sim", "ugvs": "sim"},
           "ros2": {"clock": "ros2", "cameras": "ros2", "vehicle": "mavlink", "ugvs": "ros2"}}


class WallClock(RealtimeClock):
    """The system's time: real robots whose drivers publish no /clock."""

    def now(self) -> float:
        return time.time()

    def wait_past(self, t_s: float, timeout_s: float) -> None:
        time.sleep(max(0.0, min(timeout_s, t_s - time.time())))


class Assembly:
    """What the parts of one backend are made from: the config, the site, the seed, the scenario
    when the world is simulated, and the hosts parts share (made on first use)."""

    def __init__(self, config: Config, site: Site, seed: int, scenario: Any = None, node: Any = None):
        self.config, self.site, self.seed, self.scenario = config, site, seed, scenario
        self.node = node  # a ROS 2 node to put the ROS parts on (tests); None: the graph makes its own
        self.clock: Clock | None = None  # the mission's clock once made (the ROS graph stamps lost robots on it)
        self.hosts: dict[str, Any] = {}

    def sim(self) -> SimBackend:
        if "sim" not in self.hosts:
            self.hosts["sim"] = SimBackend(self.config, self.scenario, seed=self.seed)
        return self.hosts["sim"]

    def ros(self):
        if "ros2" not in self.hosts:
            from app.ros2.backend import RosGraph  # rclpy only for the ROS parts: `make run` starts without ROS

            self.hosts["ros2"] = RosGraph(self.config, self.now, node=self.node)
        return self.hosts["ros2"]

    def now(self) -> float:
        assert self.clock is not None, "the clock is made first"
        return self.clock.now()


def _ros_clock(a: Assembly) -> Clock:
    # ROS time without use_sim_time is the system's: no /clock to wait for
    return a.ros().clock() if a.config.ros2.use_sim_time else WallClock()


def _mavlink(a: Assembly) -> Endpoint:
    m = a.config.mavlink
    return mavlink_endpoint(m.connection, source_system=m.system_id, source_component=m.component_id,
                            baud=m.baud, peer=m.peer)


@dataclass(frozen=True)
class Part:
    make: Callable[..., Any]  # (Assembly) -> the part; a UGV source: (Assembly, robot name) -> Ugv
    simulated: bool = False  # a part of the simulated world (in lockstep on its clock)
    doc: str = ""


PARTS: dict[str, dict[str, Part]] = {
    "clock": {"sim": Part(lambda a: a.sim().clock, simulated=True, doc="the simulated world's"),
              "ros2": Part(_ros_clock, doc="/clock with ros2.use_sim_time, else the system time"),
              "wall": Part(lambda a: WallClock(), doc="the system time")},
    "cameras": {"sim": Part(lambda a: a.sim().cameras, simulated=True, doc="the simulated D435i"),
                "ros2": Part(lambda a: a.ros().cameras(), doc="realsense-ros topics ([ros2])")},
    "vehicle": {"sim": Part(lambda a: a.sim().mavlink(), simulated=True, doc="the simulated PX4 ([sim.px4])"),
                "mavlink": Part(_mavlink, doc="mavlink.connection: PX4, PX4 SITL or `app robots`")},
    "ugvs": {"sim": Part(lambda a, name: a.sim().ugvs[name], simulated=True, doc="the simulated TurtleBot3s"),
             "ros2": Part(lambda a, name: a.ros().ugv(name), doc="scan, odom and cmd_vel per namespace ([ros2])")},
}


def selected(config: Config) -> dict[str, str]:
    """The part of each kind `config` names (an empty `[backend]` key: `mission.backend`'s preset);
    ParamError names an unknown part or a combination that cannot work."""
    preset = PRESETS[config.mission.backend]
    parts = {kind: getattr(config.backend, kind) or preset[kind] for kind in KINDS}
    for kind, name in parts.items():
        if name not in PARTS[kind]:
            raise ParamError(f"backend.{kind}", name, "must be one of " + ", ".join(
                f"{n!r} ({p.doc})" for n, p in PARTS[kind].items()) + " (empty: mission.backend's)")
    simulated = [kind for kind in KINDS if PARTS[kind][parts[kind]].simulated]
    if simulated and len(simulated) < len(KINDS):
        real = ", ".join(f"backend.{k} = {parts[k]!r}" for k in KINDS if k not in simulated)
        others = ", ".join(f"{k} " + " or ".join(repr(n) for n, p in PARTS[k].items() if not p.simulated) for k in KINDS)
        raise ParamError("backend", ", ".join(f"{k} = {parts[k]!r}" for k in KINDS),
                         f"backend.{', backend.'.join(simulated)} = 'sim' cannot be combined with {real}: the "
                         "simulated world renders its cameras from its own vehicle and steps its robots on its own "
                         "clock, so either all of backend.clock, backend.cameras, backend.vehicle and backend.ugvs "
                         f"are 'sim' (mission.backend = 'sim') or none is ({others}, in any mix); a simulated world "
                         "with an external PX4 SITL is not supported")
    return parts


def uses_ros(config: Config) -> bool:
    """A part is on ROS 2 (the console's node then serves the ROS outputs too)."""
    return any(name == "ros2" for name in selected(config).values())


class ComposedBackend(Backend):
    """The mission's world made of parts: their step, events and close, on the parts' clock."""

    def __init__(self, a: Assembly, parts: dict[str, str]):
        self.site, self.seed, self.tick_s = a.site, a.seed, a.config.backend.tick_s
        # the vehicle first: a port in use fails here, before any ROS node or thread is started
        self._end: Endpoint = PARTS["vehicle"][parts["vehicle"]].make(a)
        try:
            self.clock = a.clock = PARTS["clock"][parts["clock"]].make(a)
            self.cameras: CameraSource = PARTS["cameras"][parts["cameras"]].make(a)
            self.ugvs: dict[str, Ugv] = {u.name: PARTS["ugvs"][parts["ugvs"]].make(a, u.name) for u in a.site.ugvs}
        except BaseException:
            self._hosts = list(a.hosts.values())
            self.close()
            raise
        self._hosts = list(a.hosts.values())
        self.realtime = isinstance(self.clock, RealtimeClock)
        # the ROS 2 node the parts run on, for the console's ROS outputs and a remote robot side's truth
        self.ros = a.hosts["ros2"].ros if "ros2" in a.hosts else None
        self._t_step = -float("inf")

    def mavlink(self) -> Endpoint:
        return self._end

    def step(self) -> None:
        if isinstance(self.clock, RealtimeClock):
            now = self.clock.now()
            self.clock.wait_past(max(now, self._t_step) + self.tick_s, timeout_s=min(0.05, 5 * self.tick_s))
            self._t_step = self.clock.now()
        for host in self._hosts:  # the simulated world moves on by a tick; the ROS graph looks for silent topics
            host.step()

    def poll_events(self) -> list[BackendEvent]:
        return [e for host in self._hosts for e in host.poll_events()]

    def close(self) -> None:
        self._end.close()
        for host in self._hosts:
            host.close()


class PartsProvider(BackendProvider):
    """Backends of `parts` (`selected(config)`): on the simulated world, one per built-in scenario
    or scenario file (`scenario` when none is named); on real parts, the one `site` (else the
    scenario's). `truth`: how the evaluation learns the truth of a robot side in another process
    (`app robots`), given the backend; the simulated world's own truth it takes from the world."""

    def __init__(self, parts: dict[str, str], *, scenario: Any = None, site: Site | None = None,
                 truth: Callable[[Backend], Any] | None = None, node: Any = None):
        self.parts = parts
        self.simulated = PARTS["clock"][parts["clock"]].simulated
        if scenario is None and (self.simulated or site is None):
            raise ValueError("a simulated world needs a scenario, real robots a site or a scenario")
        self.scenario = scenario
        self.site = scenario.site() if self.simulated or site is None else site
        self._remote_truth = truth
        self._node = node  # the ROS parts' node (tests); None: they make their own
        self._worlds: weakref.WeakKeyDictionary[Backend, SimBackend] = weakref.WeakKeyDictionary()

    def names(self) -> list[str]:
        return scenario_names() if self.simulated else [self.site.name]

    def open(self, name: str | None, config: Config, *, seed: int | None = None) -> ComposedBackend:
        if not self.simulated:
            return ComposedBackend(Assembly(config, self.site, 0 if seed is None else int(seed), node=self._node),
                                   self.parts)
        scenario = find_scenario(name, self.scenario, config)
        a = Assembly(config, scenario.site(), scenario.seed if seed is None else int(seed), scenario)
        backend = ComposedBackend(a, self.parts)
        self._worlds[backend] = a.sim()
        return backend

    def world(self, backend: Backend) -> SimBackend | None:
        """The simulated world a backend it opened runs on (tests and benchmarks that inspect or push
        it; the console and the mission never ask), else None."""
        return self._worlds.get(backend)

    def truth(self, backend: Backend):
        world = self.world(backend)
        if world is not None:
            return sim_truth(world)
        return None if self._remote_truth is None else self._remote_truth(backend)

    def display(self, backend: Backend) -> TruthDisplay | None:
        world = self.world(backend)
        return None if world is None else SimDisplay(world)


def provider(config: Config, scenario: Any, *, truth: Callable[[Backend], Any] | None = None) -> PartsProvider:
    """The backends `config` names, on `scenario` (and the other scenarios) or on `ros2.site`;
    ParamError names a part or a combination that cannot work."""
    return PartsProvider(selected(config), scenario=scenario,
                         site=load_site(config.ros2.site) if config.ros2.site else None, truth=truth)


class SimProvider(PartsProvider):
    """The `sim` preset: the embedded simulator on `scenario` (and the other scenarios)."""

    def __init__(self, scenario: Any):
        super().__init__(PRESETS["sim"], scenario=scenario)


class Ros2Provider(PartsProvider):
    """The `ros2` preset on `site`: the robots are whatever answers on the topics."""

    def __init__(self, site: Site, *, truth: Callable[[Backend], Any] | None = None, node: Any = None):
        super().__init__(PRESETS["ros2"], site=site, truth=truth, node=node)
