"""The ROS 2 parts of a backend (app/backends/compose.py puts them together): UGVs, the UAV's
cameras and the clock on ROS 2, all on one node (`RosGraph`).

- each UGV (namespace = its name): `/<name>/scan` (sensor_msgs/LaserScan), `/<name>/odom`
  (nav_msgs/Odometry), commands on `/<name>/cmd_vel` in the type the robot subscribes with, read
  from the graph when the UGV starts (geometry_msgs/Twist, or TwistStamped stamped with the
  mission clock, as nav2 Jazzy and its TurtleBot3 use): a robot that nothing of it subscribes to
  its cmd_vel within `ros2.topic_timeout_s`, or with another type, is refused (CommandTopicError)
  rather than sent commands it would never understand, at the launch already (`check_commands`:
  the preflight's `commands` check, a headless launch);
- the cameras (realsense-ros names): colour Image (or its image_transport CompressedImage,
  `ros2.color_transport`) + CameraInfo, depth Image (16UC1 mm) + CameraInfo;
- the clock: `/clock` (rosgraph_msgs/Clock) with `ros2.use_sim_time` (without it, ROS time is the
  system time: the composer takes the wall clock); on it the console publishes the mission time it
  has come to on PACE_TOPIC, which `app robots --pace` follows, and says when it lags the robots.

A UGV is driven by cmd_vel alone: the mission plans and follows its own paths, and sends no nav2
action (NavigateToPose), so no goal runs on the robot that a stop would have to cancel. A stop
publishes zero velocity at once and again every STOP_REPEAT_S until the robot's odometry reports
it at rest (REST_READINGS readings in a row): a zero lost on the way, or missed by a driver that
only acts on a fresh command, is sent again; the next motion command ends the repetition.

What can go wrong is reported as BackendEvents, each once: a topic that never appears (with its
expected type), a topic of another type, a camera_info that disagrees with config, frames out of
order or twice (dropped), frames lost on the way (a camera_info whose image never came: the driver
publishes one per frame, so `RosCameras` counts per image topic what the transport dropped,
said at LOST_SAID frames; `frame_counts` has them with the frames received and late), a UGV whose odometry stops (a `lost` RobotEvent: the fleet stops it and
no longer commands it).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any

import numpy as np
from geometry_msgs.msg import Twist, TwistStamped
from rclpy.publisher import Publisher
from nav_msgs.msg import Odometry as OdometryMsg
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, LaserScan as LaserScanMsg

from collections.abc import Callable

from app.interfaces import (BackendEvent, CameraSource, ColorImage, DepthImage, FrameCounts, RealtimeClock, RobotEvent,
                            Ugv, UgvReadings, UgvRefused)
from app.config import Config
from app.ros2 import convert
from app.ros2.node import CLOCK_QOS, COMMAND_QOS, SENSOR_QOS, RCLError, RosNode
from app.site import camera_mounts
from pipeline.frames import transform

log = logging.getLogger(__name__)

MAX_QUEUED = 64  # messages kept per topic between two polls (a slow mission drops the oldest)
WATCH_PERIOD_S = 1.0  # [s of wall time] how often silent topics and lost robots are looked for
INFO_TOLERANCE = 0.01  # relative: a camera_info focal length this far from config is reported
NO_INFO_FRAMES = 10  # frames dropped for want of a camera_info before it is reported
LOST_SAID = (1, 10, 100, 1000, 10000)  # frames lost on an image topic: said as the count reaches each
STOP_REPEAT_S = 0.1  # [s of wall time] a stop not yet seen in the odometry is published again this often
REST_MPS, REST_RAD_S = 0.005, 0.01  # odometry twist at or below both: the robot is at rest
REST_READINGS = 3  # consecutive at-rest odometry readings after a stop acknowledge it (not one stale message)
PACE_TOPIC = "/console/clock"  # rosgraph_msgs/Clock: the mission time the console has come to
PACE_PERIOD_S = 0.05  # [s of mission time] how often it is published
LAG_SAID = (1.0, 2.0, 5.0, 10.0, 30.0)  # [s of mission time] a console this far behind /clock says so, once each


class _Events:
    """BackendEvents, each message said once."""

    def __init__(self):
        self._lock = threading.Lock()
        self._said: set[str] = set()
        self._queue: list[BackendEvent] = []

    def say(self, level: str, source: str, message: str, *, key: str | None = None) -> None:
        """Queue `message` unless one with the same `key` (default: the message) was said."""
        key = message if key is None else key
        with self._lock:
            if key not in self._said:
                self._said.add(key)
                self._queue.append(BackendEvent(level, source, message))

    def take(self) -> list[BackendEvent]:
        with self._lock:
            out, self._queue = self._queue, []
            return out


class _Watched:
    """Topics subscribed to, with when each was subscribed to, its first publisher discovered and
    it was last heard (wall time)."""

    def __init__(self):
        self.types: dict[str, str] = {}
        self.since: dict[str, float] = {}
        self.discovered: dict[str, float] = {}
        self.heard: dict[str, float] = {}

    def expect(self, topic: str, msg_type: type) -> str:
        """`topic` is subscribed to now: its silence counts from now (or from its first publisher)."""
        self.types[topic] = f"{msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}"
        self.since[topic] = time.monotonic()
        return topic

    def hear(self, topic: str) -> None:
        self.heard[topic] = time.monotonic()


class RosClock(RealtimeClock):
    """/clock (use_sim_time). A /clock that falls silent for `stall_s` of wall time (the robot side
    died) is continued on the wall clock, so that the ground link's and the robots' time-outs still
    fire; it never runs backwards."""

    def __init__(self, ros: RosNode, watched: _Watched, events: _Events, *, stall_s: float):
        self._stall_s = stall_s
        self._t = 0.0
        self._heard_wall: float | None = None
        self._cond = threading.Condition()
        self._events = events
        ros.node.create_subscription(ClockMsg, watched.expect("/clock", ClockMsg), self._on_clock, CLOCK_QOS)
        self._watched = watched

    def _on_clock(self, msg: ClockMsg) -> None:
        self._watched.hear("/clock")
        with self._cond:
            self._t = max(self.now(), convert.stamp_s(msg.clock))
            self._heard_wall = time.monotonic()
            self._cond.notify_all()

    def now(self) -> float:
        if self._heard_wall is None:
            return self._t
        silent = time.monotonic() - self._heard_wall
        if silent <= self._stall_s:
            return self._t
        self._events.say("error", "/clock", f"/clock silent for {self._stall_s:g} s: the robot side stopped? "
                                            "The mission clock runs on with the wall clock", key="clock_stall")
        return self._t + (silent - self._stall_s)

    @property
    def heard(self) -> bool:
        """A /clock came: the time is the robots', not the 0 before it."""
        return self._heard_wall is not None

    def wait_past(self, t_s: float, timeout_s: float) -> None:
        """Until the clock passes `t_s`, or `timeout_s` of wall time (a stopped clock stops nobody)."""
        with self._cond:
            self._cond.wait_for(lambda: self._t >= t_s, timeout=timeout_s)


