"""A TurtleBot3-style robot as someone else would write it, with plain rclpy and nothing of this
project: run as its own process by the cross-process tests (tests/test_ros2_external.py).

    python tests/ugv_node.py NAME X Y YAW_DEG ARENA_W ARENA_H [--ignore-commands] [--odom-scale K]

- `/NAME/cmd_vel` geometry_msgs/TwistStamped (nav2 Jazzy's TurtleBot3), reliable; with
  `--ignore-commands` it subscribes and hears every command but never moves (a driver that takes
  commands and does nothing with them);
- `/NAME/odom` nav_msgs/Odometry, reliable, at 20 Hz of `/clock`: the pose integrated from the last
  command in `NAME/odom` (its start pose, REP-105), the twist it drives at; with `--odom-scale K` its
  wheels measure K times the distance it drives (a wheel radius off, slip);
- `/NAME/ground_truth` nav_msgs/Odometry, reliable, with the odometry: where it truly is, in `map`
  (as a Gazebo ground-truth plugin gives it);
- `/NAME/scan` sensor_msgs/LaserScan at 5 Hz, an LDS-01 (0 .. 2 pi, 1 deg, 0.12 .. 3.5 m) ray cast
  against the arena's four walls from where it truly is, 0.0 for no return;
- `/test/robot_state` std_msgs/String (JSON, reliable and transient local): what it heard and did,
  for the test to compare the console's report with.
"""

import json
import math
import sys

import rclpy
from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan
from std_msgs.msg import String

MOUNT_X = -0.02  # [m] the LDS-01 behind base_link (the console's default ros2.base_scan_xyz_m)


def main() -> None:
    name = sys.argv[1]
    sx, sy, syaw = float(sys.argv[2]), float(sys.argv[3]), math.radians(float(sys.argv[4]))
    width, height = float(sys.argv[5]), float(sys.argv[6])
    ignore = "--ignore-commands" in sys.argv
    scale = float(sys.argv[sys.argv.index("--odom-scale") + 1]) if "--odom-scale" in sys.argv else 1.0
    rclpy.init()
    node = Node("tb3_base", namespace=name)
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    odom_pub = node.create_publisher(Odometry, "odom", reliable)
    truth_pub = node.create_publisher(Odometry, "ground_truth", reliable)
    scan_pub = node.create_publisher(LaserScan, "scan", QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT))
    state_pub = node.create_publisher(String, "/test/robot_state", latched)
    # x, y, yaw, path_m: where it truly is in its odom frame; odom_*: what its wheels say
    s = {"x": 0.0, "y": 0.0, "yaw": 0.0, "path_m": 0.0, "odom_x": 0.0, "odom_y": 0.0, "odom_path_m": 0.0,
         "v": 0.0, "w": 0.0, "commands": 0, "moving_commands": 0, "t": None, "next_scan": 0.0}

    def on_cmd(msg: TwistStamped) -> None:
        s["commands"] += 1
        if msg.twist.linear.x != 0.0 or msg.twist.angular.z != 0.0:
            s["moving_commands"] += 1
        if not ignore:
            s["v"], s["w"] = msg.twist.linear.x, msg.twist.angular.z

    def ranges(x: float, y: float, yaw: float) -> list[float]:
        out = []
        for k in range(360):
            a = yaw + math.radians(k)
            c, d = math.cos(a), math.sin(a)
            tx = (width - x) / c if c > 1e-12 else -x / c if c < -1e-12 else math.inf
            ty = (height - y) / d if d > 1e-12 else -y / d if d < -1e-12 else math.inf
            r = min(tx, ty)
            out.append(r if 0.12 <= r <= 3.5 else 0.0)  # the LDS-01's "no return"
        return out

    def on_clock(msg: Clock) -> None:
        t = msg.clock.sec + msg.clock.nanosec * 1e-9
        if s["t"] is not None and t - s["t"] < 0.05:
            return
        dt = 0.0 if s["t"] is None else t - s["t"]
        s["t"] = t
        ds, dyaw = s["v"] * dt, s["w"] * dt
        heading = s["yaw"] + dyaw / 2
        s["x"] += ds * math.cos(heading)
        s["y"] += ds * math.sin(heading)
        s["odom_x"] += scale * ds * math.cos(heading)
        s["odom_y"] += scale * ds * math.sin(heading)
        s["yaw"] += dyaw
        s["path_m"] += abs(ds)
        s["odom_path_m"] += scale * abs(ds)
        yaw = syaw + s["yaw"]
        bx = sx + s["x"] * math.cos(syaw) - s["y"] * math.sin(syaw)
        by = sy + s["x"] * math.sin(syaw) + s["y"] * math.cos(syaw)
        for pub, frame, x, y, th, v in ((odom_pub, f"{name}/odom", s["odom_x"], s["odom_y"], s["yaw"], scale * s["v"]),
                                        (truth_pub, "map", bx, by, yaw, s["v"])):
            m = Odometry()
            m.header.stamp = msg.clock
            m.header.frame_id, m.child_frame_id = frame, f"{name}/base_footprint"
            m.pose.pose.position.x, m.pose.pose.position.y = x, y
            m.pose.pose.orientation.z, m.pose.pose.orientation.w = math.sin(th / 2), math.cos(th / 2)
            m.twist.twist.linear.x, m.twist.twist.angular.z = v, s["w"]
            pub.publish(m)
        if t >= s["next_scan"]:  # from where it truly is
            s["next_scan"] = t + 0.2
            scan = LaserScan(angle_min=0.0, angle_max=math.radians(359.0), angle_increment=math.radians(1.0),
                             range_min=0.12, range_max=3.5)
            scan.header.stamp, scan.header.frame_id = msg.clock, f"{name}/base_scan"
            scan.ranges = ranges(bx + MOUNT_X * math.cos(yaw), by + MOUNT_X * math.sin(yaw), yaw)
            scan_pub.publish(scan)
        state_pub.publish(String(data=json.dumps({k: v for k, v in s.items() if k != "next_scan"})))

    node.create_subscription(TwistStamped, "cmd_vel", on_cmd, reliable)
    node.create_subscription(Clock, "/clock", on_clock, QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
    rclpy.spin(node)


if __name__ == "__main__":
    main()
