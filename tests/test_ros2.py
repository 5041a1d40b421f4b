"""The ROS 2 backend across real process boundaries: `app robots` (the simulated PX4 on MAVLink UDP,
the UGVs and cameras on ROS 2, /clock) against the console's mission, a plain rclpy UGV node
written here, the console's ROS outputs, and the faults the backend must report.

Every test runs on its own random ROS_DOMAIN_ID with discovery kept on this machine, and with the
cameras' full-size frames (1280x720 colour, 848x480 depth), which the project's Fast DDS profile
(app/ros2/fastdds.xml, loaded by app/ros2/node.py) carries between the processes.
"""

from __future__ import annotations

import json
import math
import os
import random
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from geometry_msgs.msg import PoseWithCovarianceStamped, Twist  # noqa: E402
from nav_msgs.msg import OccupancyGrid, Odometry as OdometryMsg  # noqa: E402
from rosgraph_msgs.msg import Clock as ClockMsg  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, LaserScan as LaserScanMsg, PointCloud2  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

from app.interfaces import LaserScan, Odometry  # noqa: E402
from app.config import load_config  # noqa: E402
from app.ros2 import convert  # noqa: E402
from app.backends.compose import Ros2Provider  # noqa: E402
from app.ros2.node import CLOCK_QOS, COMMAND_QOS, LATCHED_QOS, SENSOR_QOS, RosNode  # noqa: E402
from app.session import open_session  # noqa: E402
from app.sim.robots import RemoteTruth  # noqa: E402
from app.sim.scenario import load_scenario  # noqa: E402
from app.mission.runner import safe_step  # noqa: E402
from app.ros2.outputs import MARKING_TOPIC  # noqa: E402
from pipeline.frames import pose2d  # noqa: E402
from tests.console_server import wait_for  # noqa: E402
from tests.nav2_costmap import GLOBAL_SOURCE, Costmap, cloud_points, lethal  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow


@pytest.fixture()
def domain(monkeypatch) -> int:
    d = random.randint(1, 200)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(d))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return d


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def robots(scenario: str, port: int, *, speed: float = 5.0, extra: tuple[str, ...] = ()):
    """`python -m app robots` in its own process; SIGTERM at the end (or when the test kills it)."""
    cmd = [sys.executable, "-m", "app", "robots", "--scenario", scenario, "--speed", str(speed),
           "--set", f"sim.px4.connection=udpout:127.0.0.1:{port}", *extra]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=os.environ.copy(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
        proc.communicate(timeout=10)


def _ros_config(scenario, port: int, *extra: str):
    return load_config(None, scenario.site().config_overrides()
                       + ["mission.backend=ros2", f"mavlink.connection=udpin:127.0.0.1:{port}", *extra])


def _session(name: str, port: int, *extra: str):
    s = load_scenario(name)
    config = _ros_config(s, port, *extra)
    return s, open_session(Ros2Provider(s.site(), truth=RemoteTruth(s)), config)


def _step_until(mission, predicate, *, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert safe_step(mission), mission.snapshot().last_error
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what} "
                                 f"(phase {mission.snapshot().phase}, t={mission.snapshot().t:.1f} s, {mission.snapshot().last_error})")


class Listener:
    """A plain rclpy node: the last message heard on each topic."""

    def __init__(self, topics: dict[str, tuple[type, object]]):
        self.ros = RosNode("test_listener")
        self.last: dict[str, object] = {}
        for topic, (msg_type, qos) in topics.items():
            self.ros.node.create_subscription(msg_type, topic, lambda m, t=topic: self.last.__setitem__(t, m), qos)

    def close(self) -> None:
        self.ros.close()