class RosCameras(CameraSource):
    """realsense-ros's topics. The colour frames come as sensor_msgs/Image on `ros2.color_topic`, or
    as sensor_msgs/CompressedImage (JPEG) on `<color_topic>/compressed` as image_transport offers them:
    `ros2.color_transport` chooses, and with `auto` the first watch that finds a publisher of the
    compressed topic in the graph moves the subscription there, for good (a raw 1280x720 mono8
    frame is 0.92 MB, the simulated camera's as JPEG 95 0.26 MB). Per image topic, the frames received, lost on the way
    and late are counted (`frame_counts`)."""

    def __init__(self, ros: RosNode, config: Config, events: _Events, watched: _Watched):
        r, cam = config.ros2, config.camera
        self._ros = ros
        self._events = events
        self._watched = watched
        self._lock = threading.Lock()
        self._streaming = False
        self._color: deque[ColorImage] = deque(maxlen=MAX_QUEUED)
        self._depth: deque[DepthImage] = deque(maxlen=MAX_QUEUED)
        self._info: dict[str, CameraInfo] = {}
        self._last: dict[str, float] = {}
        self._idle_every_s: float | None = None
        self._seq = {"color": 0, "depth": 0}
        self.dropped = {"order": 0, "no_info": 0, "unreadable": 0}
        # stamps of camera_infos whose image has not come yet, per kind; an older one than the newest
        # image's is a frame lost (counted per image topic)
        self._awaited: dict[str, deque[float]] = {"color": deque(maxlen=MAX_QUEUED), "depth": deque(maxlen=MAX_QUEUED)}
        self._newest_image = {"color": -np.inf, "depth": -np.inf}
        self._counts: dict[str, dict[str, int]] = {}  # per image topic subscribed to: received, lost, late
        T_color, T_depth = camera_mounts(cam)
        color = ("color", r.color_info_topic, T_color, cam.color_width, cam.color_height, cam.color_hfov_deg)
        self._compressed_topic = f"{r.color_topic}/compressed"
        self._kinds = {r.color_topic: color, self._compressed_topic: color,
                       r.depth_topic: ("depth", r.depth_info_topic, T_depth, cam.depth_width, cam.depth_height,
                                       cam.depth_hfov_deg)}
        self._raw_color_topic = r.color_topic
        self._transport = r.color_transport
        self._raw_color: Any = None  # the raw colour subscription while it is the one
        for topic in (r.depth_topic, r.color_topic if r.color_transport != "compressed" else self._compressed_topic):
            self._subscribe(topic)
        for kind, info_topic in (("color", r.color_info_topic), ("depth", r.depth_info_topic)):
            ros.node.create_subscription(CameraInfo, watched.expect(info_topic, CameraInfo),
                                         lambda m, t=info_topic, k=kind: self._on_info(t, k, m), SENSOR_QOS)

    def _subscribe(self, topic: str) -> None:
        msg_type = CompressedImage if topic == self._compressed_topic else Image
        self._counts[topic] = {"received": 0, "lost": 0, "late": 0}
        sub = self._ros.node.create_subscription(msg_type, self._watched.expect(topic, msg_type),
                                                 lambda m, t=topic: self._on_image(t, m), SENSOR_QOS)
        if topic == self._raw_color_topic:
            self._raw_color = sub

    def choose_transport(self) -> None:
        """`auto`: once the graph has a publisher of the compressed colour topic, take the frames
        there (the raw subscription ends, so that the driver need not send both)."""
        if self._transport != "auto" or self._raw_color is None:
            return
        found = self._ros.node.get_publishers_info_by_topic(self._compressed_topic)
        if not any(p.topic_type == "sensor_msgs/msg/CompressedImage" for p in found):
            return
        self._ros.node.destroy_subscription(self._raw_color)
        self._raw_color = None
        self._watched.types.pop(self._raw_color_topic, None)
        self._subscribe(self._compressed_topic)
        self._events.say("info", self._compressed_topic, f"colour frames taken compressed from "
                                                         f"{self._compressed_topic} (ros2.color_transport = auto)")

    def frame_counts(self) -> tuple[FrameCounts, ...]:
        with self._lock:
            return tuple(FrameCounts(self._kinds[t][0], t, c["received"], c["lost"], c["late"])
                         for t, c in self._counts.items())

    def _on_info(self, topic: str, kind: str, msg: CameraInfo) -> None:
        self._watched.hear(topic)
        self._info[topic] = msg
        t, awaited = convert.stamp_s(msg.header.stamp), self._awaited[kind]
        if t > self._newest_image[kind] and (not awaited or t > awaited[-1]):  # not an image's that came first
            awaited.append(t)

    def _count_lost(self, topic: str, kind: str, t: float) -> None:
        """The frames whose camera_info came, stamped before this image, and whose image did not."""
        awaited, lost = self._awaited[kind], 0
        while awaited and awaited[0] < t:
            awaited.popleft()
            lost += 1
        if awaited and awaited[0] == t:
            awaited.popleft()
        self._newest_image[kind] = max(self._newest_image[kind], t)
        if lost:
            counts = self._counts[topic]
            with self._lock:
                before = counts["lost"]
                counts["lost"] += lost
            said = [n for n in LOST_SAID if before < n <= counts["lost"]]
            if said:
                self._events.say("warning", topic, f"{counts['lost']} {kind} frames lost on the way (their "
                                                   "camera_info came, the image did not): a DDS transport that "
                                                   "cannot carry a frame? (app/ros2/fastdds.xml, README)",
                                 key=f"lost/{kind}/{said[-1]}")

    def _on_image(self, topic: str, msg: Image | CompressedImage) -> None:
        self._watched.hear(topic)
        kind, info_topic, T_uav_camera, width, height, hfov = self._kinds[topic]
        t = convert.stamp_s(msg.header.stamp)
        with self._lock:
            self._counts[topic]["received"] += 1
        self._count_lost(topic, kind, t)
        if not self._streaming:
            return
        info = self._info.get(info_topic)
        if info is None:  # the first frames may beat their camera_info: say so only when it persists
            self.dropped["no_info"] += 1
            if self.dropped["no_info"] >= NO_INFO_FRAMES:
                self._events.say("warning", info_topic, f"{kind} frames dropped: no {info_topic} "
                                                        "(sensor_msgs/msg/CameraInfo) yet", key=f"no_info/{kind}")
            return
        if t <= self._last.get(kind, -np.inf):
            self.dropped["order"] += 1
            with self._lock:
                self._counts[topic]["late"] += 1
            self._events.say("warning", topic, f"{kind} frame stamped {t:.3f} s arrived after one stamped "
                                               f"{self._last[kind]:.3f} s (out of order or twice): dropped, "
                                               "and so will be any such frame", key=f"order/{kind}")
            return
        every_s = self._idle_every_s
        if every_s is not None and t < self._last.get(kind, -np.inf) + every_s:
            return  # idle: the preflight needs one now and then, not the driver's rate (not converted)
        try:
            a = convert.compressed_image_array(msg) if isinstance(msg, CompressedImage) else convert.image_array(msg)
        except convert.ImageError as exc:
            self.dropped["unreadable"] += 1
            self._events.say("error", topic, f"{kind} frame unreadable: {exc}")
            return
        K, dist = convert.camera_info_K(info)
        self._check_info(kind, info_topic, info, K, width, height, hfov)
        self._last[kind] = t
        self._seq[kind] += 1
        with self._lock:
            if kind == "color":
                self._color.append(ColorImage(t, a, K, dist, T_uav_camera, self._seq[kind]))
            else:
                self._depth.append(DepthImage(t, a, K, T_uav_camera, self._seq[kind]))

    def _check_info(self, kind: str, topic: str, info: CameraInfo, K: np.ndarray, width: int, height: int,
                    hfov_deg: float) -> None:
        fx = width / (2.0 * np.tan(np.radians(hfov_deg) / 2.0))
        if (info.width, info.height) != (width, height) or abs(K[0, 0] - fx) > INFO_TOLERANCE * fx:
            self._events.say("warning", topic, f"{topic}: {info.width}x{info.height}, fx {K[0, 0]:.1f} px; config "
                                               f"says {width}x{height}, fx {fx:.1f} px (camera.{kind}_*): using the driver's",
                             key=f"info/{kind}")

    def start(self) -> None:
        self._streaming = True

    def idle(self, every_s: float | None) -> None:
        self._idle_every_s = every_s

    def stop(self) -> None:
        self._streaming = False
        with self._lock:
            self._color.clear()
            self._depth.clear()

    def poll(self) -> tuple[list[ColorImage], list[DepthImage]]:
        with self._lock:
            color, depth = list(self._color), list(self._depth)
            self._color.clear()
            self._depth.clear()
        return color, depth


