"""The boundary between the mission and the world: what real hardware also offers, and nothing else.

One interface per device kind, after ros2_control's hardware interfaces: the mission and the
fleet never know whether the other side is the embedded simulator, ROS 2 robots or PX4 SITL.

- the clock: the mission's time [s] (simulated time in the simulator, the robots' clock on ROS);
- the UAV: a MAVLink transport to the vehicle, on which the mission runs its ground link
  (app.mavlink.link.UavLink: telemetry, commands, the pose history on the vehicle's clock);
- the UAV's cameras (`CameraSource`): colour and depth frames with their capture stamps,
  intrinsics and calibrated mount, as a RealSense or realsense-ros delivers them;
- each UGV (`Ugv`): laser scans, wheel odometry, a velocity command, a stop, and the events its
  own sensors report (bumper, cliff, wheel stall), as a TurtleBot3 on ROS gives them.

No true pose, true obstacle, contact flag or "is a marker in view" crosses this boundary.
A simulator's truth reaches the console's display (`BackendProvider.display`) and the evaluation
(`BackendProvider.truth`) as objects of their own, beside the backend: the mission, which holds
only the backend, cannot reach it.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Annotated, Literal, Protocol

import numpy as np
from pydantic import Field

from app.site import Site
from pipeline.frames import PoseBuffer

# --- messages ---------------------------------------------------------------------------------


class Endpoint(Protocol):
    """What the mission's ground link needs of a vehicle transport (app.mavlink.transport.Endpoint is
    one): declared here so that the boundary does not depend on the MAVLink package."""

    def poll(self, now_s: float | None = None) -> list: ...

    def close(self) -> None: ...


@dataclass
class LaserScan:
    """One scan, like sensor_msgs/LaserScan."""

    stamp_s: float  # capture time [s]
    ranges: np.ndarray  # (beams,) float32 [m]; REP-117: +inf nothing within range, NaN no measurement
    angle_min: float  # [rad] of ranges[0] in base_scan
    angle_increment: float  # [rad]
    range_min: float  # [m]
    range_max: float  # [m]
    T_base_scan: np.ndarray  # (4, 4) scanner in base_link
    frame_id: str = "base_scan"

    @property
    def angles(self) -> np.ndarray:
        """(beams,) beam angles [rad] in base_scan."""
        return self.angle_min + self.angle_increment * np.arange(len(self.ranges))

    def points(self) -> np.ndarray:
        """(M, 2) returns in base_scan [m] (the beams with a finite range)."""
        ok = np.isfinite(self.ranges)
        a = self.angles[ok]
        return np.stack([np.cos(a), np.sin(a)], 1) * self.ranges[ok, None]


@dataclass
class Odometry:
    """Wheel odometry, like nav_msgs/Odometry: pose of base_footprint (TurtleBot3's odometry frame: the
    robot's centre on the floor, where this project's base_link also is) in odom, and the measured twist."""

    stamp_s: float
    T_odom_base: np.ndarray  # (4, 4)
    v: float  # [m/s] measured forward speed
    w: float  # [rad/s] measured turn rate
    frame_id: str = "odom"
    child_frame_id: str = "base_footprint"

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x [m], y [m], yaw [rad]) in odom."""
        T = self.T_odom_base
        return float(T[0, 3]), float(T[1, 3]), float(math.atan2(T[1, 0], T[0, 0]))


RobotEventKind = Literal["bumper", "cliff", "wheel_stall", "lost"]


@dataclass(frozen=True)
class RobotEvent:
    """What a robot's own sensors report (a bumper press, a cliff: wheels over a drop, a stall), or
    `lost`: the backend hears nothing from it any more."""

    stamp_s: float
    kind: RobotEventKind
    detail: str = ""


@dataclass
class UgvReadings:
    """What one UGV delivered since the last poll, oldest first."""

    scans: list[LaserScan] = field(default_factory=list)
    odometry: list[Odometry] = field(default_factory=list)
    events: list[RobotEvent] = field(default_factory=list)