def test_a_signed_mission_across_processes_localizes_is_scored_and_shows_no_secret(domain, tmp_path):
    port = free_udp_port()
    out = tmp_path / "report.json"
    key = secrets.token_hex(32)  # both ends sign, the key in a 0600 file as the README says
    key_file = tmp_path / "signing.key"
    key_file.write_text(key + "\n")
    key_file.chmod(0o600)
    signed = f"mavlink.signing_key_file={key_file}"
    with robots("localization_single", port, extra=("--set", signed)):
        done = subprocess.run([sys.executable, "-m", "app", "mission", "--scenario", "localization_single",
                               "--set", "mission.backend=ros2", "--set", f"mavlink.connection=udpin:127.0.0.1:{port}",
                               "--set", "mission.explore=false", "--set", signed,
                               "--report", str(out)],
                              cwd=ROOT, env=os.environ.copy(), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert key not in out.read_text() + done.stdout + done.stderr
    r = json.loads(out.read_text())
    assert r["survey"]["link_phase"] == "done" and "link_untrusted" not in out.read_text()
    assert r["phase"] == "map_initialised" and r["success"]["ugvs_localized"], r["events"]
    row = r["localization"]["ugvs"][0]
    assert row["position_error_m"] < 0.02 and row["yaw_error_deg"] < 2.0 and row["readings"] >= 10
    assert r["survey"]["link_phase"] == "done" and r["timing"]["aruco_hz"] > 0
    assert not [e for e in r["events"] if e["level"] == "error"], r["events"]


class PlainUgv:
    """A UGV written with rclpy alone: odometry integrated from cmd_vel, a scan of the arena's
    walls ray cast from that pose, at 20 Hz / 5 Hz of the robots' /clock."""

    def __init__(self, name: str, start: tuple[float, float, float], arena: tuple[float, float]):
        self.ros = RosNode(f"test_{name}")
        n = self.ros.node
        self.start, self.arena = start, arena
        self.pose = [0.0, 0.0, 0.0]  # in odom
        self.cmd = (0.0, 0.0)
        self.commands: list[tuple[float, float]] = []
        self.t = None
        self._last_t = None
        self._next_scan = 0.0
        self._scan = n.create_publisher(LaserScanMsg, f"/{name}/scan", SENSOR_QOS)
        self._odom = n.create_publisher(OdometryMsg, f"/{name}/odom", SENSOR_QOS)
        n.create_subscription(Twist, f"/{name}/cmd_vel", self._on_cmd, COMMAND_QOS)
        n.create_subscription(ClockMsg, "/clock", self._on_clock, CLOCK_QOS)
        self._name = name
        self._lock = threading.Lock()

    def _on_cmd(self, msg: Twist) -> None:
        self.cmd = convert.twist_values(msg)
        self.commands.append(self.cmd)

    def _on_clock(self, msg: ClockMsg) -> None:
        t = convert.stamp_s(msg.clock)
        with self._lock:
            if self._last_t is not None and t - self._last_t < 0.05:
                return
            dt = 0.0 if self._last_t is None else t - self._last_t
            self._last_t = t
            v, w = self.cmd
            x, y, yaw = self.pose
            self.pose = [x + v * dt * math.cos(yaw), y + v * dt * math.sin(yaw), yaw + w * dt]
            T = np.eye(4)
            T[:3, :3] = [[math.cos(self.pose[2]), -math.sin(self.pose[2]), 0], [math.sin(self.pose[2]),
                                                                              math.cos(self.pose[2]), 0], [0, 0, 1]]
            T[0, 3], T[1, 3] = self.pose[0], self.pose[1]
            self._odom.publish(convert.odom_msg(Odometry(t, T, v, w, f"{self._name}/odom", f"{self._name}/base_link")))
            if t >= self._next_scan:
                self._next_scan = t + 0.2
                self._scan.publish(convert.scan_msg(LaserScan(t, self._ranges(), 0.0, math.radians(1.0), 0.12, 3.5,
                                                              np.eye(4)), f"{self._name}/base_scan"))

    def _ranges(self) -> np.ndarray:
        sx, sy, syaw = self.start
        ox, oy, oyaw = self.pose
        x = sx + ox * math.cos(syaw) - oy * math.sin(syaw)
        y = sy + ox * math.sin(syaw) + oy * math.cos(syaw)
        th = syaw + oyaw + np.radians(np.arange(360.0))
        c, s = np.cos(th), np.sin(th)
        with np.errstate(divide="ignore"):
            tx = np.where(c > 0, (self.arena[0] - x) / c, np.where(c < 0, -x / c, np.inf))
            ty = np.where(s > 0, (self.arena[1] - y) / s, np.where(s < 0, -y / s, np.inf))
        r = np.minimum(tx, ty)
        return np.where(r > 3.5, np.inf, r).astype(np.float32)

    def moved(self) -> float:
        return math.hypot(self.pose[0], self.pose[1])

    def close(self) -> None:
        self.ros.close()


def test_a_plain_rclpy_ugv_is_localized_and_driven_and_the_outputs_reach_ros_tools(domain):
    port = free_udp_port()
    s = load_scenario("localization_single")
    u = s.ugvs[0]
    ugv = PlainUgv(u.name, (u.pose[0], u.pose[1], math.radians(u.pose[2])), s.arena.size)
    listener = Listener({"/map": (OccupancyGrid, LATCHED_QOS), "/uav/obstacles": (PointCloud2, LATCHED_QOS),
                         f"/{u.name}/initialpose": (PoseWithCovarianceStamped, LATCHED_QOS),
                         "/uav/markers": (MarkerArray, LATCHED_QOS)})
    try:
        with robots("localization_single", port, extra=("--external-ugv", u.name)):
            s, session = _session("localization_single", port)
            m = session.mission
            try:
                m.launch_survey()
                _step_until(m, lambda: m.snapshot().phase != "survey", timeout_s=300, what="the survey")
                assert m.snapshot().phase == "map_initialised", m.snapshot().last_error
                x, y, _ = m.snapshot().ugv_estimate[u.name]
                assert math.hypot(x - u.pose[0], y - u.pose[1]) < 0.02
                m.start_exploration()
                _step_until(m, lambda: m._fleet.merged is not None, timeout_s=60, what="the first merged map")
                m._fleet.send(u.name, (u.pose[0], u.pose[1] - 0.6))  # an operator goal 0.6 m away
                _step_until(m, lambda: ugv.moved() > 0.2, timeout_s=120, what="the rclpy UGV to drive")
                assert any(abs(v) > 0.01 for v, _ in ugv.commands)
                session.observe(m)
                wait_for(lambda: {"/map", "/uav/obstacles", f"/{u.name}/initialpose", "/uav/markers"}
                         <= set(listener.last), timeout_s=30, what="the console's outputs")
                names = [mk for mk in listener.last["/uav/markers"].markers if mk.ns == "ugv_names"]
                assert [mk.text for mk in names] == [u.name]  # TEXT_VIEW_FACING: RViz shows it
                grid = listener.last["/map"]
                assert grid.header.frame_id == "map" and set(np.unique(grid.data)) <= {-1, 0, 100}
                assert grid.info.width * grid.info.height == len(grid.data)
                pose = listener.last[f"/{u.name}/initialpose"].pose
                assert math.hypot(pose.pose.position.x - u.pose[0], pose.pose.position.y - u.pose[1]) < 0.02
                assert pose.covariance[0] > 0 and pose.covariance[35] > 0
                cloud = listener.last["/uav/obstacles"]
                assert [f.name for f in cloud.fields] == ["x", "y", "z"] and cloud.point_step == 12
                # a volatile subscriber that joins now, as nav2's obstacle layer subscribes, still gets the
                # clouds, stamped when published again, and marks every point with the README's source
                joined = m.snapshot().t
                late = Listener({"/uav/obstacles": (PointCloud2, SENSOR_QOS), MARKING_TOPIC: (PointCloud2, SENSOR_QOS)})
                try:
                    def late_heard() -> bool:
                        session.observe(m)
                        return {"/uav/obstacles", MARKING_TOPIC} <= set(late.last)

                    _step_until(m, late_heard, timeout_s=120, what="the obstacle clouds at a late volatile subscriber")
                    assert late.last["/uav/obstacles"].data == cloud.data
                    marking = late.last[MARKING_TOPIC]
                    assert marking.header.frame_id == "map" and convert.stamp_s(marking.header.stamp) >= joined
                    pts = cloud_points(marking.fields, marking.data, marking.point_step, marking.width, marking.height,
                                       marking.is_bigendian)
                    site = Costmap((-0.5, -0.5), (round((s.arena.size[0] + 1) / 0.05), round((s.arena.size[1] + 1) / 0.05)))
                    robot = pose2d(*m.snapshot().ugv_pose_estimate_live[u.name])  # TF's map -> the robot, as nav2 has it
                    mask = lethal(pts, np.eye(4), robot, GLOBAL_SOURCE, site)
                    cells, inside = site.cells(pts[:, :2])
                    assert len(pts) == cloud.width and inside.all() and mask[cells[:, 1], cells[:, 0]].all()
                finally:
                    late.close()
                m.abort()
                _step_until(m, lambda: ugv.cmd == (0.0, 0.0), timeout_s=30, what="the stop")
            finally:
                session.close()
    finally:
        ugv.close()
        listener.close()


def test_missing_topics_wrong_types_and_bad_frames_are_reported_once_and_stop_nothing(domain):
    port = free_udp_port()
    # the console expects the full-size colour camera, which the fake's 640x480 camera_info contradicts
    s, session = _session("localization_single", port, "ros2.topic_timeout_s=1.0", "ros2.use_sim_time=false",
                          "camera.color_width=1280", "camera.color_height=720")
    m = session.mission
    fake = RosNode("test_faults")
    try:
        wrong = fake.node.create_publisher(String, "/camera/camera/depth/camera_info", SENSOR_QOS)  # a wrong type
        image = fake.node.create_publisher(Image, "/camera/camera/color/image_raw", SENSOR_QOS)
        info = fake.node.create_publisher(CameraInfo, "/camera/camera/color/camera_info", SENSOR_QOS)
        m._backend.cameras.start()
        wait_for(lambda: image.get_subscription_count() and info.get_subscription_count(), timeout_s=30,
                 what="the console to subscribe to the camera")
        for _ in range(3):
            wrong.publish(String(data="not a camera_info"))
            info.publish(convert.camera_info_msg(np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]), 640, 480,
                                                 0.0, "uav/camera_color_optical"))
            time.sleep(0.2)
        for t in (10.0, 9.0, 10.0):  # out of order, then twice
            image.publish(convert.image_msg(np.zeros((480, 640), np.uint8), t, "uav/camera_color_optical"))
            time.sleep(0.2)

        def said(text: str) -> bool:
            return any(text in e.message for e in m.events())

        deadline = time.monotonic() + 60
        wanted = ("/camera/camera/depth/image_rect_raw (sensor_msgs/msg/Image)",
                  "/camera/camera/depth/camera_info has type std_msgs/msg/String; expected sensor_msgs/msg/CameraInfo",
                  "arrived after one stamped", "config says 1280x720")
        while not all(said(w) for w in wanted):
            assert safe_step(m) and time.monotonic() < deadline, [e.message for e in m.events()]
        assert m.snapshot().phase == "idle" and not m.snapshot().crashed
        n = len(m.events())
        for _ in range(50):
            safe_step(m)
        assert all(not said(w) or sum(w in e.message for e in m.events()) == 1 for w in wanted)  # once each
        assert len(m.events()) - n < 5
    finally:
        fake.close()
        session.close()


