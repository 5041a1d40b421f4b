"""The one simulation clock: the World, the UAV's cameras, the UGVs with their LiDARs and odometry.

Time advances in fixed ticks (`backend.tick_s`); t = tick * tick_s, never accumulated. Each sensor
fires at its own rate: frame n of a sensor at rate f is due at the first tick at or after n / f.

Randomness: one `np.random.SeedSequence(seed)` and, under it, a stream per sensor keyed by the
sensor's name (CRC-32, app/sim/realism.py), so adding a sensor or a UGV changes no other stream; camera frames and
scans draw from a generator keyed by (sensor, frame index), so skipping frames (cameras off,
frames not rendered because the consumer is busy) changes nothing in the others. Same scenario,
same seed, same calls => the same data, bit for bit.

Camera frames are rendered from their capture (the true UAV and UGV poses then) and handed out
when they reach the ground station (`delivered_s`, the latency model of app/sim/camera.py), in
capture order; in between they render in process or in worker processes (app/sim/render.py,
`sim.camera.render_workers`), with the same result. While the cameras idle, a frame whose scene
is unchanged is the one before it again, under its own stamp and index (app/sim/render.py).
Scans and odometry are handed out at capture (they live on the UGVs with their consumers).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from app.config import Config
from app.sim.camera import ColorFrame, DepthFrame
from app.interfaces import LaserScan, Odometry
from app.sim.lidar import Lidar
from app.sim.realism import sequence
from app.sim.render import CameraRig, FramePipeline, Pending, RenderJob
from app.sim.scenario import Scenario
from app.sim.ugv import ContactEvent, ReportedUgv, Ugv
from app.sim.world import World

log = logging.getLogger(__name__)


class Flown(Protocol):
    """What flies the UAV (app/sim/px4.py SimulatedPx4): advanced to a time, then asked its true pose."""

    def step(self, now_s: float) -> None: ...

    def true_pose(self) -> np.ndarray: ...

SENSORS = ("color", "depth", "lidar", "odom")


@dataclass
class StepOutput:
    """What one tick produced."""

    t_s: float  # simulation time at the end of the tick [s]
    color: list[ColorFrame] = field(default_factory=list)  # delivered at this tick
    depth: list[DepthFrame] = field(default_factory=list)  # delivered at this tick
    scans: dict[str, LaserScan] = field(default_factory=dict)  # UGV name -> scan captured now
    odometry: dict[str, Odometry] = field(default_factory=dict)  # UGV name -> odometry now
    events: list[ContactEvent] = field(default_factory=list)  # collisions, hole falls
    skipped: list[str] = field(default_factory=list)  # camera frames due now but not rendered


class _Schedule:
    """Frame n due at the first tick k with k * tick >= n / rate (integer frame counting)."""

    def __init__(self, rate_hz: float, tick_s: float):
        self.rate_hz, self.tick_s = rate_hz, tick_s
        self.n = 0

    def due_tick(self, n: int) -> int:
        return math.ceil(n / (self.rate_hz * self.tick_s) - 1e-9)

    def take(self, tick: int) -> int | None:
        """The frame index due at `tick`, if any (at most one per tick: faster rates are capped)."""
        if tick < self.due_tick(self.n):
            return None
        n = self.n
        while self.due_tick(self.n) <= tick:
            self.n += 1
        return n


class FrameThrottle:
    """Which camera frames falling due to render: at most `color_hz` / `depth_hz` of each (a
    driver's frame-rate setting); decided by the clock alone."""

    def __init__(self, sim: "Simulation", color_hz: float, depth_hz: float):
        self._sim = sim
        self._rate = {"color": color_hz, "depth": depth_hz}
        self._next = {"color": 0.0, "depth": 0.0}

    def wanted(self) -> tuple[bool, bool]:
        """(colour, depth) for the tick about to run."""
        t_next = self._sim.t_s + self._sim.tick_s + 1e-9
        out = []
        for kind in ("color", "depth"):
            due = self._sim.enabled[kind] and self._sim.next_due_s(kind) <= t_next and t_next >= self._next[kind]
            if due:
                self._next[kind] = t_next + 1.0 / self._rate[kind]
            out.append(due)
        return out[0], out[1]


class Simulation:
    """The simulated world and every sensor on one clock.

    `step(T_map_uav_true)` advances one tick with the UAV at that true pose (from the simulated
    PX4) and returns the sensor outputs of that tick.
    """

    def __init__(self, config: Config, scenario: Scenario, *, seed: int | None = None, external: tuple[str, ...] = ()):
        """`external`: the scenario's UGVs another node drives (ReportedUgv: placed where their own
        odometry or truth topic says, `report_pose`); the simulation steps and senses only the others."""
        self.config = config
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else int(seed)
        cam, ugv = config.sim.camera, config.sim.ugv
        rig = CameraRig.build(config, scenario, self.seed)
        self.errors = rig.errors
        self.world: World = rig.world
        self.tick_s = config.backend.tick_s
        self.tick = 0
        self.color_camera, self.depth_camera = rig.color, rig.depth
        self.frames = FramePipeline(config, scenario, self.seed, rig, workers=cam.render_workers)
        self.ugvs = {u.name: Ugv(self.world, u.name, ugv, self._stream(f"ugv/{u.name}"))
                     for u in scenario.ugvs if u.name not in external}
        self.reported = {name: ReportedUgv(self.world, name) for name in external}
        self.lidars = {name: Lidar(self.world, ugv, frame_id=f"{name}/base_scan") for name in self.ugvs}
        self.enabled = dict.fromkeys(SENSORS, True)
        self._schedules = {"color": _Schedule(cam.color_rate_hz, self.tick_s),
                           "depth": _Schedule(cam.depth_rate_hz, self.tick_s),
                           "lidar": _Schedule(ugv.lidar_rate_hz, self.tick_s),
                           "odom": _Schedule(ugv.odom_rate_hz, self.tick_s)}
        self._in_flight: dict[str, list[Pending]] = {"color": [], "depth": []}
        self._last_delivery = {"color": -math.inf, "depth": -math.inf}
        self._on_demand = 0
        self.color_frames_lost = 0  # sim.camera.drop_color_frames at work
        self.events: list[ContactEvent] = []

    # --- randomness -----------------------------------------------------------------------

    def _sequence(self, name: str, *index: int) -> np.random.SeedSequence:
        return sequence(self.seed, name, *index)

    def _stream(self, name: str, *index: int) -> np.random.Generator:
        return np.random.default_rng(self._sequence(name, *index))

    # --- the clock ------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Simulation time [s]."""
        return self.tick * self.tick_s

    def enable(self, sensor: str, on: bool = True) -> None:
        """Turn a sensor ("color", "depth", "lidar", "odom") on or off (e.g. cameras after landing)."""
        if sensor not in SENSORS:
            raise ValueError(f"unknown sensor {sensor!r}; known: {', '.join(SENSORS)}")
        was = self.enabled["color"] or self.enabled["depth"]
        self.enabled[sensor] = bool(on)
        if was and not (self.enabled["color"] or self.enabled["depth"]):
            self.frames.idle()  # no camera streams: its render workers end (they start at the next frame)

    def next_due_s(self, sensor: str) -> float:
        """Capture time [s] of the sensor's next frame."""
        s = self._schedules[sensor]
        return s.due_tick(s.n) * self.tick_s

    def markers_in_view(self, T_map_uav: np.ndarray) -> list[str]:
        """UGVs whose marker the colour camera would frame from this UAV pose (no occlusion test):
        a runner can skip rendering colour frames that cannot hold a detection."""
        return self.color_camera.markers_in_view(self.color_camera.T_map_camera(T_map_uav))

    def cmd_vel(self, name: str, v: float, w: float) -> None:
        """Command UGV `name` (see Ugv.cmd_vel)."""
        self.ugvs[name].cmd_vel(v, w)

    def report_pose(self, name: str, pose: tuple[float, float, float], *, source: str = "reported odometry",
                    in_map: bool = False) -> None:
        """External UGV `name`'s pose (x [m], y [m], yaw [rad]) heard now: its odometry's (in its odom
        frame), or with `in_map` a truth topic's (see ReportedUgv.report)."""
        self.events += self.reported[name].report(self.t_s, pose, source=source, in_map=in_map)

    def stop_ugv(self, name: str) -> None:
        """Brake UGV `name` to rest (see SimUgv.stop)."""
        self.ugvs[name].stop()

    def step(self, T_map_uav_true: np.ndarray, *, color: bool = True, depth: bool = True) -> StepOutput:
        """Advance one tick; the UAV is at `T_map_uav_true` (4x4, base_link in map) at its end.

        `color` / `depth` False: a camera frame falling due now is not rendered (counted in
        `skipped`), e.g. because its consumer is still busy; its index is used up all the same.
        """
        self.tick += 1
        t = self.t_s
        out = StepOutput(t)
        for ugv in self.ugvs.values():
            out.events += ugv.step(t, self.tick_s)
        self.events += out.events
        if self._schedules["odom"].take(self.tick) is not None and self.enabled["odom"]:
            out.odometry = {name: ugv.odometry(t) for name, ugv in self.ugvs.items()}
        if (n := self._schedules["lidar"].take(self.tick)) is not None and self.enabled["lidar"]:
            for name, lidar in self.lidars.items():
                out.scans[name] = lidar.scan(t, self.world.T_map_base(name), self._stream(f"lidar/{name}", n))
        for kind, camera, want in (("color", self.color_camera, color), ("depth", self.depth_camera, depth)):
            n = self._schedules[kind].take(self.tick)
            if n is None or not self.enabled[kind]:
                continue
            if not want:
                out.skipped.append(kind)
                continue
            if kind == "color" and self._lost(t, n):
                self.color_frames_lost += 1
                continue
            rng = self._stream(kind, n)
            # the delivery is drawn now, the render may finish later: see app/sim/render.py
            delivered = max(t + camera.latency(t, rng), self._last_delivery[kind])  # in capture order
            self._last_delivery[kind] = delivered
            job = RenderJob(kind, n, t, np.array(T_map_uav_true, float), dict(self.world.ugv_poses), rng, delivered)
            self._in_flight[kind].append(self.frames.submit(job))
        for kind in ("color", "depth"):
            queue = self._in_flight[kind]
            while queue and queue[0].delivered_s <= t + 1e-9:
                getattr(out, kind).append(self.frames.take(queue.pop(0)))
        return out

    def step_flown(self, vehicle: "Flown", *, color: bool = True, depth: bool = True) -> StepOutput:
        """`step` with the UAV flown by the simulated PX4 `vehicle`: the vehicle goes first, to the
        tick's end, where that tick's frames are stamped. Rendered at its pose of the tick before,
        every frame was 10 ms stale, and the attitude's ripple under the 20 Hz setpoint stream,
        sampled by the camera always at the same phase of it, tilted every frame alike (0.13 to
        0.15 deg of pitch, which the floor fit of pipeline/mount_calibration.py saw)."""
        vehicle.step((self.tick + 1) * self.tick_s)
        return self.step(vehicle.true_pose(), color=color, depth=depth)

    def close(self) -> None:
        """End the render workers, if any (frames still in flight are dropped)."""
        self.frames.close()

    def _lost(self, t_s: float, n: int) -> bool:
        """Colour frame `n` is lost on its way (`sim.camera.drop_color_frames`), drawn from its own
        stream so that a run repeats and the other sensors' draws do not move."""
        cam = self.config.sim.camera
        if cam.drop_color_frames <= 0.0 or (0.0 < cam.drop_color_until_s <= t_s):
            return False
        return bool(self._stream("color/lost", n).random() < cam.drop_color_frames)

    def render_color(self, T_map_uav: np.ndarray) -> ColorFrame:
        """A colour frame now, outside the schedule (e.g. for the console); its own random stream."""
        self._on_demand += 1
        return self.color_camera.frame(self.t_s, T_map_uav, self._stream("color/on_demand", self._on_demand))

    def render_depth(self, T_map_uav: np.ndarray) -> DepthFrame:
        """A depth frame now, outside the schedule; its own random stream."""
        self._on_demand += 1
        return self.depth_camera.frame(self.t_s, T_map_uav, self._stream("depth/on_demand", self._on_demand))

    def truth(self) -> dict:
        """Ground truth for the report: per UGV path length, collisions, hole falls, true pose, and
        what they are scored from ("simulated", or an external UGV's "reported odometry")."""
        out = {name: {"pose": ugv.pose, "path_length_m": ugv.path_length_m, "collisions": ugv.collisions,
                      "hole_falls": sum(e.kind == "hole_fall" for e in ugv.events), "stuck": ugv.stuck,
                      "scored_from": "simulated"}
               for name, ugv in self.ugvs.items()}
        for name, r in self.reported.items():
            out[name] = {"pose": r.pose, "path_length_m": r.path_length_m, "collisions": r.collisions,
                         "hole_falls": sum(e.kind == "hole_fall" for e in r.events),
                         "scored_from": r.source}
        return out
