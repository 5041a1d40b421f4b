"""cmd_vel in the type the robot subscribes with, read from the ROS graph: a TwistStamped robot
(nav2 Jazzy's TurtleBot3) written here with plain rclpy in another process is driven with stamped
commands on the mission clock; a robot nothing subscribes for, or one subscribed with another type,
is refused with the robot and topic named. Random ROS_DOMAIN_ID, discovery on this machine only.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from std_msgs.msg import String  # noqa: E402

from app.config import load_config  # noqa: E402
from app.ros2.backend import CommandTopicError, RosUgv, _Watched  # noqa: E402
from app.ros2.node import COMMAND_QOS, LATCHED_QOS, RosNode  # noqa: E402
from tests.console_server import wait_for  # noqa: E402
from tests.test_ros2 import domain  # noqa: E402,F401 - the random ROS_DOMAIN_ID fixture

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
MISSION_T0 = 1000.0  # the mission clock the commands must be stamped with: far from the wall clock's

# A TurtleBot3-style base as nav2 Jazzy drives it: TwistStamped on cmd_vel, reliable odometry at 20 Hz
# integrated from the last command, nothing of this project imported
ROBOT = textwrap.dedent('''
    import json, math
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy, DurabilityPolicy
    from geometry_msgs.msg import TwistStamped
    from nav_msgs.msg import Odometry
    from std_msgs.msg import String

    rclpy.init()
    node = Node("stamped_base", namespace="robot_1")
    state = {"x": 0.0, "v": 0.0, "w": 0.0, "commands": 0, "stamp": None, "frame_id": None}
    odom = node.create_publisher(Odometry, "odom", 10)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    report = node.create_publisher(String, "/test/robot_state", latched)

    def on_cmd(msg):
        state["v"], state["w"] = msg.twist.linear.x, msg.twist.angular.z
        state["commands"] += 1
        state["stamp"] = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        state["frame_id"] = msg.header.frame_id

    def tick():
        state["x"] += state["v"] * 0.05
        m = Odometry()
        m.header.stamp = node.get_clock().now().to_msg()
        m.header.frame_id, m.child_frame_id = "robot_1/odom", "robot_1/base_footprint"
        m.pose.pose.position.x = state["x"]
        m.pose.pose.orientation.w = 1.0
        m.twist.twist.linear.x, m.twist.twist.angular.z = state["v"], state["w"]
        odom.publish(m)
        report.publish(String(data=json.dumps(state)))

    node.create_subscription(TwistStamped, "cmd_vel", on_cmd, 10)
    node.create_timer(0.05, tick)
    rclpy.spin(node)
''')


def _ugv(ros: RosNode, *, wait_s: float, t0: float = MISSION_T0) -> RosUgv:
    start = time.monotonic()
    return RosUgv(ros, "robot_1", load_config(None, [f"ros2.topic_timeout_s={wait_s}"]), _Watched(),
                  lambda: t0 + time.monotonic() - start)


@pytest.mark.usefixtures("domain")
def test_a_twist_stamped_robot_in_another_process_is_driven_with_commands_stamped_on_the_mission_clock():
    robot = subprocess.Popen([sys.executable, "-c", ROBOT], env=os.environ.copy(), cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ros = RosNode("test_console")
    state: dict = {}
    ros.node.create_subscription(String, "/test/robot_state", lambda m: state.update(json.loads(m.data)), LATCHED_QOS)
    try:
        ugv = _ugv(ros, wait_s=120)  # waits for the robot's subscription: its type is read from the graph
        ugv.start()

        def driving() -> bool:
            ugv.cmd_vel(0.2, 0.0)  # again until the robot hears it
            return state.get("v") == 0.2

        wait_for(driving, timeout_s=60, what="the TwistStamped robot to take a command")
        wait_for(lambda: state["x"] > 0.05 and any(o.v == 0.2 for o in ugv.poll().odometry), timeout_s=60,
                 what="the robot to move, seen in its odometry")
        sent_at = ugv._now()
        assert MISSION_T0 <= state["stamp"] <= sent_at and state["frame_id"] == "robot_1/base_link"
        ugv.stop()
        wait_for(lambda: state.get("v") == 0.0, timeout_s=30, what="the robot to stop")
    finally:
        ros.close()
        robot.terminate()
        out, _ = robot.communicate(timeout=20)
        assert robot.returncode in (0, -15, 1), out[-2000:]


@pytest.mark.usefixtures("domain")
def test_a_robot_nothing_subscribes_for_or_of_another_type_is_refused_naming_robot_and_topic():
    ros = RosNode("test_console")
    other = RosNode("test_other_robot")
    try:
        ugv = _ugv(ros, wait_s=1.0)
        with pytest.raises(CommandTopicError, match=r"robot_1: nothing subscribes to /robot_1/cmd_vel after 1 s"):
            ugv.start()
        assert not ugv.started
        with pytest.raises(CommandTopicError, match="commanded before start"):
            ugv.cmd_vel(0.1, 0.0)
        other.node.create_subscription(String, "/robot_1/cmd_vel", lambda m: None, COMMAND_QOS)
        ugv = _ugv(ros, wait_s=60.0)
        with pytest.raises(CommandTopicError, match="/robot_1/cmd_vel is subscribed to as std_msgs/msg/String"):
            ugv.start()
    finally:
        other.close()
        ros.close()
