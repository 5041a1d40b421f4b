"""RosUgv.stop against a robot in another process (plain rclpy): the backend sends no nav2 goal
(cmd_vel only), so its stop is zero velocity repeated until the robot's odometry shows it at rest.

The robot here misses the first zero commands after it drove (as a driver that acts only on a
fresh command, or a lossy bridge, would): a single zero leaves it driving; the repeated stop does not.
Random ROS_DOMAIN_ID, discovery on this machine only.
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
from app.ros2.backend import RosUgv, _Watched  # noqa: E402
from app.ros2.node import LATCHED_QOS, RosNode  # noqa: E402
from tests.console_server import wait_for  # noqa: E402
from tests.test_ros2 import domain  # noqa: E402,F401 - the random ROS_DOMAIN_ID fixture

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
MISSED_ZEROS = 3  # zero commands the robot misses after it drove

ROBOT = textwrap.dedent('''
    import json, sys
    import rclpy
    from rclpy.node import Node
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from std_msgs.msg import String
    from app.ros2.node import COMMAND_QOS, LATCHED_QOS, SENSOR_QOS

    MISSED = int(sys.argv[1])
    rclpy.init()
    node = Node("lossy_robot")
    state = {"v": 0.0, "w": 0.0, "zeros": 0, "missed": 0, "odom": 0}
    odom = node.create_publisher(Odometry, "/robot_1/odom", SENSOR_QOS)
    report = node.create_publisher(String, "/test/robot_state", LATCHED_QOS)

    def on_cmd(msg):
        v, w = msg.linear.x, msg.angular.z
        if v == 0.0 and w == 0.0:
            state["zeros"] += 1
            if state["v"] != 0.0 and state["missed"] < MISSED:
                state["missed"] += 1  # driving: this zero is missed
                return
        state["v"], state["w"] = v, w

    def tick():  # odometry at 20 Hz: the twist it drives with
        m = Odometry()
        m.header.stamp = node.get_clock().now().to_msg()
        m.header.frame_id, m.child_frame_id = "robot_1/odom", "robot_1/base_link"
        m.twist.twist.linear.x, m.twist.twist.angular.z = state["v"], state["w"]
        odom.publish(m)
        state["odom"] += 1
        report.publish(String(data=json.dumps(state)))

    node.create_subscription(Twist, "/robot_1/cmd_vel", on_cmd, COMMAND_QOS)
    node.create_timer(0.05, tick)
    rclpy.spin(node)
''')


@pytest.mark.usefixtures("domain")
def test_stop_repeats_zero_velocity_until_the_odometry_shows_the_robot_at_rest():
    robot = subprocess.Popen([sys.executable, "-c", ROBOT, str(MISSED_ZEROS)], env=os.environ.copy(), cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ros = RosNode("test_console")
    state: dict = {}
    ros.node.create_subscription(String, "/test/robot_state", lambda m: state.update(json.loads(m.data)), LATCHED_QOS)
    # the robot process may take a while to start on a loaded machine: its subscription is waited for
    ugv = RosUgv(ros, "robot_1", load_config(None, ["ros2.topic_timeout_s=120"]), _Watched(), time.monotonic)
    ugv.start()
    try:
        def driving() -> bool:
            ugv.cmd_vel(0.2, 0.0)  # again until the robot is discovered and drives
            return state.get("v") == 0.2 and any(o.v == 0.2 for o in ugv.poll().odometry)

        wait_for(driving, timeout_s=60, what="the robot process to drive at 0.2 m/s")
        ugv.stop()  # once: the robot misses the first zeros
        assert ugv.stop_pending
        wait_for(lambda: state.get("v") == 0.0 and state["missed"] == MISSED_ZEROS, timeout_s=30,
                 what="the robot at rest after missing the first zeros")
        assert state["zeros"] > MISSED_ZEROS and ugv.stops_repeated >= MISSED_ZEROS
        wait_for(lambda: not ugv.stop_pending, timeout_s=30, what="the odometry to acknowledge the stop")
        # acknowledged: the repetition ends (one in flight at most) while the odometry runs on
        zeros, odom = state["zeros"], state["odom"]
        wait_for(lambda: state["odom"] >= odom + 10, timeout_s=30, what="ten more odometry readings")
        assert state["zeros"] <= zeros + 1 and state["v"] == 0.0

        # a motion command after a stop ends the repetition: no repeated zero overrides it
        ugv.stop()
        ugv.cmd_vel(0.15, 0.0)
        wait_for(lambda: state.get("v") == 0.15, timeout_s=30, what="the robot to drive again")
        odom = state["odom"]
        wait_for(lambda: state["odom"] >= odom + 10, timeout_s=30, what="ten more odometry readings")
        assert state["v"] == 0.15 and not ugv.stop_pending
    finally:
        ros.close()
        robot.terminate()
        out, _ = robot.communicate(timeout=20)
        assert robot.returncode in (0, -15, 1), out[-2000:]