COMMAND_TYPES = {"geometry_msgs/msg/Twist": Twist, "geometry_msgs/msg/TwistStamped": TwistStamped}
GRAPH_POLL_S = 0.05  # [s of wall time] how often the graph is read while waiting for a robot's subscription


class CommandTopicError(UgvRefused):
    """A robot whose cmd_vel has no subscriber, or one of a type this console cannot send."""


class RosUgv(Ugv):
    def __init__(self, ros: RosNode, name: str, config: Config, watched: _Watched, now: Callable[[], float]):
        r = config.ros2
        self.name = name
        self._ros = ros
        self._now = now
        self._subscriber_wait_s = r.topic_timeout_s
        self._T_base_scan = transform(np.eye(3), r.base_scan_xyz_m)
        self._odom_timeout_s = r.odom_timeout_s
        self._watched = watched
        self._lock = threading.Lock()
        self._readings = UgvReadings()
        self.started = False
        self._scan_topic = f"/{name}/{r.scan_topic}"
        self._odom_topic = f"/{name}/{r.odom_topic}"
        self._cmd_topic = f"/{name}/{r.cmd_vel_topic}"
        self._lost = False
        self._cmd: Publisher | None = None  # of the robot's own type, from start()
        self._stamped = False
        # the mission's thread, the stop path (any thread) and the repeat timer (the node's executor)
        # all publish: one lock orders them, so a repeated zero never lands after a newer motion command
        self._cmd_lock = threading.Lock()
        self._stopping = False  # a stop not yet acknowledged by the odometry
        self._rest_readings = 0
        self.stops_repeated = 0  # zero commands sent again by the timer
        ros.node.create_timer(STOP_REPEAT_S, self._repeat_stop)

    def start(self) -> None:
        """Read the type the robot's cmd_vel is subscribed with and publish that (raises
        CommandTopicError when nothing subscribes within `ros2.topic_timeout_s` of wall time, or
        the type is neither Twist nor TwistStamped); then the scan and odometry are subscribed to."""
        if self.started:
            return
        msg_type = self._command_type(wait=True)
        self._stamped = msg_type is TwistStamped
        node = self._ros.node
        with self._cmd_lock:
            self._cmd = node.create_publisher(msg_type, self._cmd_topic, COMMAND_QOS)
        self.started = True
        # watched from their subscription on, not from the console's start (the survey's length before)
        node.create_subscription(LaserScanMsg, self._watched.expect(self._scan_topic, LaserScanMsg), self._on_scan,
                                 SENSOR_QOS)
        node.create_subscription(OdometryMsg, self._watched.expect(self._odom_topic, OdometryMsg), self._on_odom,
                                 SENSOR_QOS)

    def check_commands(self, *, wait: bool = False) -> None:
        """CommandTopicError unless the robot's cmd_vel is subscribed to, in one type this console
        sends (`wait`: up to `ros2.topic_timeout_s` of wall time for the subscription to appear)."""
        self._command_type(wait=wait)

    def _command_type(self, *, wait: bool) -> type:
        deadline = time.monotonic() + (self._subscriber_wait_s if wait else 0.0)
        while not (found := self._ros.node.get_subscriptions_info_by_topic(self._cmd_topic)):
            if time.monotonic() >= deadline:
                waited = f" after {self._subscriber_wait_s:g} s (ros2.topic_timeout_s)" if wait else ""
                raise CommandTopicError(f"{self.name}: nothing subscribes to {self._cmd_topic}{waited}: is the "
                                        f"robot's driver running, on this ROS_DOMAIN_ID?")
            time.sleep(GRAPH_POLL_S)
        types = sorted({info.topic_type for info in found})
        if len(types) != 1 or types[0] not in COMMAND_TYPES:
            raise CommandTopicError(f"{self.name}: {self._cmd_topic} is subscribed to as {', '.join(types)}; "
                                    f"this console sends one of {', '.join(COMMAND_TYPES)} to each robot")
        log.info("%s: %s subscribed to as %s", self.name, self._cmd_topic, types[0])
        return COMMAND_TYPES[types[0]]

    def _on_scan(self, msg: LaserScanMsg) -> None:
        self._watched.hear(self._scan_topic)
        scan = convert.scan_from_msg(msg, self._T_base_scan)
        with self._lock:
            self._readings.scans.append(scan)
            del self._readings.scans[:-MAX_QUEUED]

    def _on_odom(self, msg: OdometryMsg) -> None:
        self._watched.hear(self._odom_topic)
        odom = convert.odom_from_msg(msg)
        with self._lock:
            self._readings.odometry.append(odom)
            del self._readings.odometry[:-MAX_QUEUED]
        with self._cmd_lock:
            if self._stopping:
                at_rest = abs(odom.v) <= REST_MPS and abs(odom.w) <= REST_RAD_S
                self._rest_readings = self._rest_readings + 1 if at_rest else 0
                if self._rest_readings >= REST_READINGS:
                    self._stopping = False

    @property
    def stop_pending(self) -> bool:
        """A stop was sent and the odometry has not yet shown the robot at rest (zero is repeated)."""
        return self._stopping

    def watch(self, now_s: float) -> None:
        """A robot whose odometry stopped for `ros2.odom_timeout_s` of wall time is lost (said once)."""
        heard = self._watched.heard.get(self._odom_topic)
        if self.started and not self._lost and heard is not None \
                and time.monotonic() - heard > self._odom_timeout_s:
            self._lost = True
            with self._lock:
                self._readings.events.append(RobotEvent(now_s, "lost", f"no {self._odom_topic} for "
                                                                       f"{self._odom_timeout_s:g} s"))

    def poll(self) -> UgvReadings:
        with self._lock:
            r, self._readings = self._readings, UgvReadings()
        return r

    def cmd_vel(self, v: float, w: float) -> None:
        if not self.started:
            raise CommandTopicError(f"{self.name}: commanded before start(), which reads its {self._cmd_topic} type")
        with self._cmd_lock:
            if v != 0.0 or w != 0.0:  # a motion command ends a stop; a zero one keeps repeating it
                self._stopping = False
            self._publish(v, w)

    def stop(self) -> None:
        """Zero velocity now, and again every STOP_REPEAT_S until the odometry shows the robot at
        rest (no nav2 goal to cancel: this backend sends none)."""
        with self._cmd_lock:
            if not self._stopping:  # the emergency stop repeats this every tick: keep counting the rest
                self._stopping, self._rest_readings = True, 0
            self._publish(0.0, 0.0)

    def _repeat_stop(self) -> None:
        with self._cmd_lock:
            if self._stopping:
                self.stops_repeated += 1
                self._publish(0.0, 0.0)

    def _publish(self, v: float, w: float) -> None:
        if self._cmd is None:  # not started: this console has commanded nothing, a stop has nothing to end
            return
        try:
            # the robot's own base_link, namespaced as its odometry's child frame is (REP-105)
            self._cmd.publish(convert.twist(v, w, stamped=self._stamped, t_s=self._now(),
                                            frame_id=f"{self.name}/base_link"))
        except RCLError as exc:  # DDS refused the write (a reliable backlog): the next command is sent anew
            log.warning("%s: %s not sent: %s", self.name, self._cmd_topic, exc)