@dataclass(frozen=True)
class ColorImage:
    """A colour frame as the camera driver delivers it (sensor_msgs/Image + CameraInfo)."""

    stamp_s: float  # capture time [s] on the mission clock
    image: np.ndarray  # (H, W) uint8 grey or (H, W, 3) uint8 BGR
    K: np.ndarray  # (3, 3) intrinsics
    dist_coeffs: np.ndarray  # (5,) plumb bob
    T_uav_camera: np.ndarray  # (4, 4) calibrated optical frame in uav/base_link
    seq: int = 0  # the driver's frame counter
    frame_id: str = "uav/camera_color_optical"


@dataclass(frozen=True)
class DepthImage:
    """A depth frame as the camera driver delivers it (16UC1 millimetres become float metres)."""

    stamp_s: float  # capture time [s] on the mission clock
    depth: np.ndarray  # (H, W) float32 Z along the optical axis [m]; 0 = invalid
    K: np.ndarray  # (3, 3)
    T_uav_camera: np.ndarray  # (4, 4)
    seq: int = 0
    frame_id: str = "uav/camera_depth_optical"


@dataclass(frozen=True)
class FrameCounts:
    """How one image stream fared on its way to the console (the status's and the report's `frames`).
    The Field descriptions document GET /api/status (app/mission/events.py uses this dataclass)."""

    kind: Annotated[Literal["color", "depth"], Field(description="the camera")]
    topic: Annotated[str, Field(description="where the frames come from: the ROS topic, or sim:color / sim:depth "
                                            "for the simulator in process")]
    received: Annotated[int, Field(description="frames that arrived")]
    lost: Annotated[int, Field(description="frames the driver sent that never arrived (their camera_info came, the "
                                           "image did not); 0 in process, where nothing is on the way")]
    late: Annotated[int, Field(description="frames that arrived after a newer one (out of order or twice): dropped")]


@dataclass(frozen=True)
class BackendEvent:
    """Something about the connection to the world the operator must see: a topic that never
    appears, a wrong message type, a camera_info that disagrees with config, frames out of order."""

    level: Literal["info", "warning", "error"]
    source: str  # the topic or device
    message: str


@dataclass(frozen=True)
class Ghosts:
    """What a simulator can show beside the mission's estimates (3D view, recording): never an
    input to the mission. Poses (x [m], y [m], yaw [rad]) in map."""

    T_map_uav: np.ndarray
    ugv_poses: dict[str, tuple[float, float, float]]


@dataclass(frozen=True)
class GhostScene:
    """A simulator's arena for the 3D view: walls, obstacles and holes as they truly are, and the
    robot body to draw ghosts with."""

    walls: tuple[tuple[tuple[float, float], tuple[float, float]], ...]  # segments [m] in map
    wall_height: float  # [m]
    wall_thickness: float  # [m]
    obstacles: tuple[tuple[str, tuple[float, float], tuple[float, float, float], float], ...]  # kind, centre, size, yaw [deg]
    ugv_vertices: np.ndarray  # (V, 3) in base_link
    ugv_triangles: np.ndarray  # (T, 3)


# --- interfaces -------------------------------------------------------------------------------


class Clock(ABC):
    @abstractmethod
    def now(self) -> float:
        """The mission's time [s]."""


class RealtimeClock(Clock):
    """A clock that runs on its own (the wall's, ROS's /clock): a backend on it waits for it to
    pass each tick; any other clock is moved on by its backend's step (a simulator's)."""

    @abstractmethod
    def wait_past(self, t_s: float, timeout_s: float) -> None:
        """Until now() passes `t_s`, or `timeout_s` of wall time (a stopped clock stops nobody)."""


