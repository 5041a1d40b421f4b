"""One rclpy context and node spun in its own thread, with the QoS the topics need.

Sensor topics are best effort (as the TurtleBot3 and realsense-ros drivers publish them), maps and
initial poses reliable and transient local (a late subscriber such as RViz or a nav2 costmap still
gets the last one). Each `RosNode` has its own context on `ROS_DOMAIN_ID` (config `ros2.domain_id`,
else the environment's), so a test can run several on separate domains.

Fast DDS is given the project's profile (app/ros2/fastdds.xml: a shared-memory segment that holds
full-size camera frames) before the first participant is created, unless the environment names a
profile file of its own (FASTDDS_DEFAULT_PROFILES_FILE, or the deprecated FASTRTPS_ one).
"""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path

import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
# re-exported (rclpy exports the binding's error class there): the robot side and the backend
# catch a refused DDS write without touching rclpy themselves
from rclpy.subscription import RCLError  # noqa: F401

log = logging.getLogger(__name__)

SENSOR_QOS = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST, depth=10)
COMMAND_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=10)
# rclcpp::ClockQoS: the newest time only, never a reliable backlog that blocks the publisher
CLOCK_QOS = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST, depth=1)
LATCHED_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=1,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# tf2's own: DynamicBroadcasterQoS on /tf, StaticBroadcasterQoS on /tf_static (a late listener gets the mounts)
TF_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=100)
TF_STATIC_QOS = LATCHED_QOS


FASTDDS_PROFILE = Path(__file__).with_name("fastdds.xml")
PROFILE_VARIABLES = ("FASTDDS_DEFAULT_PROFILES_FILE", "FASTRTPS_DEFAULT_PROFILES_FILE")


def use_project_dds_profile() -> None:
    """Point Fast DDS at FASTDDS_PROFILE unless the user chose a profile file.
    Fast DDS reads the variable once per process, when its first participant is created: this runs
    before every `rclpy.init` here, and a child process inherits the variable."""
    if not any(v in os.environ for v in PROFILE_VARIABLES):
        os.environ["FASTDDS_DEFAULT_PROFILES_FILE"] = str(FASTDDS_PROFILE)


def domain_id(configured: int) -> int:
    """`ros2.domain_id`, or the environment's ROS_DOMAIN_ID when it is -1 (ROS's default 0 without one)."""
    if configured >= 0:
        return configured
    return int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)


class RosNode:
    """A node on its own context, spun by a daemon thread until `close()`."""

    def __init__(self, name: str, *, domain: int = -1):
        use_project_dds_profile()
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id(domain))
        self.node = Node(name, context=self.context)
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name=f"ros-{name}", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self._executor.spin()
        except (ExternalShutdownException, rclpy.executors.ShutdownException):
            pass
        except Exception:  # a callback that raises must be seen, not end the robots silently
            log.exception("ROS 2 executor stopped")

    def topic_types(self) -> dict[str, list[str]]:
        """Every topic the graph knows, with its types ('sensor_msgs/msg/LaserScan')."""
        return dict(self.node.get_topic_names_and_types())

    def close(self) -> None:
        if not self.context.ok():
            return
        self._executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
        self._thread.join(timeout=2.0)
