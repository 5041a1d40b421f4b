"""TF as a tf2 listener on another machine meets it, across processes: `app robots` as the robot side,
the mission on the ros2 backend in this process (its ROS outputs on), and in a third process a plain
rclpy node that subscribes to /tf and /tf_static with tf2_ros's listener QoS (tf_static transient
local) and joins only after the survey, as a late RViz would.

The chain map -> robot_1/odom (the console, from the mission's estimate) -> robot_1/base_footprint (the
robot's odometry) -> robot_1/base_link -> robot_1/base_scan (its mounts) is complete, each frame with one
parent, the mounts are the simulator's, and the composed map -> base_footprint is the mission's estimate
(the robot side's odometry without drift: a robot at rest then reads exactly its start).
With the simulator in the console's process the console publishes that robot tree itself. And the
tf2_msgs built at install reads the TFMessage CDR the project builds with rosbags.
Random ROS_DOMAIN_ID, discovery on this machine only.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

rclpy = pytest.importorskip("rclpy")

from app.ros2.cdr import TF_TYPE, TYPESTORE, tf_message  # noqa: E402
from app.samples import TransformSample  # noqa: E402
from app.backends.compose import SimProvider  # noqa: E402
from app.session import open_session  # noqa: E402
from app.sim.camera import mount_transforms  # noqa: E402
from app.sim.scenario import load_scenario  # noqa: E402
from app.config import load_config  # noqa: E402
from pipeline.frames import pose2d  # noqa: E402
from tests.test_ros2 import ROOT, _session, _step_until, domain, free_udp_port, robots  # noqa: E402,F401

pytestmark = pytest.mark.slow

SCENARIO = "localization_single"
UGV = "robot_1"
NO_DRIFT = ("--set", "sim.ugv.odom_yaw_drift_deg_s=0")
CHAIN = [("map", f"{UGV}/odom"), (f"{UGV}/odom", f"{UGV}/base_footprint"),
         (f"{UGV}/base_footprint", f"{UGV}/base_link"), (f"{UGV}/base_link", f"{UGV}/base_scan")]
STATIC = {f"{UGV}/base_link", f"{UGV}/base_scan", "uav/camera_color_optical", "uav/camera_depth_optical"}

# no import of the project: the listener knows only ROS (tf2_ros's listener QoS, by value)
LISTENER = textwrap.dedent('''
    import json, sys, threading
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from tf2_msgs.msg import TFMessage

    rclpy.init()
    node = Node("test_tf_listener")
    heard, lock = {}, threading.Lock()

    def take(msg, static):
        with lock:
            for tf in msg.transforms:
                t, q = tf.transform.translation, tf.transform.rotation
                heard.setdefault(tf.child_frame_id, {})[tf.header.frame_id] = {
                    "static": static, "xyz": [t.x, t.y, t.z], "xyzw": [q.x, q.y, q.z, q.w],
                    "stamp": tf.header.stamp.sec + 1e-9 * tf.header.stamp.nanosec}

    node.create_subscription(TFMessage, "/tf", lambda m: take(m, False),
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    node.create_subscription(TFMessage, "/tf_static", lambda m: take(m, True),
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    threading.Thread(target=rclpy.spin, args=(node,), daemon=True).start()
    for _ in sys.stdin:  # each line asks for what was heard: child -> parent -> newest transform
        with lock:
            print(json.dumps(heard), flush=True)
''')


class TfListener:
    """The listener process; `heard()` is its newest transform of each (child, parent)."""

    def __init__(self):
        self.proc = subprocess.Popen([sys.executable, "-c", LISTENER], cwd=ROOT, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self._lock = threading.Lock()

    def heard(self) -> dict:
        with self._lock:
            assert self.proc.poll() is None, self.proc.stderr.read()
            self.proc.stdin.write("?\n")
            self.proc.stdin.flush()
            return json.loads(self.proc.stdout.readline())

    def close(self) -> None:
        self.proc.stdin.close()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def _matrix(tf: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(tf["xyzw"]).as_matrix()
    T[:3, 3] = tf["xyz"]
    return T


def _wait_for_chain(session, m, listener: TfListener) -> dict:
    """Step the mission (its ROS outputs after each step, as the runner feeds them) until the listener
    has map -> ... -> base_scan and every mount; what it heard then."""
    def chain_heard() -> bool:
        session.observe(m)
        heard = listener.heard()
        return all(parent in heard.get(child, {}) for parent, child in CHAIN) and STATIC <= set(heard)

    _step_until(m, chain_heard, timeout_s=120, what="map -> ... -> base_scan at the late listener")
    return listener.heard()


def _check_tree(heard: dict, config) -> dict[str, np.ndarray]:
    """One parent per frame, the mounts static and the simulator's, map -> uav/base_link the console's;
    the chain's transforms by child frame."""
    parents = {child: set(p) for child, p in heard.items()}
    assert all(len(p) == 1 for p in parents.values()), parents  # a tree: one parent per frame
    assert {c for c, p in heard.items() for tf in p.values() if tf["static"]} == STATIC
    assert set(heard["uav/base_link"]) == {"map"}  # the console's, from the vehicle's estimate
    T = {child: _matrix(heard[child][parent]) for parent, child in CHAIN}
    lidar = config.sim.ugv
    np.testing.assert_allclose(T[f"{UGV}/base_scan"], pose2d(lidar.lidar_x_m, 0.0, 0.0, z=lidar.lidar_height_m),
                               atol=1e-9)
    np.testing.assert_allclose(T[f"{UGV}/base_link"], np.eye(4), atol=1e-12)
    colour, depth = mount_transforms(config.camera)
    np.testing.assert_allclose(_matrix(heard["uav/camera_color_optical"]["uav/base_link"]), colour, atol=1e-9)
    np.testing.assert_allclose(_matrix(heard["uav/camera_depth_optical"]["uav/base_link"]), depth, atol=1e-9)
    return T


