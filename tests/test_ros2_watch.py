"""The watch's accepted fixes on ROS 2 (issue 24): `/<name>/uav_pose`, a
geometry_msgs/PoseWithCovarianceStamped in `map` stamped at the frame's capture, as a robot's own
robot_localization or AMCL takes it; heard by a plain rclpy subscriber in another process."""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from app.export.sampler import Reading, Sampler  # noqa: E402
from app.ros2.node import RosNode  # noqa: E402
from app.ros2.outputs import RosOutputs  # noqa: E402
from pipeline.pose_fusion import PoseFix  # noqa: E402
from tests.test_ros2 import domain  # noqa: E402,F401  (each test its own ROS_DOMAIN_ID)

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow

SUBSCRIBER = textwrap.dedent('''
    import json, math, rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    rclpy.init()
    node = rclpy.create_node("uav_pose_listener")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    def got(m):
        p, q = m.pose.pose.position, m.pose.pose.orientation
        print(json.dumps({"frame_id": m.header.frame_id, "stamp": m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec,
                          "x": p.x, "y": p.y, "yaw": 2 * math.atan2(q.z, q.w), "covariance": list(m.pose.covariance)}),
              flush=True)
    node.create_subscription(PoseWithCovarianceStamped, "/robot_1/uav_pose", got, qos)
    print(json.dumps({"subscribed": True}), flush=True)
    rclpy.spin(node)
''')


def _reading(t: float, fixes: dict) -> Reading:
    return Reading(t, {"T_map_uav": np.eye(4), "obstacle_cloud": np.zeros((0, 3)), "obstacle_version": 0,
                       "uav_fixes": fixes})


@pytest.mark.usefixtures("domain")
def test_each_accepted_fix_reaches_a_subscriber_in_another_process_stamped_at_capture():
    ros = RosNode("test_watch_outputs")
    outputs = RosOutputs(ros, ["robot_1"])
    sampler = Sampler(sink=outputs.add, images=None)
    proc = subprocess.Popen([sys.executable, "-c", SUBSCRIBER], cwd=ROOT, env=os.environ.copy(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    try:
        assert json.loads(lines.get(timeout=120)) == {"subscribed": True}
        cov = np.diag([4e-4, 9e-4, 1e-3])
        first = PoseFix(41.25, 1.5, 0.75, 0.4, cov)
        sampler.add(_reading(42.0, {"robot_1": (1, first)}))
        got = json.loads(lines.get(timeout=120))
        assert got["frame_id"] == "map" and got["stamp"] == pytest.approx(41.25, abs=1e-6)
        assert (got["x"], got["y"]) == (pytest.approx(1.5), pytest.approx(0.75))
        assert got["yaw"] == pytest.approx(0.4, abs=1e-6)
        c = np.array(got["covariance"]).reshape(6, 6)
        assert (c[0, 0], c[1, 1], c[5, 5]) == (pytest.approx(4e-4), pytest.approx(9e-4), pytest.approx(1e-3))
        # the same fix sampled again is not published again; the next accepted one is
        sampler.add(_reading(43.0, {"robot_1": (1, first)}))
        sampler.add(_reading(44.0, {"robot_1": (2, PoseFix(43.5, 1.6, 0.8, 0.5, cov))}))
        again = json.loads(lines.get(timeout=120))
        assert again["stamp"] == pytest.approx(43.5, abs=1e-6) and again["x"] == pytest.approx(1.6)
        time.sleep(1.0)  # room for a wrong republication to arrive
        assert lines.empty()
    finally:
        proc.kill()
        proc.communicate(timeout=30)
        ros.close()
