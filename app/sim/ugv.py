"""A TurtleBot3-Burger-like UGV: differential drive, wheel odometry with drift, contacts.

`cmd_vel(v, w)` sets the commanded twist (like geometry_msgs/Twist on cmd_vel); each `step(dt)`
ramps the actual twist toward it within the acceleration limits, moves the true pose in the World
and integrates the wheel odometry. A command older than `cmd_timeout_s` is dropped (the robot
ramps to rest, as the TurtleBot3 firmware does 0.5 s after its last cmd_vel): a console that stops
talking does not leave it driving. The odometry has a per-robot wheel-radius (distance) and
wheel-base (turn) scale error, a heading bias while moving (a gyro's), a random walk growing with
the square root of the distance and angle travelled and, with `odom_slip_sd`, wheel slip (a share
of the wheel travel lost, drawn anew per patch of floor), all drawn from the robot's own seeded stream.
It is published as T_odom_base with `robot_k/odom` = the robot's start pose (REP-105).

Contacts (ground truth, never seen by the robot): a step that would put the footprint into a
wall, into an obstacle taller than the wheel clearance or into another UGV is refused: the robot
stays where it was, its twist drops to zero, its wheels stall (odometry does not move) and one
collision is counted per contact episode. A wheel over a hole is a hole fall: the robot is stuck
there for good.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from app.interfaces import Odometry
from app.config import SimUgvConfig
from app.site import UGV_RADIUS_M
from app.sim.world import World
from pipeline.frames import pose2d, wrap_angle

log = logging.getLogger(__name__)

CONTACT_RESET_M = 0.02  # a new collision counts once the robot drove this far since the last


@dataclass(frozen=True)
class ContactEvent:
    """Ground truth: a collision or a hole fall."""

    t_s: float
    ugv: str
    kind: str  # "collision" | "hole_fall"
    what: str  # "wall", "obstacle 3", "ugv robot_2", "hole 1"
    pose: tuple[float, float, float]  # true (x, y, yaw) where it happened


def _integrate(x: float, y: float, yaw: float, ds: float, dyaw: float) -> tuple[float, float, float]:
    """Move by ds along the arc turning by dyaw (midpoint rule)."""
    mid = yaw + dyaw / 2
    return x + ds * math.cos(mid), y + ds * math.sin(mid), float(wrap_angle(yaw + dyaw))


def placed_at(world: World, name: str, pose: tuple[float, float, float]) -> tuple[str | None, list]:
    """UGV `name` put at `pose` in `world`: what its footprint overlaps there (a wall, an obstacle,
    another UGV; None: nothing) and the holes under it (a simulated robot's step and a reported one's pose)."""
    world.set_ugv_pose(name, *pose)
    obstacles, holes, wall = world.ugv_contacts(name)
    others = [n for n, p in world.ugv_poses.items()
              if n != name and math.hypot(p[0] - pose[0], p[1] - pose[1]) < 2 * UGV_RADIUS_M]
    what = "wall" if wall else f"obstacle {obstacles[0]}" if obstacles else f"ugv {others[0]}" if others else None
    return what, holes


class Ugv:
    """One simulated UGV in a World; `rng` is its own stream (odometry errors and noise)."""

    def __init__(self, world: World, name: str, config: SimUgvConfig, rng: np.random.Generator):
        self.world = world
        self.name = name
        self.config = config
        self._rng = rng
        self.start = world.ugv_poses[name]
        self._pose = self.start  # ours: the World skips moves under 1e-6
        self.v = self.w = 0.0  # actual twist
        self._cmd = (0.0, 0.0)
        self._cmd_age_s = 0.0  # since the last cmd_vel
        self._braking = False  # stop(): decelerating at the brake limit until the next motion command
        self._odom = (0.0, 0.0, 0.0)  # (x, y, yaw) in odom
        self._odom_twist = (0.0, 0.0)
        # per-robot calibration errors, fixed for the run
        self.odom_scale = 1.0 + config.odom_scale_sd * float(rng.standard_normal())
        self.odom_yaw_scale = 1.0 + config.odom_yaw_scale_sd * float(rng.standard_normal())
        self.odom_yaw_bias = math.radians(config.odom_yaw_drift_deg_s) * float(rng.standard_normal())
        self.path_length_m = 0.0
        self.collisions = 0
        self.stuck = False
        self.events: list[ContactEvent] = []
        self._free_m = math.inf  # distance driven since the last refused step
        self._slip, self._slip_left_m = 0.0, 0.0  # the current patch's slip and the distance left on it

    @property
    def pose(self) -> tuple[float, float, float]:
        """True (x [m], y [m], yaw [rad]) in map."""
        return self._pose

    @property
    def command(self) -> tuple[float, float, bool]:
        """What the motors are told now: (v [m/s], w [rad/s], braking) (tests of the stop path)."""
        return (*self._cmd, self._braking)

    def cmd_vel(self, v: float, w: float) -> None:
        """Command a forward speed [m/s] and turn rate [rad/s]; clipped to the robot's limits."""
        cfg = self.config
        if not (math.isfinite(v) and math.isfinite(w)):
            raise ValueError(f"cmd_vel({v!r}, {w!r}): speeds must be finite numbers")
        self._cmd = (float(np.clip(v, -cfg.ugv_max_v_mps, cfg.ugv_max_v_mps)),
                     float(np.clip(w, -cfg.ugv_max_w_rad_s, cfg.ugv_max_w_rad_s)))
        self._cmd_age_s = 0.0
        if self._cmd != (0.0, 0.0):
            self._braking = False

    def stop(self) -> None:
        """Stop now: zero velocity at the brake limit (the motors hold, they do not coast at the
        acceleration limit of a velocity ramp), until the next motion command."""
        self._cmd = (0.0, 0.0)
        self._braking = True

    def step(self, t_s: float, dt: float) -> list[ContactEvent]:
        """Advance by dt [s] ending at time t_s; returns the contact events of this step."""
        if self.stuck:
            self.v = self.w = 0.0
            self._odom_twist = (0.0, 0.0)
            return []
        cfg = self.config
        self._cmd_age_s += dt
        if self._cmd_age_s > cfg.cmd_timeout_s:
            self._cmd = (0.0, 0.0)
        a, alpha = (cfg.ugv_brake_mps2, cfg.ugv_brake_rad_s2) if self._braking else \
            (cfg.ugv_accel_mps2, cfg.ugv_ang_accel_rad_s2)
        # min/max, not np.clip: on two floats every tick of every UGV it was 2 % of a headless mission
        self.v += min(max(self._cmd[0] - self.v, -a * dt), a * dt)
        self.w += min(max(self._cmd[1] - self.w, -alpha * dt), alpha * dt)
        ds, dyaw = self.v * dt, self.w * dt
        if ds == 0.0 and dyaw == 0.0:
            self._odom_twist = (0.0, 0.0)
            return []
        old = self.pose
        new = _integrate(*old, ds, dyaw)
        what, holes = placed_at(self.world, self.name, new)
        events = []
        if what is not None:
            self.world.set_ugv_pose(self.name, *old)
            self.v = self.w = 0.0
            self._odom_twist = (0.0, 0.0)
            if self._free_m > CONTACT_RESET_M:
                events.append(ContactEvent(t_s, self.name, "collision", what, old))
                self.collisions += 1
                log.info("%s collided with %s at t=%.2f s", self.name, what, t_s)
            self._free_m = 0.0
            self.events += events
            return events
        self._pose = new
        self._free_m += abs(ds)
        self.path_length_m += abs(ds)
        self._integrate_odometry(ds, dyaw, dt)
        if holes:
            self.stuck = True
            self.v = self.w = 0.0
            events.append(ContactEvent(t_s, self.name, "hole_fall", f"hole {holes[0]}", new))
            log.info("%s fell into hole %d at t=%.2f s", self.name, holes[0], t_s)
        self.events += events
        return events

    def _integrate_odometry(self, ds: float, dyaw: float, dt: float) -> None:
        cfg = self.config
        n = self._rng.standard_normal(2)
        ds_m = ds * self.odom_scale + cfg.odom_noise * math.sqrt(abs(ds)) * float(n[0])
        if cfg.odom_slip_sd > 0:  # drawn only when on: without slip the stream is as it always was
            if self._slip_left_m <= 0:
                self._slip = min(abs(cfg.odom_slip_sd * float(self._rng.standard_normal())), 0.9)
                self._slip_left_m = cfg.odom_slip_length_m
            self._slip_left_m -= abs(ds)
            ds_m /= 1.0 - self._slip  # the wheels turned for distance the robot did not make
        dyaw_m = (dyaw * self.odom_yaw_scale + self.odom_yaw_bias * dt
                  + cfg.odom_noise * math.sqrt(abs(dyaw)) * float(n[1]))
        self._odom = _integrate(*self._odom, ds_m, dyaw_m)
        self._odom_twist = (ds_m / dt, dyaw_m / dt)

    def odometry(self, stamp_s: float) -> Odometry:
        """The odometry message now."""
        return Odometry(stamp_s, pose2d(*self._odom), *self._odom_twist,
                        frame_id=f"{self.name}/odom", child_frame_id=f"{self.name}/base_footprint")

    def T_map_odom(self) -> np.ndarray:
        """Ground truth: the odom frame (the start pose) in map."""
        return pose2d(*self.start)


