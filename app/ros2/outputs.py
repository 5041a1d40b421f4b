"""What the console publishes for ROS tools and nav2, from the mission's own estimates:

- `/map` (nav_msgs/OccupancyGrid, frame `map`, -1/0/100), at each merge;
- `/uav/obstacles` (sensor_msgs/PointCloud2, float32 x y z, frame `map`), when the fused cloud
  changes, stamped with the capture time of the newest depth frame in it: a nav2 costmap takes it
  as an observation source (`data_type: PointCloud2, marking: true, clearing: false`);
- `/<name>/initialpose` (geometry_msgs/PoseWithCovarianceStamped, frame `map`, the estimator's
  covariance over x, y, yaw), when the estimate changes;
- `/uav/markers` (visualization_msgs/MarkerArray: UGV estimates, frontiers, planned paths), 1 Hz.

Maps and poses are reliable and transient local (a late RViz or costmap gets the last one).
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import OccupancyGrid
from sensor_msgs.msg import PointCloud2
from visualization_msgs.msg import MarkerArray

from app.ros2 import convert
from app.ros2.node import LATCHED_QOS, RosNode
from pipeline.frames import planar_covariance_6x6

MARKERS_PERIOD_S = 1.0  # [s of mission time]


class ObservedMission(Protocol):
    """What these publishers read of the mission (app.mission.mission.Mission is one); declared
    here because app/ros2 sits below the mission in the layers (tests/test_architecture.py)."""

    t: float
    fleet: Any  # its map_version
    obstacle_version: int
    last_segmentation: Any  # its stamp_s

    def merged_map(self) -> Any: ...

    def obstacle_cloud(self) -> np.ndarray: ...

    def ugv_estimate_details(self) -> dict: ...

    def snapshot(self) -> dict: ...


class RosOutputs:
    def __init__(self, ros: RosNode, ugv_names: list[str]):
        node = ros.node
        self._map = node.create_publisher(OccupancyGrid, "/map", LATCHED_QOS)
        self._cloud = node.create_publisher(PointCloud2, "/uav/obstacles", LATCHED_QOS)
        self._markers = node.create_publisher(MarkerArray, "/uav/markers", LATCHED_QOS)
        self._initial = {n: node.create_publisher(PoseWithCovarianceStamped, f"/{n}/initialpose", LATCHED_QOS)
                         for n in ugv_names}
        self._sent: dict[str, object] = {}
        self._next_markers = 0.0

    def _changed(self, key: str, value) -> bool:
        if self._sent.get(key) == value:
            return False
        self._sent[key] = value
        return True

    def observe(self, mission: ObservedMission) -> None:
        """After a mission step: publish what changed."""
        t = mission.t
        merged = mission.merged_map()
        if merged is not None and self._changed("map", mission.fleet.map_version):
            self._map.publish(convert.occupancy_grid_msg(*merged, t))
        if self._changed("cloud", mission.obstacle_version):
            stamp = t if mission.last_segmentation is None else mission.last_segmentation.stamp_s
            self._cloud.publish(convert.cloud_msg(mission.obstacle_cloud(), stamp))
        for name, est in mission.ugv_estimate_details().items():
            if name in self._initial and self._changed(f"initial/{name}", (est.x, est.y, est.yaw, est.readings)):
                cov = planar_covariance_6x6(est.covariance)
                self._initial[name].publish(convert.initial_pose_msg(est.x, est.y, est.yaw, cov, est.last_stamp_s))
        if t >= self._next_markers:
            self._next_markers = t + MARKERS_PERIOD_S
            snap = mission.snapshot()
            self._markers.publish(convert.markers_msg(t, ugvs=snap["ugv_estimate"], frontiers=snap["frontiers"],
                                                      paths=snap["paths"]))