@pytest.mark.usefixtures("domain")
def test_a_late_tf_listener_gets_the_whole_chain_from_map_to_the_lidar_and_it_is_the_missions_estimate():
    port = free_udp_port()
    with robots(SCENARIO, port, extra=NO_DRIFT):
        s, session = _session(SCENARIO, port)
        m = session.mission
        listener = None
        try:
            m.launch_survey()
            _step_until(m, lambda: m.snapshot().phase != "survey", timeout_s=300, what="the survey")
            assert m.snapshot().phase == "map_initialised", m.snapshot().last_error
            listener = TfListener()  # joins now: the mounts reach it by transient local
            heard = _wait_for_chain(session, m, listener)
            # both publishers (the console's, the robot side's) with upstream Kilted's TFMessage type hash:
            # what a tf2 listener built from the real tf2_msgs matches
            tf_publishers = session.backend.ros.node.get_publishers_info_by_topic("/tf")
        finally:
            session.close()
            if listener is not None:
                listener.close()
    assert len(tf_publishers) == 2
    assert {(i.topic_type, str(i.topic_type_hash)) for i in tf_publishers} == {
        (TF_TYPE, TYPESTORE.hash_rihs01(TF_TYPE))}
    T = _check_tree(heard, load_config(None, s.site().config_overrides()))
    x, y, yaw = m.snapshot().ugv_estimate[UGV]
    T_map_base = T[f"{UGV}/odom"] @ T[f"{UGV}/base_footprint"]
    np.testing.assert_allclose(T_map_base, pose2d(x, y, yaw), atol=1e-6)
    truth = s.ugvs[0].pose
    assert np.hypot(x - truth[0], y - truth[1]) < 0.05  # and that estimate is where the robot is


@pytest.mark.usefixtures("domain")
def test_with_the_simulator_in_process_the_console_publishes_the_robots_tree_too():
    """No robot side speaks for the embedded simulator's robots (`ros2.publish`): the console publishes
    their odometry's transform (from the exploration on, when the mission reads it) and their mounts."""
    scenario = load_scenario(SCENARIO)
    config = load_config(None, scenario.site().config_overrides() + ["ros2.publish=true"])
    session = open_session(SimProvider(scenario), config)
    m = session.mission
    listener = TfListener()
    try:
        m.launch_survey()
        _step_until(m, lambda: m.snapshot().phase != "survey", timeout_s=300, what="the survey")
        assert m.snapshot().phase == "map_initialised", m.snapshot().last_error
        m.start_exploration()
        _check_tree(_wait_for_chain(session, m, listener), config)
    finally:
        session.close()
        listener.close()


def test_the_built_tf2_msgs_reads_the_tf_messages_the_recordings_and_outputs_build():
    """rosbags' tf2_msgs/TFMessage CDR (app/ros2/cdr.py, what /tf and /tf_static carry) read by the
    type support built at install, field by field."""
    from rclpy.serialization import deserialize_message
    from tf2_msgs.msg import TFMessage

    samples = [TransformSample(1.5, "map", f"{UGV}/odom", pose2d(0.5, 0.25, 0.3)),
               TransformSample(0.0, f"{UGV}/base_link", f"{UGV}/base_scan", pose2d(-0.02, 0.0, 0.0, z=0.17))]
    msg = deserialize_message(tf_message(samples), TFMessage)
    assert [(tf.header.frame_id, tf.child_frame_id) for tf in msg.transforms] == [(s.parent, s.child) for s in samples]
    assert (msg.transforms[0].header.stamp.sec, msg.transforms[0].header.stamp.nanosec) == (1, 500_000_000)
    for tf, s in zip(msg.transforms, samples):
        t, q = tf.transform.translation, tf.transform.rotation
        np.testing.assert_allclose(_matrix({"xyz": [t.x, t.y, t.z], "xyzw": [q.x, q.y, q.z, q.w]}), s.T, atol=1e-12)