class ReportedUgv:
    """A UGV of the scenario that the simulator does not drive (`app robots --external-ugv`: a real
    robot, another node): it is in the World only where its own odometry puts it (its odom frame
    is its scenario start pose, REP-105), and only once it has reported, so that the UAV's cameras,
    the other robots' LiDARs and their contacts meet it there and nowhere else.

    Or, where it offers one, from a truth topic (a Gazebo ground-truth plugin, a motion-capture
    bridge): its pose in `map`, which does not drift as odometry does.

    What the evaluation learns of it is judged from that reported pose: the path length is the
    distance its odometry moved, a collision is its footprint overlapping a wall, an obstacle
    taller than the wheel clearance or another UGV (once per contact episode, as Ugv counts them),
    a hole fall a wheel over a hole (once per entry). Odometry drifts, and a real robot stops at a
    wall its odometry may place it inside: these contacts say where its own pose went, not what
    it touched."""

    def __init__(self, world: World, name: str):
        self.world = world
        self.name = name
        u = world.scenario.ugv(name)
        self.start = (float(u.pose[0]), float(u.pose[1]), math.radians(u.pose[2]))
        self._pose: tuple[float, float, float] | None = None  # None: not heard yet, not in the World
        self.source = "not heard"  # what its pose was last reported by (the report's `scored_from`)
        self.path_length_m = 0.0
        self.collisions = 0
        self.events: list[ContactEvent] = []
        self._free_m = math.inf  # distance moved since the last contact
        self._over_hole = False
        world.remove_ugv(name)

    @property
    def heard(self) -> bool:
        return self._pose is not None

    @property
    def pose(self) -> tuple[float, float, float]:
        """Where its odometry puts it (x [m], y [m], yaw [rad]) in map; its start until heard."""
        return self.start if self._pose is None else self._pose

    def report(self, t_s: float, pose: tuple[float, float, float], *, source: str = "reported odometry",
               in_map: bool = False) -> list[ContactEvent]:
        """Its pose (x [m], y [m], yaw [rad]) heard at `t_s`: its odometry's, in its odom frame, or
        with `in_map` a truth topic's, said by `source`; returns the contacts this pose begins."""
        x, y, yaw = pose
        sx, sy, syaw = (0.0, 0.0, 0.0) if in_map else self.start
        c, s = math.cos(syaw), math.sin(syaw)
        new = (sx + c * x - s * y, sy + s * x + c * y, float(wrap_angle(syaw + yaw)))
        self.source = source
        if self._pose is not None:
            ds = math.hypot(new[0] - self._pose[0], new[1] - self._pose[1])
            self.path_length_m += ds
            self._free_m += ds
        self._pose = new
        what, holes = placed_at(self.world, self.name, new)
        events = []
        if what is not None:
            if self._free_m > CONTACT_RESET_M:
                events.append(ContactEvent(t_s, self.name, "collision", what, new))
                self.collisions += 1
                log.info("%s (its reported pose) overlaps %s at t=%.2f s", self.name, what, t_s)
            self._free_m = 0.0
        if holes and not self._over_hole:
            events.append(ContactEvent(t_s, self.name, "hole_fall", f"hole {holes[0]}", new))
            log.info("%s (its reported pose) over hole %d at t=%.2f s", self.name, holes[0], t_s)
        self._over_hole = bool(holes)
        self.events += events
        return events