def test_a_robot_side_killed_mid_exploration_leaves_the_ugv_lost_and_stopped(domain):
    port = free_udp_port()
    with robots("localization_single", port) as proc:
        s, session = _session("localization_single", port)
        m = session.mission
        try:
            m.launch_survey()
            _step_until(m, lambda: m.snapshot().phase != "survey", timeout_s=300, what="the survey")
            m.start_exploration()
            _step_until(m, lambda: m._fleet.merged is not None, timeout_s=60, what="the first merged map")
            proc.kill()  # no goodbye: the robots and the vehicle are gone
            _step_until(m, lambda: "robot_1" in m.status().lost_ugvs, timeout_s=60, what="the UGV to be lost")
            assert any("robot_1: out of the exploration: lost" in e.message for e in m.events())
            assert m._fleet.agents["robot_1"].nav.cmd == (0.0, 0.0) and not m.snapshot().crashed
            _step_until(m, lambda: not m._uav.link.telemetry.link_up, timeout_s=60, what="the MAVLink link to drop")
        finally:
            session.close()


def test_frames_lost_on_the_way_are_counted_per_image_topic_from_their_camera_infos(domain):
    s, session = _session("localization_single", free_udp_port(), "ros2.use_sim_time=false")
    m = session.mission
    fake = RosNode("test_lost_frames")
    color, depth = "/camera/camera/color/image_raw", "/camera/camera/depth/image_rect_raw"

    def counts(topic: str) -> tuple[int, int, int]:  # (received, lost, late) as the status shows them
        (c,) = [c for c in m.status().frames if c.topic == topic]
        return c.received, c.lost, c.late

    try:
        image = fake.node.create_publisher(Image, color, COMMAND_QOS)
        info = fake.node.create_publisher(CameraInfo, "/camera/camera/color/camera_info", COMMAND_QOS)
        wait_for(lambda: image.get_subscription_count() and info.get_subscription_count(), timeout_s=30,
                 what="the console to subscribe to the camera")
        K = np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]])
        frame = np.zeros((720, 1280), np.uint8)
        for t in (1.0, 2.0, 3.0, 4.0, 5.0, 6.0):  # a camera_info per frame, as the driver publishes
            info.publish(convert.camera_info_msg(K, 1280, 720, t, "uav/camera_color_optical"))
            if t in (1.0, 4.0):  # the images of 2, 3, 5 and 6 never come: 2 and 3 are seen lost at 4
                image.publish(convert.image_msg(frame, t, "uav/camera_color_optical"))
            time.sleep(0.1)
        wait_for(lambda: counts(color) == (2, 2, 0), timeout_s=30, what=f"2 colour frames counted lost ({counts(color)})")
        image.publish(convert.image_msg(frame, 7.0, "uav/camera_color_optical"))
        wait_for(lambda: counts(color) == (3, 4, 0), timeout_s=30, what=f"4 colour frames counted lost ({counts(color)})")
        image.publish(convert.image_msg(frame, 6.5, "uav/camera_color_optical"))  # after a newer one: late
        wait_for(lambda: counts(color) == (4, 4, 1), timeout_s=30, what=f"a late colour frame ({counts(color)})")
        assert counts(depth) == (0, 0, 0)
        deadline = time.monotonic() + 30
        while not any("frames lost on the way" in e.message for e in m.events()):
            assert safe_step(m) and time.monotonic() < deadline, [e.message for e in m.events()]
        said = [e.message for e in m.events() if "frames lost" in e.message]
        assert said[0].startswith("2 color frames lost") and len(said) == 1  # said at 1 (with the count) only
        report = session.report()
        assert {"kind": "color", "topic": color, "received": 4, "lost": 4, "late": 1} in report["frames"]
    finally:
        fake.close()
        session.close()
