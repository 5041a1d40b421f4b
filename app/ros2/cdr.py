"""Samples (app/samples.py) as ROS 2 messages, CDR-serialized: the one ROS form of each sample, which
the rosbag2 spools (app/export/rosbag.py) and the live outputs publish as they are
(app/ros2/outputs.py: rclpy publishes serialized messages). Built with rosbags' typestore (ROS 2
Kilted types), so no ROS install is needed to record a bag; rclpy is not imported here.

Standard types, stamps in mission seconds: /tf (tf2_msgs/TFMessage), PoseSample with a covariance
as geometry_msgs/PoseWithCovarianceStamped (else PoseStamped), nav_msgs/Odometry,
sensor_msgs/PointCloud2 (float32 x y z), nav_msgs/OccupancyGrid (trinary -1 / 0 / 100, as
map_server loads the PGM export), sensor_msgs/LaserScan, nav_msgs/Path, rcl_interfaces/Log on
/rosout. Images, the arena and JSON topics have no ROS form here.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from rosbags.typesys import Stores, get_typestore

from app.samples import (CloudSample, GridSample, LogSample, OdometrySample, PathSample, PoseSample, Sample,
                         ScanSample, TransformSample, quaternion, ros_topic, topic_of)
from pipeline.frames import pose2d
from pipeline.occupancy import trinary

TYPESTORE = get_typestore(Stores.ROS2_KILTED)
T = TYPESTORE.types
TF_TYPE = "tf2_msgs/msg/TFMessage"
LOG_LEVEL = {"debug": 10, "info": 20, "warning": 30, "error": 40}  # rcl_interfaces/Log levels


@dataclass(frozen=True)
class RosMessage:
    """One sample as a ROS 2 message: `cdr` of type `msgtype` on `topic`, recorded at `t` [s]."""
    t: float
    topic: str
    msgtype: str
    cdr: bytes


def _time(t_s: float):
    ns = max(0, int(round(t_s * 1e9)))
    return T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _header(t_s: float, frame_id: str):
    return T["std_msgs/msg/Header"](stamp=_time(t_s), frame_id=frame_id)


def _orientation(M: np.ndarray):
    x, y, z, w = quaternion(M)
    return T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)


def _point(x: float, y: float, z: float):
    return T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z))


def _pose(M: np.ndarray):
    return T["geometry_msgs/msg/Pose"](position=_point(M[0, 3], M[1, 3], M[2, 3]), orientation=_orientation(M))


def _vector(x: float = 0.0, y: float = 0.0, z: float = 0.0):
    return T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))


def _transform_stamped(s: TransformSample):
    p = _pose(s.T)
    tf = T["geometry_msgs/msg/Transform"](translation=_vector(p.position.x, p.position.y, p.position.z),
                                          rotation=p.orientation)
    return T["geometry_msgs/msg/TransformStamped"](header=_header(s.t, s.parent), child_frame_id=s.child, transform=tf)


def tf_message(transforms: Iterable[TransformSample]) -> bytes:
    """Transforms as one serialized tf2_msgs/TFMessage: /tf_static must hold every static transform in
    its one latched message, as tf2's StaticTransformBroadcaster sends them."""
    return bytes(TYPESTORE.serialize_cdr(T[TF_TYPE](transforms=[_transform_stamped(s) for s in transforms]), TF_TYPE))


