"""`python -m app robots`: the simulated robot side as its own process, speaking only what real
hardware speaks.

    python -m app robots --scenario NAME [--speed X] [--pace] [--seed N] [--set key=value ...] [--external-ugv NAME ...]
                         [--external-truth NAME=TOPIC ...]

- the simulated PX4 over MAVLink UDP, sending where PX4 SITL sends (`sim.px4.connection`,
  udpout:127.0.0.1:14540);
- every UGV as a TurtleBot3 on ROS 2: `/<name>/scan`, `/<name>/odom`, obeying `/<name>/cmd_vel`;
- its TF as the TurtleBot3's driver and robot_state_publisher give it: `<name>/odom ->
  <name>/base_footprint` on /tf with each odometry message, and on /tf_static (transient local) the
  simulator's configured mounts: `<name>/base_footprint -> <name>/base_link` (the same point: this
  project's base_link is on the floor), `<name>/base_link -> <name>/base_scan` (the LiDAR) and
  `uav/base_link -> uav/camera_color_optical`, `uav/camera_depth_optical` (the nominal camera mounts,
  what the frames report, not the simulated mounting error);
- the UAV's cameras as realsense-ros: colour and depth Image + CameraInfo at the processing rates
  (`sim.camera.color_process_hz`, `sim.camera.depth_process_hz`), stamped at capture and published when
  their latency has passed, rendered only while someone subscribes; the colour also as image_transport's
  `<color_topic>/compressed` (sensor_msgs/CompressedImage, JPEG at `ros2.jpeg_quality`), encoded only
  while someone subscribes to it;
- `/clock` at `--speed` times real time (the console runs on it with `ros2.use_sim_time`); with
  `--pace`, never more than PACE_LEAD_S ahead of the mission time the console publishes (`Pace`);
- `/sim/truth` (std_msgs/String, JSON: each UGV's path length, collisions, hole falls, pose and
  what they are scored from) for the evaluation of a cross-process mission; the mission never
  subscribes to it.

`--external-ugv NAME` leaves a UGV's topics to another node (a real robot, a test's node): the
simulator does not simulate it; it listens to its `/<name>/odom` and puts it in the world where
that odometry says (its odom frame being its scenario start pose), once heard, so that the UAV's
cameras see its marker, the other robots' LiDARs see it and their contacts meet it there. Its
truth on /sim/truth is its reported motion (app/sim/ugv.py ReportedUgv): path length from its
odometry, contacts from its reported pose against the world, `scored_from` "reported odometry".
`--external-truth NAME=TOPIC` takes that pose from TOPIC instead (nav_msgs/Odometry whose pose is the
robot's true pose in `map`: a Gazebo ground-truth plugin, a motion-capture bridge), `scored_from`
"truth topic TOPIC".
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import signal
import sys
import threading
import time

import numpy as np
from geometry_msgs.msg import Twist, TwistStamped
from nav_msgs.msg import Odometry as OdometryMsg
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, LaserScan as LaserScanMsg
from std_msgs.msg import String
from tf2_msgs.msg import TFMessage  # built at install from the rosidl generators (ros_msgs/tf2_msgs)

from app.config import Config, load_config, warn_command_line_secrets
from app.mavlink.transport import udp_endpoint
from app.ros2 import convert
from app.ros2.backend import PACE_TOPIC
from app.ros2.cdr import tf_message
from app.ros2.node import CLOCK_QOS, COMMAND_QOS, LATCHED_QOS, SENSOR_QOS, TF_QOS, TF_STATIC_QOS, RCLError, RosNode
from app.samples import TransformSample
from app.sim.engine import FrameThrottle, Simulation, StepOutput
from app.sim.px4 import SimulatedPx4
from app.sim.scenario import Scenario, ScenarioError, load_scenario
from app.sim.truth import SimTruth
from app.sim.world import World
from pipeline.params import ParamError

log = logging.getLogger(__name__)

TRUTH_PERIOD_S = 1.0  # [s of simulated time] /sim/truth
CAMERA_FRAME = "uav/camera_{}_optical"  # realsense-ros's optical frames, in the UAV's namespace
MAX_LAG_S = 1.0  # [s] a robot side this far behind its speed lets the clock slip (and says so)
PACE_LEAD_S = 0.5  # [s of simulated time] how far a paced robot side runs ahead of the console
PACE_TIMEOUT_S = 10.0  # [s of wall time] a console silent this long no longer paces the robot side
PACE_POLL_S = 0.002  # [s of wall time] a held robot side looks at the console's time this often
PACE_ALIVE_S = 0.2  # [s of wall time] and publishes its unchanged /clock this often


class RobotSide:
    """The simulation stepped on its clock, its robots and cameras published on ROS 2."""

    def __init__(self, config: Config, scenario: Scenario, ros: RosNode, *, seed: int | None = None,
                 external: tuple[str, ...] = (), truth_topics: dict[str, str] | None = None):
        """`truth_topics`: per external UGV, a topic of its true pose in map (else its odometry is read)."""
        truth_topics = truth_topics or {}
        unknown = sorted(set(external) - {u.name for u in scenario.ugvs})
        if unknown:
            raise ParamError("--external-ugv", unknown, "names of the scenario's UGVs: "
                                                        + ", ".join(u.name for u in scenario.ugvs))
        if set(truth_topics) - set(external):
            raise ParamError("--external-truth", sorted(set(truth_topics) - set(external)),
                             "names also given to --external-ugv: " + (", ".join(external) or "none"))
        self.config = config
        self.sim = Simulation(config, scenario, seed=seed, external=external)
        self.end = udp_endpoint(config.sim.px4.connection)
        self.vehicle = SimulatedPx4(config, scenario, self.end, seed=self.sim.seed)
        self.ros = ros
        node = ros.node
        r = config.ros2
        self.publish_failures = 0
        self.throttle = FrameThrottle(self.sim, config.sim.camera.color_process_hz, config.sim.camera.depth_process_hz)
        self._clock = node.create_publisher(ClockMsg, "/clock", CLOCK_QOS)
        self._truth = node.create_publisher(String, "/sim/truth", LATCHED_QOS)
        self._next_truth = 0.0
        self._images = {"color": node.create_publisher(Image, r.color_topic, SENSOR_QOS),
                        "depth": node.create_publisher(Image, r.depth_topic, SENSOR_QOS)}
        # the colour camera also as image_transport's compressed topic (realsense-ros offers it), JPEG
        self._compressed = node.create_publisher(CompressedImage, f"{r.color_topic}/compressed", SENSOR_QOS)
        self._jpeg_quality = r.jpeg_quality
        self._wanted = {"color": False, "depth": False, "compressed": False}  # who subscribes, read each step
        self._infos = {"color": node.create_publisher(CameraInfo, r.color_info_topic, SENSOR_QOS),
                       "depth": node.create_publisher(CameraInfo, r.depth_info_topic, SENSOR_QOS)}
        self._commands: queue.SimpleQueue = queue.SimpleQueue()  # (name, v, w) from the executor thread
        self._reported: queue.SimpleQueue = queue.SimpleQueue()  # (name, (x, y, yaw), source, in map): external UGVs'
        self.ugvs = list(self.sim.ugvs)  # the simulated ones
        self._scans, self._odom = {}, {}
        twist_type = TwistStamped if r.cmd_vel_stamped else Twist
        for name in self.ugvs:
            self._scans[name] = node.create_publisher(LaserScanMsg, f"/{name}/{r.scan_topic}", SENSOR_QOS)
            self._odom[name] = node.create_publisher(OdometryMsg, f"/{name}/{r.odom_topic}", SENSOR_QOS)
            node.create_subscription(twist_type, f"/{name}/{r.cmd_vel_topic}",
                                     lambda m, n=name: self._commands.put((n, *convert.twist_values(m))), COMMAND_QOS)
        for name in external:  # best effort takes a reliable publisher's too
            topic = truth_topics.get(name, f"/{name}/{r.odom_topic}")
            source = f"truth topic {topic}" if name in truth_topics else "reported odometry"
            node.create_subscription(OdometryMsg, topic, lambda m, n=name, src=source, in_map=name in truth_topics:
                                     self._reported.put((n, convert.odom_from_msg(m).pose, src, in_map)), SENSOR_QOS)
        self._tf = node.create_publisher(TFMessage, "/tf", TF_QOS)
        self._tf_static = node.create_publisher(TFMessage, "/tf_static", TF_STATIC_QOS)
        self._tf_static.publish(tf_message(self._mounts()))  # once: latched for every later listener

    def _mounts(self) -> list[TransformSample]:
        """The static transforms (the module's docstring), stamped at the start."""
        t = self.sim.t_s
        mounts = [TransformSample(t, "uav/base_link", CAMERA_FRAME.format(kind), c.T_uav_camera)
                  for kind, c in (("color", self.sim.color_camera), ("depth", self.sim.depth_camera))]
        for name in self.ugvs:
            mounts += [TransformSample(t, f"{name}/base_footprint", f"{name}/base_link", np.eye(4)),
                       TransformSample(t, f"{name}/base_link", f"{name}/base_scan", self.sim.lidars[name].T_base_scan)]
        return mounts

    def step(self) -> None:
        while not self._reported.empty():
            name, pose, source, in_map = self._reported.get()
            self.sim.report_pose(name, pose, source=source, in_map=in_map)
        while not self._commands.empty():
            name, v, w = self._commands.get()
            try:
                self.sim.cmd_vel(name, v, w)
            except ValueError as exc:  # a NaN from the wire: refused, as the robot's driver would
                log.warning("%s: cmd_vel refused: %s", name, exc)
        self._wanted = {"color": self._images["color"].get_subscription_count() > 0,
                        "depth": self._images["depth"].get_subscription_count() > 0,
                        "compressed": self._compressed.get_subscription_count() > 0}
        # a driver streams while it has subscribers, and encodes only what someone takes
        self.sim.enable("color", self._wanted["color"] or self._wanted["compressed"])
        self.sim.enable("depth", self._wanted["depth"])
        color, depth = self.throttle.wanted()
        out = self.sim.step_flown(self.vehicle, color=color, depth=depth)
        try:
            self._publish(out)
        except RCLError as exc:  # a subscriber that cannot keep up must not stop the robots
            self.publish_failures += 1
            if self.publish_failures == 1 or self.publish_failures % 1000 == 0:
                log.warning("publishing failed %d times: %s", self.publish_failures, exc)

    def _publish(self, out: StepOutput) -> None:
        cam = self.sim.color_camera, self.sim.depth_camera
        for kind, frames, camera in (("color", out.color, cam[0]), ("depth", out.depth, cam[1])):
            frame_id = CAMERA_FRAME.format(kind)
            for f in frames:
                a = f.image if kind == "color" else f.depth
                self._infos[kind].publish(convert.camera_info_msg(f.K, camera.width, camera.height, f.stamp_s, frame_id))
                if self._wanted[kind]:
                    self._images[kind].publish(convert.image_msg(a, f.stamp_s, frame_id))
                if kind == "color" and self._wanted["compressed"]:
                    self._compressed.publish(convert.compressed_image_msg(a, f.stamp_s, frame_id,
                                                                          quality=self._jpeg_quality))
        for name, scan in out.scans.items():
            self._scans[name].publish(convert.scan_msg(scan, f"{name}/base_scan"))
        for name, odom in out.odometry.items():
            self._odom[name].publish(convert.odom_msg(odom))
        if out.odometry:
            self._tf.publish(tf_message(TransformSample(o.stamp_s, o.frame_id, o.child_frame_id, o.T_odom_base)
                                        for o in out.odometry.values()))
        self.publish_clock()
        if out.t_s >= self._next_truth:
            self._next_truth = out.t_s + TRUTH_PERIOD_S
            record = {n: {k: v for k, v in rec.items() if k != "stuck"} for n, rec in self.sim.truth().items()}
            self._truth.publish(String(data=json.dumps({"t": out.t_s, "ugvs": record})))

    def publish_clock(self) -> None:
        self._clock.publish(ClockMsg(clock=convert.ros_time(self.sim.t_s)))

    def close(self) -> None:
        self.end.close()
        self.sim.close()


class RemoteTruth:
    """The evaluation's view of a robot side in another process: the scenario it runs and what it
    reports on /sim/truth, heard on the console's node (`Ros2Provider(site, truth=RemoteTruth(s))`, app/backends/compose.py)."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario

    def __call__(self, backend) -> SimTruth:
        latest: dict[str, dict] = {}

        def heard(msg: String) -> None:
            latest.clear()
            latest.update(json.loads(msg.data)["ugvs"])

        backend.ros.node.create_subscription(String, "/sim/truth", heard, LATCHED_QOS)
        return SimTruth(self.scenario, World(self.scenario), lambda: dict(latest))


class Pace:
    """`--pace`: the robot side's clock kept within PACE_LEAD_S of the mission time the console has
    come to, which the console publishes on PACE_TOPIC (app/ros2/backend.py), so that a console
    slower than `--speed` (a loaded machine) is waited for instead of left behind. Until a console
    is heard, and after it has been silent for PACE_TIMEOUT_S of wall time (it exited), the clock
    runs at `--speed` alone."""

    def __init__(self, ros: RosNode):
        self._t: float | None = None
        self._heard = 0.0
        ros.node.create_subscription(ClockMsg, PACE_TOPIC, self._on_console, CLOCK_QOS)

    def _on_console(self, msg: ClockMsg) -> None:
        self._t, self._heard = convert.stamp_s(msg.clock), time.monotonic()

    def limit(self) -> float | None:
        """The simulated time [s] the robot side may run to now (None: no console to follow)."""
        if self._t is None or time.monotonic() - self._heard > PACE_TIMEOUT_S:
            return None
        return self._t + PACE_LEAD_S


def run(side: RobotSide, speed: float, stop: threading.Event, pace: Pace | None = None) -> None:
    """Step at `speed` times real time until `stop`; with `pace`, never further ahead of the console."""
    wall0, sim0 = time.monotonic(), side.sim.t_s
    slips, next_say, next_alive = 0, 0.0, 0.0
    while not stop.is_set():
        target = sim0 + (time.monotonic() - wall0) * speed
        if pace is not None and (limit := pace.limit()) is not None and target > limit:
            # held for the console: real time counts on from here, so no burst follows the release
            wall0, sim0 = time.monotonic(), max(limit, side.sim.t_s)
            if side.sim.t_s >= limit:
                if time.monotonic() >= next_alive:  # the same time again: held, not dead (RosClock's
                    next_alive = time.monotonic() + PACE_ALIVE_S  # stall fallback is for a robot side that died)
                    side.publish_clock()
                stop.wait(PACE_POLL_S)
                continue
            target = limit
        if side.sim.t_s < target:
            side.step()
            if target - side.sim.t_s > MAX_LAG_S:
                slips += 1
                if time.monotonic() >= next_say:  # once per 10 s, with the count
                    next_say = time.monotonic() + 10.0
                    log.warning("the robot side cannot run at %gx: the clock slipped %d times by %.1f s or more",
                                speed, slips, MAX_LAG_S)
                wall0, sim0 = time.monotonic(), side.sim.t_s
        else:
            stop.wait(min(0.002, (side.sim.t_s - target) / speed))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m app robots", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="full_two_ugvs", help="built-in scenario name or TOML file")
    ap.add_argument("--speed", type=float, default=1.0, help="times real time (the /clock rate)")
    ap.add_argument("--pace", action="store_true",
                    help=f"never run more than {PACE_LEAD_S:g} s of simulated time ahead of the console's "
                         f"{PACE_TOPIC} (a console slower than --speed is waited for)")
    ap.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    ap.add_argument("--config", default=None, help="config.toml to read")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--external-ugv", action="append", default=[], metavar="NAME",
                    help="leave this UGV's topics to another node (repeatable)")
    ap.add_argument("--external-truth", action="append", default=[], metavar="NAME=TOPIC",
                    help="an external UGV's true pose in map (nav_msgs/Odometry), instead of its odometry")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    warn_command_line_secrets(args.overrides)
    try:
        if not 0.1 <= args.speed <= 50.0:
            raise ParamError("--speed", args.speed, "in [0.1 .. 50]")
        if any("=" not in t for t in args.external_truth):
            raise ParamError("--external-truth", args.external_truth, "NAME=TOPIC")
        truth_topics = dict(t.split("=", 1) for t in args.external_truth)
        scenario = load_scenario(args.scenario)
        config = load_config(args.config, scenario.site().config_overrides() + args.overrides)
    except (ParamError, ScenarioError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    ros = RosNode("sim_robots", domain=config.ros2.domain_id)
    try:
        side = RobotSide(config, scenario, ros, seed=args.seed, external=tuple(args.external_ugv),
                         truth_topics=truth_topics)
    except (ParamError, ValueError) as exc:
        ros.close()
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    log.info("robots of %s: %s on ROS 2, the simulated PX4 on %s, /clock at %gx%s", scenario.name,
             ", ".join(side.ugvs) or "none", config.sim.px4.connection, args.speed,
             f", paced by the console's {PACE_TOPIC}" if args.pace else "")
    try:
        run(side, args.speed, stop, Pace(ros) if args.pace else None)
    except KeyboardInterrupt:
        pass
    finally:
        side.close()
        ros.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
