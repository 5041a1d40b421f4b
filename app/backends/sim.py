"""The embedded simulator's parts of a backend (the fast headless default; app/backends/compose.py
puts them together).

`SimBackend` is the simulated world (app/sim) of one scenario on its fixed tick, and the host of
the four `sim` parts: its clock; the simulated PX4, which speaks real MAVLink bytes to the mission
over an in-memory pipe (`sim.px4.transport = "memory"`) or over UDP sockets on loopback (`"udp"`);
the cameras, which deliver every frame falling due at the processing rates
(`sim.camera.color_process_hz`, `sim.camera.depth_process_hz`) with their latency; and each UGV,
which delivers its scans, odometry and what its bumper and cliff sensors report. Which frames are
rendered depends on the clock alone, never on what they show. It is a whole Backend on its own too
(tests, the evaluation's exploration runs).

Its truth leaves only through `sim_truth` (the evaluation) and `SimDisplay` (the console's
display), which the provider hands out beside the backend the mission holds. The scenario catalogue
(files, built-ins, the random arena generator) is reached through here too, so that the wiring
above (app/sweep) opens scenarios without importing the simulator's insides.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from app.interfaces import (Backend, CameraSource, Clock, ColorImage, DepthImage, FrameCounts, Ghosts, GhostScene,
                            RobotEvent, TruthDisplay, Ugv, UgvReadings)
from app.config import Config
from app.sim.truth import SimTruth
from app.mavlink.transport import Endpoint, memory_pipe, udp_pair
from app.sim.engine import FrameThrottle, Simulation, StepOutput
from app.sim.px4 import SimulatedPx4
# the scenario catalogue is re-exported (`x as x`) for the wiring that opens scenarios (app/sweep)
from app.sim.arenas import random_arena as random_arena
from app.sim.scenario import SCENARIO_DIR as SCENARIO_DIR, check_seed as check_seed
from app.sim.scenario import Scenario, ScenarioError, builtin_scenarios, load_scenario
from app.sim.world import WALL_THICKNESS_M, ugv_mesh
from pipeline.frames import PoseBuffer
from pipeline.params import ParamError
log = logging.getLogger(__name__)

CONTACT_EVENT = {"collision": "bumper", "hole_fall": "cliff"}  # what the robot's own sensors report


class SimClock(Clock):
    def __init__(self, sim: Simulation):
        self._sim = sim

    def now(self) -> float:
        return self._sim.t_s


class SimCameras(CameraSource):
    """The simulated D435i: frames falling due at the processing rates while streaming."""

    def __init__(self, backend: "SimBackend", config: Config):
        self._backend = backend
        self._sim = backend.sim
        cam = config.sim.camera
        self.throttle = FrameThrottle(self._sim, cam.color_process_hz, cam.depth_process_hz)
        self._color: list[ColorImage] = []
        self._depth: list[DepthImage] = []
        self._offset_s, self._drift, self._jitter_s = cam.clock_offset_s, cam.clock_drift_ppm * 1e-6, \
            cam.clock_jitter_ms * 1e-3
        self._stamp_rng = np.random.default_rng((backend.seed, 13))
        self._idle_every_s: float | None = None
        self._idle_next = {"color": 0.0, "depth": 0.0}  # [s] the next idle frame of each kind falls due then
        self._received = {"color": 0, "depth": 0}
        self.stop()

    def idle(self, every_s: float | None) -> None:
        """Idle, a frame of an unchanged scene is its predecessor again, not rendered
        (app/sim/render.py FramePipeline.reuse_unchanged): the preflight sees the camera alive,
        an idle console at rest renders nothing. Streaming, every frame is rendered."""
        self._idle_every_s = every_s
        self._sim.frames.reuse_unchanged(every_s is not None)
        self._idle_next = {"color": 0.0, "depth": 0.0}  # the first frame due after the change comes at once

    def wanted(self) -> tuple[bool, bool]:
        """(colour, depth) to render in the tick about to run: the throttle's, and while idle one of
        each kind per `idle` period. A frame not rendered costs nothing; its index is used up, so
        the frames rendered later are the same whatever was skipped (app/sim/engine.py)."""
        wanted = dict(zip(("color", "depth"), self.throttle.wanted()))
        if self._idle_every_s is not None:
            t_next = self._sim.t_s + self._sim.tick_s
            for kind, due in wanted.items():
                if due and t_next + 1e-9 >= self._idle_next[kind]:
                    self._idle_next[kind] = t_next + self._idle_every_s
                else:
                    wanted[kind] = False
        return wanted["color"], wanted["depth"]

    def start(self) -> None:
        for kind in ("color", "depth"):
            self._sim.enable(kind, True)

    def stop(self) -> None:
        for kind in ("color", "depth"):
            self._sim.enable(kind, False)
        self._color.clear()
        self._depth.clear()

    def host_clock(self, now_s: float) -> float:
        """The companion computer's clock: apart from PX4's (the simulation's) by an offset and a drift."""
        return now_s + self._offset_s + self._drift * now_s

    def _stamp(self, capture_s: float) -> float:
        jitter = self._stamp_rng.normal(0.0, self._jitter_s) if self._jitter_s > 0 else 0.0
        return self.host_clock(capture_s) + jitter

    def frame_counts(self) -> tuple[FrameCounts, ...]:
        # in process nothing is on the way: every frame rendered arrives, in order
        return tuple(FrameCounts(kind, f"sim:{kind}", n, 0, 0) for kind, n in self._received.items())

    def arrive(self, out: StepOutput) -> None:
        self._received["color"] += len(out.color)
        self._received["depth"] += len(out.depth)
        for f in out.color:
            self._color.append(ColorImage(self._stamp(f.stamp_s), f.image, f.K, f.dist_coeffs, f.T_uav_camera,
                                          f.index))
        for f in out.depth:
            self._depth.append(DepthImage(self._stamp(f.stamp_s), f.depth, f.K, f.T_uav_camera, f.index))

    def poll(self) -> tuple[list[ColorImage], list[DepthImage]]:
        color, depth = self._color, self._depth
        self._color, self._depth = [], []
        return color, depth

    def onboard_poses(self) -> PoseBuffer:
        return self._backend.vehicle.estimate_log


class SimUgv(Ugv):
    def __init__(self, backend: "SimBackend", name: str):
        self.name = name
        self._backend = backend
        self.started = False
        self._readings = UgvReadings()

    def start(self) -> None:
        self.started = True
        for sensor in ("lidar", "odom"):
            self._backend.sim.enable(sensor, True)

    def arrive(self, out: StepOutput) -> None:
        if not self.started:
            return
        if self.name in out.scans:
            self._readings.scans.append(out.scans[self.name])
        if self.name in out.odometry:
            self._readings.odometry.append(out.odometry[self.name])
        for e in out.events:
            if e.ugv == self.name:
                self._readings.events.append(RobotEvent(e.t_s, CONTACT_EVENT[e.kind]))

    def poll(self) -> UgvReadings:
        r, self._readings = self._readings, UgvReadings()
        return r

    def cmd_vel(self, v: float, w: float) -> None:
        self._backend.sim.cmd_vel(self.name, v, w)

    def stop(self) -> None:
        self._backend.sim.stop_ugv(self.name)


class SimBackend(Backend):
    """The simulated world of one scenario on one clock."""

    def __init__(self, config: Config, scenario: Scenario, *, seed: int | None = None):
        self.scenario = scenario
        self.site = scenario.site()
        self.seed = scenario.seed if seed is None else int(seed)
        self.sim = Simulation(config, scenario, seed=self.seed)
        self.tick_s = self.sim.tick_s
        self.clock = SimClock(self.sim)
        pipe = udp_pair if config.sim.px4.transport == "udp" else memory_pipe
        self._ground_end, self._vehicle_end = pipe(seed=self.seed)
        self.vehicle = SimulatedPx4(config, scenario, self._vehicle_end, seed=self.seed)
        for sensor in ("lidar", "odom"):  # the UGVs' sensors stream once the fleet subscribes
            self.sim.enable(sensor, False)
        self.cameras = SimCameras(self, config)
        self.ugvs = {u.name: SimUgv(self, u.name) for u in scenario.ugvs}

    def mavlink(self) -> Endpoint:
        return self._ground_end

    def step(self) -> None:
        color, depth = self.cameras.wanted()
        out = self.sim.step_flown(self.vehicle, color=color, depth=depth)
        self.cameras.arrive(out)
        for ugv in self.ugvs.values():
            ugv.arrive(out)
        for ev in out.events:
            log.warning("%s: %s with %s at t=%.2f s", ev.ugv, ev.kind, ev.what, ev.t_s)

    def close(self) -> None:
        for end in (self._ground_end, self._vehicle_end):
            end.close()
        self.sim.close()


class SimDisplay(TruthDisplay):
    """The embedded simulator's truth, drawn as ghosts beside the mission's estimates."""

    def __init__(self, backend: SimBackend):
        self._backend = backend

    def ghosts(self) -> Ghosts:
        b = self._backend
        return Ghosts(b.vehicle.true_pose(), dict(b.sim.world.ugv_poses))

    def ghost_scene(self) -> GhostScene:
        return ghost_scene(self._backend.scenario)


def ghost_scene(scenario: Scenario) -> GhostScene:
    """The scenario's geometry for the 3D view (what a simulator may draw)."""
    sx, sy = scenario.arena.size
    perimeter = (((0.0, 0.0), (sx, 0.0)), ((sx, 0.0), (sx, sy)), ((sx, sy), (0.0, sy)), ((0.0, sy), (0.0, 0.0)))
    body = ugv_mesh()
    return GhostScene(walls=perimeter + tuple(scenario.arena.walls), wall_height=scenario.arena.wall_height,
                      wall_thickness=WALL_THICKNESS_M,
                      obstacles=tuple((o.kind, o.center, o.size, o.yaw_deg) for o in scenario.obstacles),
                      ugv_vertices=np.asarray(body.vertices), ugv_triangles=np.asarray(body.triangles))


def scenario_names() -> list[str]:
    """What the operator may open on the simulator (GET /api/scenarios)."""
    return builtin_scenarios()


def find_scenario(name: str | None, default: Scenario, config: Config) -> Scenario:
    """A built-in scenario by name or a scenario file (None or `default`'s name: `default`);
    ParamError names a bad name."""
    if name is None or name == default.name:
        return default
    available = scenario_names()
    if name not in available and not Path(name).suffix:
        raise ParamError("name", name, "must be one of " + ", ".join(available))
    try:
        return load_scenario(name, limits=config.sim.world)
    except ScenarioError as exc:
        raise ParamError("name", name, str(exc)) from None


def sim_truth(world: SimBackend) -> SimTruth:
    """The ground truth of a simulated world, for the evaluation alone."""
    return SimTruth(world.scenario, world.sim.world, world.sim.truth)