def _message(s: Sample):
    """(message type, message) of a sample, or None for one with no ROS form."""
    if isinstance(s, TransformSample):
        return TF_TYPE, T[TF_TYPE](transforms=[_transform_stamped(s)])
    if isinstance(s, PoseSample):
        header = _header(s.t if s.stamp is None else s.stamp, s.frame_id)
        if s.covariance is None:
            return "geometry_msgs/msg/PoseStamped", T["geometry_msgs/msg/PoseStamped"](header=header, pose=_pose(s.T))
        pwc = T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(s.T),
                                                        covariance=np.asarray(s.covariance, float).reshape(36))
        return ("geometry_msgs/msg/PoseWithCovarianceStamped",
                T["geometry_msgs/msg/PoseWithCovarianceStamped"](header=header, pose=pwc))
    if isinstance(s, OdometrySample):
        pose = T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(s.T), covariance=np.zeros(36))
        twist = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=_vector(x=s.v), angular=_vector(z=s.w)), covariance=np.zeros(36))
        return "nav_msgs/msg/Odometry", T["nav_msgs/msg/Odometry"](header=_header(s.stamp, s.frame_id),
                                                                   child_frame_id=s.child_frame_id, pose=pose, twist=twist)
    if isinstance(s, CloudSample):
        pts = np.ascontiguousarray(np.asarray(s.points, np.float32).reshape(-1, 3))
        field = T["sensor_msgs/msg/PointField"]
        fields = [field(name=n, offset=4 * i, datatype=field.FLOAT32, count=1) for i, n in enumerate("xyz")]
        return "sensor_msgs/msg/PointCloud2", T["sensor_msgs/msg/PointCloud2"](
            header=_header(s.t if s.stamp is None else s.stamp, s.frame_id), height=1, width=len(pts), fields=fields,
            is_bigendian=False, point_step=12, row_step=12 * len(pts), data=pts.view(np.uint8).ravel(), is_dense=True)
    if isinstance(s, GridSample):
        g, data = s.grid, np.asarray(s.data)
        info = T["nav_msgs/msg/MapMetaData"](map_load_time=_time(s.t), resolution=float(g.resolution),
                                             width=int(data.shape[1]), height=int(data.shape[0]),
                                             origin=_pose(pose2d(float(g.origin[0]), float(g.origin[1]), 0.0)))
        return "nav_msgs/msg/OccupancyGrid", T["nav_msgs/msg/OccupancyGrid"](
            header=_header(s.t, s.frame_id), info=info, data=trinary(data).ravel())
    if isinstance(s, ScanSample):
        ranges = np.asarray(s.ranges, np.float32)
        return "sensor_msgs/msg/LaserScan", T["sensor_msgs/msg/LaserScan"](
            header=_header(s.t if s.stamp is None else s.stamp, s.frame_id), angle_min=float(s.angle_min),
            angle_max=float(s.angle_min + s.angle_increment * max(len(ranges) - 1, 0)),
            angle_increment=float(s.angle_increment), time_increment=0.0, scan_time=0.0,
            range_min=float(s.range_min), range_max=float(s.range_max), ranges=ranges,
            intensities=np.zeros(0, np.float32))
    if isinstance(s, PathSample):
        header = _header(s.t, s.frame_id)
        pts = np.asarray(s.points, float)
        z = pts[:, 2] if pts.ndim == 2 and pts.shape[1] == 3 else np.zeros(len(pts))
        level = _orientation(np.eye(4))  # a path's poses have no heading: one orientation for them all
        pose, stamped = T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/PoseStamped"]
        poses = [stamped(header=header, pose=pose(position=_point(x, y, zz), orientation=level))
                 for (x, y), zz in zip(pts[:, :2], z)]
        return "nav_msgs/msg/Path", T["nav_msgs/msg/Path"](header=header, poses=poses)
    if isinstance(s, LogSample):
        return "rcl_interfaces/msg/Log", T["rcl_interfaces/msg/Log"](
            stamp=_time(s.t), level=LOG_LEVEL.get(s.level, 20), name=s.source, msg=s.message, file="", function="",
            line=0)
    return None


def ros_message(s: Sample) -> RosMessage | None:
    """The sample as a serialized ROS 2 message on its ROS topic, None when it has no ROS form."""
    made = _message(s)
    if made is None:
        return None
    msgtype, msg = made
    return RosMessage(s.t, ros_topic(topic_of(s)), msgtype, bytes(TYPESTORE.serialize_cdr(msg, msgtype)))