class RosGraph:
    """The console's ROS 2 node and what the ROS parts on it share: the events (each said once) and
    the topics watched. `step()` looks for silent topics, topics of another type and lost robots,
    once a WATCH_PERIOD_S of wall time; `now` is the mission's clock (a lost robot's stamp)."""

    def __init__(self, config: Config, now: Callable[[], float], *, node: RosNode | None = None):
        self.ros = node or RosNode("uav_console", domain=config.ros2.domain_id)
        self._owns_node = node is None
        self._config = config
        self._now = now
        self._topic_timeout_s = config.ros2.topic_timeout_s
        self.events = _Events()
        self.watched = _Watched()
        self.ugvs: dict[str, RosUgv] = {}
        self._cameras: RosCameras | None = None
        self._next_watch = 0.0
        self._tick_s = config.backend.tick_s
        self._pace: Publisher | None = None  # /console/clock, once the mission runs on /clock
        self._clock: RosClock | None = None
        self._paced_t = -np.inf  # the mission time last published on it
        self._step_t: float | None = None  # the mission clock at the previous step
        self._lag_said = 0  # how many of LAG_SAID were said

    def clock(self) -> RosClock:
        self._pace = self.ros.node.create_publisher(ClockMsg, PACE_TOPIC, CLOCK_QOS)
        self._clock = RosClock(self.ros, self.watched, self.events, stall_s=self._config.ros2.clock_timeout_s)
        return self._clock

    def cameras(self) -> RosCameras:
        self._cameras = RosCameras(self.ros, self._config, self.events, self.watched)
        return self._cameras

    def ugv(self, name: str) -> RosUgv:
        self.ugvs[name] = RosUgv(self.ros, name, self._config, self.watched, self._now)
        return self.ugvs[name]

    def step(self) -> None:
        self._keep_pace()
        if time.monotonic() >= self._next_watch:
            self._next_watch = time.monotonic() + WATCH_PERIOD_S
            self._watch()

    def _keep_pace(self) -> None:
        """Each step comes a tick of the robots' /clock after the previous one unless the console is
        slower than the robots: then what arrived waited (and the robots ran on without fresh
        commands) for the difference, said at LAG_SAID. The mission time the console has come to is
        published on PACE_TOPIC, which `app robots --pace` keeps its clock within reach of."""
        if self._pace is None or self._clock is None or not self._clock.heard:
            return  # before the first /clock there is no pace to keep
        now = self._now()
        if self._step_t is not None:
            lag = now - self._step_t - self._tick_s
            crossed = [n for n in LAG_SAID[self._lag_said:] if lag >= n]
            if crossed:  # once, however many levels this step passed
                self._lag_said += len(crossed)
                self.events.say("warning", "/clock", f"the console lags the robot side's /clock by {lag:.1f} s of "
                                                     "mission time (a step took that long; the robots ran on): "
                                                     "slow the robot side (`app robots --pace` follows the "
                                                     f"console's {PACE_TOPIC}, or a lower --speed)",
                                key=f"lag/{crossed[-1]}")
        self._step_t = now
        if now - self._paced_t >= PACE_PERIOD_S:
            self._paced_t = now
            self._pace.publish(ClockMsg(clock=convert.ros_time(now)))

    def _watch(self) -> None:
        """A topic not heard within `ros2.topic_timeout_s` of its subscription, or of its first
        publisher's discovery when that came later (a robot side started after the console), is said."""
        if self._cameras is not None:
            self._cameras.choose_transport()
        now, w = time.monotonic(), self.watched
        graph = self.ros.topic_types()
        for topic, expected in list(w.types.items()):
            found = graph.get(topic, [])
            others = [t for t in found if t != expected]  # our own subscription lists the expected type
            published = self.ros.node.count_publishers(topic) > 0
            if published:
                w.discovered.setdefault(topic, now)
            if others:
                self.events.say("error", topic, f"{topic} has type {', '.join(others)}; expected {expected}")
            elif topic not in w.heard and now - max(w.since[topic], w.discovered.get(topic, 0.0)) > self._topic_timeout_s:
                self.events.say("warning", topic, f"no message on {topic} ({expected}) for "
                                                  f"{self._topic_timeout_s:g} s" + ("" if published else ": no publisher"))
        for ugv in self.ugvs.values():
            ugv.watch(self._now())

    def poll_events(self) -> list[BackendEvent]:
        return self.events.take()

    def close(self) -> None:
        if self._owns_node:
            self.ros.close()