class CameraSource(ABC):
    """The UAV's colour and depth cameras. Frames are delivered in capture order, at the rate the
    source is configured for, whatever they show."""

    @abstractmethod
    def start(self) -> None:
        """Begin streaming (frames captured from now on are delivered)."""

    @abstractmethod
    def stop(self) -> None:
        """Stop streaming; frames still in flight are dropped."""

    @abstractmethod
    def idle(self, every_s: float | None) -> None:
        """While nothing processes the frames (no survey): deliver at most one colour and one depth
        frame every `every_s` [s] of the mission's clock, what the preflight needs to see the camera
        alive, so that an idle console renders (a simulator) or converts (a driver's stream) almost
        nothing; None: every frame at the configured rate again. Whatever falls between is dropped
        before any work is spent on it."""

    @abstractmethod
    def poll(self) -> tuple[list[ColorImage], list[DepthImage]]:
        """The frames that arrived since the last poll."""

    @abstractmethod
    def frame_counts(self) -> tuple[FrameCounts, ...]:
        """Per image stream, the frames received, lost on the way and late, since the source was made."""

    def host_clock(self, now_s: float) -> float:
        """The clock frame stamps are on (the camera host's), read at our time `now_s` [s]; the
        ground link runs TIMESYNC with it. The same clock as ours unless the source says otherwise."""
        return now_s

    def onboard_poses(self) -> PoseBuffer | None:
        """The companion computer's log of the vehicle's pose estimate (map frame, camera clock),
        recorded next to the frames; None when the UAV keeps none. It places frames captured
        while the ground link was down."""
        return None


class UgvRefused(RuntimeError):
    """A robot that cannot be commanded (`Ugv.start` raises it, saying which robot and why): the
    exploration does not start."""


class Ugv(ABC):
    """One ground robot."""

    name: str

    @abstractmethod
    def start(self) -> None:
        """Subscribe to its scan and odometry (delivered from now on); raises UgvRefused when the
        robot cannot be commanded."""

    def check_commands(self, *, wait: bool = False) -> None:
        """Raise UgvRefused when the robot could not be commanded now (`wait`: first give it the
        backend's own time-out to become commandable, a driver still starting): asked before
        take-off, so that a robot nobody could drive refuses the launch, not the exploration.
        A robot of the process itself is always commandable."""

    @abstractmethod
    def poll(self) -> UgvReadings:
        """Scans, odometry and sensor events since the last poll."""

    @abstractmethod
    def cmd_vel(self, v: float, w: float) -> None:
        """Forward speed [m/s] and turn rate [rad/s] (geometry_msgs/Twist on cmd_vel)."""

    def stop(self) -> None:
        """Stop now: zero velocity at once and any goal the robot drives to on its own (a nav2
        action) cancelled; it stays at rest until the next motion command. Safe to repeat every
        tick (the emergency stop holds this way)."""
        self.cmd_vel(0.0, 0.0)


class Backend(ABC):
    """One world the mission runs in: its site, clock, UAV transport, cameras and UGVs."""

    site: Site
    clock: Clock
    cameras: CameraSource
    ugvs: dict[str, Ugv]
    tick_s: float  # the mission's fixed step [s]
    seed: int  # what the mission seeds its own randomness with (RANSAC)
    # True: the world runs on its own clock and step() waits for it (real robots, another
    # process); False: step() advances the world, so a runner paces it (the embedded simulator)
    realtime: bool = False

    @abstractmethod
    def mavlink(self) -> Endpoint:
        """The MAVLink transport to the vehicle (one per backend)."""

    @abstractmethod
    def step(self) -> None:
        """Let the world move on by one tick: a simulator advances its clock by `tick_s` (and as
        fast as the machine allows); real robots are not waited for here."""

    def poll_events(self) -> list[BackendEvent]:
        """What happened to the connection since the last poll."""
        return []

    def close(self) -> None:
        """Release sockets and subscriptions."""


class BackendProvider(ABC):
    """Opens backends by name: the simulator's scenarios, or the sites of real robots
    (app/backends/compose.py: a backend of the parts config names)."""

    @abstractmethod
    def names(self) -> list[str]:
        """What the operator may open (GET /api/scenarios)."""

    @abstractmethod
    def open(self, name: str | None, config, *, seed: int | None = None) -> Backend:
        """A backend on `name` (None: the provider's default); ParamError names a bad name."""

    def truth(self, backend: Backend):
        """The ground truth of a backend it opened, for the evaluation alone (None: unknown)."""
        return None

    def display(self, backend: Backend) -> "TruthDisplay | None":
        """What the console may draw of a backend's truth (a simulator's), never handed to the
        mission (None: nothing known)."""
        return None


class TruthDisplay(ABC):
    """A simulator's truth for the console's display (3D view, status, recording) alone."""

    @abstractmethod
    def ghosts(self) -> Ghosts:
        """The vehicles' true poses now."""

    @abstractmethod
    def ghost_scene(self) -> GhostScene:
        """The true arena."""
