"""What the console publishes for ROS tools and nav2, from the mission's own estimates: a sink of the
one sampler (app/export/sampler.py), at the `[recording]` rates of mission time, each sample
published in its one ROS 2 form (app/ros2/cdr.py, serialized: rclpy publishes it as it is):

- `/map` (nav_msgs/OccupancyGrid, frame `map`, -1/0/100), when the merged map changed;
- `/uav/obstacles` (sensor_msgs/PointCloud2, float32 x y z, frame `map`), when the fused cloud
  changes, stamped with the capture time of the newest depth frame in it: the obstacles in 3D as
  the UAV saw them, holes below z = 0 (RViz, recordings);
- `/uav/obstacles/marking` (the same cloud, every point at z = MARKING_Z_M), for a nav2 obstacle
  layer (README, "nav2"): the layer marks only points between its min_obstacle_height (0.0 by
  default) and max_obstacle_height, so the holes' points below 0, and the tops of short obstacles
  on a floor that dips below 0, would never mark;
- `/<name>/initialpose` (geometry_msgs/PoseWithCovarianceStamped, frame `map`, the estimator's
  covariance over x, y, yaw), when the estimate changes;
- `/<name>/uav_pose` (the same type, frame `map`, stamped at the frame's capture) with `uav.watch`:
  each fix of the UGV the fleet accepted from the watching UAV, with its covariance, for a robot's
  own robot_localization or AMCL (once, not published again: a late fix would pull it back);
- `/uav/markers` (visualization_msgs/MarkerArray: UGV estimates and their names, frontiers,
  planned paths), when one of them changed, at most every MARKERS_PERIOD_S.
- `/tf` (tf2_msgs/TFMessage, tf2's QoS) with the transforms the console's localization owns (REP-105):
  `map -> <name>/odom` for each UGV (its estimated pose composed with the inverse of the wheel
  odometry it corrects, as AMCL publishes it) and `map -> uav/base_link` (the vehicle's estimate), at
  the pose rate; the robots publish the rest of the tree (`<name>/odom -> <name>/base_footprint` and
  the mounts on /tf_static, app/sim/robots.py for the simulated ones, their drivers on real robots).
  With the simulator in this process (`robots_tf`) nobody else speaks for its robots: the console then
  also publishes their tree as app/sim/robots.py does, `<name>/odom -> <name>/base_footprint` from the
  wheel odometry the mission reads (from the exploration on: before it the mission reads none), and
  the mounts on `/tf_static` (transient local, every mount in its one message, as tf2's static
  broadcaster sends them).

Maps and poses are reliable and transient local (a late RViz or costmap gets the last one). The
obstacle clouds are also published again every REPUBLISH_PERIOD_S while nothing new comes, stamped
with the time of that publication: nav2's obstacle layer subscribes volatile, and a volatile
subscriber that joins after the survey gets no history; and it looks up TF at the cloud's stamp
(the cloud into its global frame, its `sensor_frame` for the range origin), which TF keeps for
about 10 s only. The points are in `map`, a fixed frame: the stamp says when they hold, and they
still do. The initial poses are published again too, restamped the same way, but only until the
exploration drives their robot (its first odometry sample): AMCL takes every message on
initialpose as a reset of its filter, harmless while the robot stands where the pose says, and
one published again while it drives would throw its localization back to the start.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import OccupancyGrid
from sensor_msgs.msg import PointCloud2
from tf2_msgs.msg import TFMessage  # built at install from the rosidl generators (ros_msgs/tf2_msgs)
from visualization_msgs.msg import MarkerArray

from app.ros2 import convert
from app.ros2.cdr import ros_message, tf_message
from app.ros2.node import LATCHED_QOS, TF_QOS, TF_STATIC_QOS, RosNode
from app.samples import (FRONTIERS_TOPIC, INITIAL_POSE, MAP_TOPIC, OBSTACLES_TOPIC, TF_TOPIC, CloudSample,
                         OdometrySample, PathSample, PoseSample, Sample, TransformSample, UAV_POSE, ros_topic)
from pipeline.frames import yaw_of

MARKERS_PERIOD_S = 1.0  # [s of mission time]
REPUBLISH_PERIOD_S = 2.0  # [s of mission time] the last obstacle clouds again, for volatile late subscribers
MARKING_TOPIC = "/uav/obstacles/marking"
# [m] the height every marking point is published at: inside nav2's marking band with the defaults
# (min_obstacle_height 0.0, max_obstacle_height 2.0 as nav2_params.yaml has it), 2.5 cm clear of
# its 0.0 floor so that a map -> odom transform's rounding cannot push a point under it, and the
# middle of the default voxel layer's lowest voxel (origin_z 0.0, z_resolution 0.05): one column
# marked per obstacle cell, whatever the obstacle's height or depth
MARKING_Z_M = 0.025


def marking_sample(s: CloudSample) -> CloudSample:
    """The obstacle cloud `s` as a nav2 obstacle layer marks it: the same points, each at MARKING_Z_M."""
    points = np.array(s.points, np.float32).reshape(-1, 3)
    points[:, 2] = MARKING_Z_M
    return dataclasses.replace(s, topic=MARKING_TOPIC, points=points)


class RosOutputs:
    """`add` is the sampler's sink (called from the mission's stepping thread). `robots_tf`: the robots
    are simulated in this process, and their own TF is published here too (the module's docstring)."""

    def __init__(self, ros: RosNode, ugv_names: list[str], *, robots_tf: bool = False):
        node = ros.node
        self._publishers = {topic: node.create_publisher(msg_type, topic, LATCHED_QOS)
                            for topic, msg_type in ((ros_topic(MAP_TOPIC), OccupancyGrid),
                                                    (ros_topic(OBSTACLES_TOPIC), PointCloud2),
                                                    (MARKING_TOPIC, PointCloud2))}
        for n in ugv_names:
            for pose in (INITIAL_POSE, UAV_POSE):
                topic = ros_topic(f"/{n}{pose}")
                self._publishers[topic] = node.create_publisher(PoseWithCovarianceStamped, topic, LATCHED_QOS)
        self._markers = node.create_publisher(MarkerArray, "/uav/markers", LATCHED_QOS)
        self._marker_ids = {n: i for i, n in enumerate(ugv_names)}  # one id per UGV: RViz replaces its markers
        self._tf = node.create_publisher(TFMessage, TF_TOPIC, TF_QOS)
        self._tf_static = node.create_publisher(TFMessage, "/tf_static", TF_STATIC_QOS) if robots_tf else None
        # child frame -> its mount; base_footprint -> base_link: the same point (base_link is on the floor)
        self._mounts = {f"{n}/base_link": TransformSample(0.0, f"{n}/base_footprint", f"{n}/base_link", np.eye(4))
                        for n in ugv_names}
        self._ugvs: dict[str, tuple[float, float, float]] = {}
        self._plans: dict[str, np.ndarray] = {}
        self._frontiers = np.zeros((0, 2))
        self._markers_changed = False
        self._next_markers = -np.inf
        self._clouds: list[CloudSample] = []  # the last obstacle cloud in each form, published again
        self._initial: dict[str, PoseSample] = {}  # UGV -> its last initial pose, published again until it drives
        self._next_republish = -np.inf

    def add(self, s: Sample) -> None:
        self._markers_from(s)
        self._tf_from(s)
        if isinstance(s, PoseSample) and s.topic.endswith(INITIAL_POSE):
            self._initial[s.topic.strip("/").split("/")[0]] = s
        elif isinstance(s, OdometrySample):  # the mission reads a UGV's odometry once it drives it
            self._initial.pop(s.topic.strip("/").split("/")[0], None)
        if isinstance(s, CloudSample) and s.topic == OBSTACLES_TOPIC:
            self._clouds = [s, marking_sample(s)]
            for cloud in self._clouds:
                self._publish(cloud)
            self._next_republish = s.t + REPUBLISH_PERIOD_S
        else:
            self._publish(s)
        if s.t >= self._next_republish:
            self._next_republish = s.t + REPUBLISH_PERIOD_S
            for again in (*self._clouds, *self._initial.values()):
                self._publish(dataclasses.replace(again, t=s.t, stamp=s.t))
        if self._markers_changed and s.t >= self._next_markers:
            self._next_markers, self._markers_changed = s.t + MARKERS_PERIOD_S, False
            self._markers.publish(convert.markers_msg(s.t, ids=self._marker_ids, ugvs=self._ugvs,
                                                      frontiers=self._frontiers, paths=self._plans))

    def _publish(self, s: Sample) -> None:
        """`s` on its ROS topic, if it is one this publishes."""
        publisher = self._publishers.get(ros_topic(getattr(s, "topic", "")))
        if publisher is None:
            return
        m = ros_message(s)
        if m is not None:
            publisher.publish(m.cdr)

    def _tf_from(self, s: Sample) -> None:
        if isinstance(s, TransformSample) and s.parent == "map":
            if s.child.endswith("/odom") or s.child == "uav/base_link":  # the localization's, not the replay's
                self._tf.publish(ros_message(s).cdr)
        elif self._tf_static is None:
            return
        elif isinstance(s, TransformSample):  # a mount, sampled when it changes
            self._mounts[s.child] = s
            self._tf_static.publish(tf_message(self._mounts.values()))
        elif isinstance(s, OdometrySample):
            self._tf.publish(tf_message([TransformSample(s.stamp, s.frame_id, s.child_frame_id, s.T)]))

    def _markers_from(self, s: Sample) -> None:
        """Keep what the markers draw: the estimates, the frontiers and the plans."""
        if isinstance(s, PoseSample) and s.topic.endswith(INITIAL_POSE):
            self._ugvs[s.topic.strip("/").split("/")[0]] = (float(s.T[0, 3]), float(s.T[1, 3]), yaw_of(s.T))
        elif isinstance(s, CloudSample) and s.topic == FRONTIERS_TOPIC:
            self._frontiers = np.asarray(s.points)[:, :2]
        elif isinstance(s, PathSample) and s.topic.endswith("/plan"):
            self._plans[s.topic.strip("/").split("/")[0]] = np.asarray(s.points)[:, :2]
        else:
            return
        self._markers_changed = True
