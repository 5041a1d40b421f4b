"""The mission as typed samples: what the one sampler (app/export/sampler.py) takes from a running
mission and every recording format is made of.

A sample is stamped `t`, the mission time [s] it was taken at, and names its topic as the
recording (MCAP, live Foxglove) has it; the ROS sinks (rosbag2, live ROS 2 topics) publish it under
its ROS name (:func:`ros_topic`). The sinks: app/export/mcap_sink.py (foxglove-sdk's protobuf
messages, to a file and to the live Foxglove server), app/export/rosbag.py and app/ros2/outputs.py
(both through app/ros2/cdr.py's one ROS 2 message of each sample).

This module sits low in the layers (tests/test_architecture.py), below app/ros2, so that the ROS
side can take samples without importing the exporters.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Union

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.frames import GridMap


@dataclass(frozen=True)
class TransformSample:
    """`T_parent_child` (4x4) at time `t` [s]; on /tf (foxglove.FrameTransform, tf2_msgs/TFMessage)."""
    t: float
    parent: str
    child: str
    T: np.ndarray


@dataclass(frozen=True)
class PoseSample:
    """A pose (4x4, in `frame_id`) of a vehicle or estimate on `topic`, with its 6x6 covariance
    (x, y, z, roll, pitch, yaw) when it has one; `stamp` [s]: when its data was taken, if not at `t`."""
    t: float
    topic: str
    frame_id: str
    T: np.ndarray
    covariance: np.ndarray | None = None
    stamp: float | None = None


@dataclass(frozen=True)
class OdometrySample:
    """A UGV's wheel odometry: `T` (4x4) of `child_frame_id` in `frame_id`, `v` [m/s], `w` [rad/s]
    taken at `stamp` [s] (foxglove.Odometry, nav_msgs/Odometry)."""
    t: float
    topic: str
    frame_id: str
    child_frame_id: str
    T: np.ndarray
    v: float
    w: float
    stamp: float


@dataclass(frozen=True)
class CloudSample:
    """Points (N, 3) [m] in `frame_id` on `topic` (foxglove.PointCloud, sensor_msgs/PointCloud2);
    `stamp` [s]: the capture time of the newest data in it, if not `t`."""
    t: float
    topic: str
    frame_id: str
    points: np.ndarray
    rgba: tuple[int, int, int, int] | None = None
    stamp: float | None = None


@dataclass(frozen=True)
class GridSample:
    """A nav_msgs occupancy grid (H, W) int8 with its geometry (foxglove.Grid, nav_msgs/OccupancyGrid)."""
    t: float
    topic: str
    frame_id: str
    grid: GridMap
    data: np.ndarray


@dataclass(frozen=True)
class LogSample:
    """A mission event (level info | warning | error) on /events (foxglove.Log; /rosout as rcl_interfaces/Log)."""
    t: float
    level: str
    source: str
    message: str


@dataclass(frozen=True)
class ImageSample:
    """A camera image (H, W) grey or (H, W, 3) BGR uint8 (foxglove.CompressedImage); compressed
    (`format` jpeg or png) only when it is written."""
    t: float
    topic: str
    frame_id: str
    image: np.ndarray
    format: str = "jpeg"
    quality: int = 80  # JPEG quality [1, 100]


@dataclass(frozen=True)
class ScanSample:
    """A planar scan: `ranges` (B,) [m] from `angle_min` by `angle_increment` [rad] in `frame_id`,
    no return as inf or nan (foxglove.LaserScan, sensor_msgs/LaserScan); `stamp` [s] its capture."""
    t: float
    topic: str
    frame_id: str
    ranges: np.ndarray
    angle_min: float
    angle_increment: float
    range_min: float = 0.0
    range_max: float = float("inf")
    stamp: float | None = None


@dataclass(frozen=True)
class PathSample:
    """A path (N, 2) or (N, 3) [m] in `frame_id` (the UAV's flown path, a UGV's plan), as
    foxglove.PosesInFrame and nav_msgs/Path."""
    t: float
    topic: str
    frame_id: str
    points: np.ndarray


@dataclass(frozen=True)
class ArenaSample:
    """The site's survey area `area` (x, y) [m] from the origin of `frame_id`, as a foxglove.SceneUpdate:
    the floor and a low boundary outline. What the mission knows, never the true walls or obstacles."""
    t: float
    topic: str
    frame_id: str
    area: tuple[float, float]


@dataclass(frozen=True)
class JsonSample:
    """A JSON `message` on `topic` under its own JSON `schema` (whose "title" names it in the MCAP):
    topics no foxglove message fits, e.g. the console's status (app/export/console_topics.py)."""
    t: float
    topic: str
    schema: dict
    message: dict


Sample = Union[TransformSample, PoseSample, OdometrySample, CloudSample, GridSample, LogSample, JsonSample,
               ImageSample, ScanSample, PathSample, ArenaSample]
SAMPLE_TYPES = Sample.__args__  # type: ignore[attr-defined]

TF_TOPIC, EVENTS_TOPIC = "/tf", "/events"
OBSTACLES_TOPIC, MAP_TOPIC, FRONTIERS_TOPIC = "/obstacles", "/map", "/frontiers"
# the recording's names that ROS tools know otherwise: nav2 and RViz take /NAME/initialpose, and
# the console has always published its cloud as /uav/obstacles
ROS_NAMES = {OBSTACLES_TOPIC: "/uav/obstacles", EVENTS_TOPIC: "/rosout"}
INITIAL_POSE = "/initial_pose"
UAV_POSE = "/uav_pose"  # a watch fix of a UGV (geometry_msgs/PoseWithCovarianceStamped), for its own localization


ROTATIONS_KEPT = 256  # quaternions remembered: the /tf frames and poses of a few steps, every sink's


@lru_cache(maxsize=ROTATIONS_KEPT)
def _quaternion(rotation: bytes) -> tuple[float, float, float, float]:
    x, y, z, w = Rotation.from_matrix(np.frombuffer(rotation, dtype=float).reshape(3, 3)).as_quat()
    return float(x), float(y), float(z), float(w)


def quaternion(T: np.ndarray) -> tuple[float, float, float, float]:
    """The rotation of a 4x4 transform as a unit quaternion (x, y, z, w), scalar last as Foxglove and
    ROS have it. Every sink converts the same transforms of a step (the MCAP recording, the rosbag2,
    the live outputs: one sample each) and most frames keep their attitude from one step to the
    next, so a conversion is remembered by the rotation's bytes: scipy's costs tens of microseconds a
    matrix (its checks), which the console's recordings paid hundreds of times per simulated second."""
    return _quaternion(np.ascontiguousarray(np.asarray(T, dtype=float)[:3, :3]).tobytes())


def topic_of(s: Sample) -> str:
    """The topic a sample is recorded on."""
    if isinstance(s, TransformSample):
        return TF_TOPIC
    if isinstance(s, LogSample):
        return EVENTS_TOPIC
    return s.topic


def ros_topic(topic: str) -> str:
    """A recording topic's ROS 2 name."""
    if topic.endswith(INITIAL_POSE):
        return topic[:-len(INITIAL_POSE)] + "/initialpose"
    return ROS_NAMES.get(topic, topic)
