"""The mission recorded as a rosbag2 (MCAP storage, CDR), for `ros2 bag info/play`, RViz and Foxglove.

Topics, standard types, all in `map` unless said:
- /map (nav_msgs/OccupancyGrid, trinary as the live /map), /uav/obstacles (sensor_msgs/PointCloud2,
  float32 x y z): when they change, at most `grid_hz` / `cloud_hz` per second of mission time;
- /NAME/initialpose (geometry_msgs/PoseWithCovarianceStamped) when the UAV's estimate changes;
- /NAME/odom (nav_msgs/Odometry, NAME/odom -> NAME/base_link): the wheel odometry, `pose_hz`;
- /tf (tf2_msgs/TFMessage): map -> uav/base_link (the vehicle's estimate), map -> NAME/odom (the
  UAV's initial pose), NAME/odom -> NAME/base_link (scan matched), `pose_hz`;
- /rosout (rcl_interfaces/Log): every mission event;
- /NAME/scan (sensor_msgs/LaserScan in NAME/base_scan, with NAME/base_link -> NAME/base_scan on
  /tf) at most `scan_hz`, and /NAME/plan (nav_msgs/Path, the exploration's plan) when it changes, at
  most `path_hz`, during the exploration.

Messages are serialized when they are recorded (rosbags' typestore, no ROS install needed) and
appended to a spool file on disk at the rates above, so memory stays flat however long the mission
(held in memory, the bag grew a survey of the 100 x 100 m arena by about 10 MB per mission minute:
its obstacle cloud, resent whole at each change); the spool stops at the recording's caps on size
and duration, as the MCAP recording does. `zip_bytes()` writes the bag directory from the spool
and returns it zipped.
"""

from __future__ import annotations

import io
import math
import os
import struct
import tempfile
import threading
import zipfile
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from app.mission.mission import Mission
from pipeline.frames import planar_covariance_6x6, pose2d
from pipeline.occupancy import trinary

TYPESTORE = get_typestore(Stores.ROS2_KILTED)
T = TYPESTORE.types
LOG_LEVEL = {"debug": 10, "info": 20, "warning": 30, "error": 40}
TOPIC_TYPES = {"/map": "nav_msgs/msg/OccupancyGrid", "/uav/obstacles": "sensor_msgs/msg/PointCloud2",
               "/tf": "tf2_msgs/msg/TFMessage", "/rosout": "rcl_interfaces/msg/Log"}


def _time(t_s: float):
    ns = max(0, int(round(t_s * 1e9)))
    return T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _header(t_s: float, frame_id: str):
    return T["std_msgs/msg/Header"](stamp=_time(t_s), frame_id=frame_id)


def _pose(M: np.ndarray):
    x, y, z, w = Rotation.from_matrix(M[:3, :3]).as_quat()
    return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(M[0, 3]), y=float(M[1, 3]),
                                                                           z=float(M[2, 3])),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=float(x), y=float(y),
                                                                                     z=float(z), w=float(w)))


def _transform(t_s: float, parent: str, child: str, M: np.ndarray):
    p = _pose(M)
    tf = T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=p.position.x, y=p.position.y,
                                                                                    z=p.position.z),
                                          rotation=p.orientation)
    return T["geometry_msgs/msg/TransformStamped"](header=_header(t_s, parent), child_frame_id=child, transform=tf)


def _twist(v: float, w: float):
    vec = T["geometry_msgs/msg/Vector3"]
    return T["geometry_msgs/msg/Twist"](linear=vec(x=float(v), y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=float(w)))


_ENTRY = struct.Struct("<qHI")  # a spooled message's head: time [ns], topic length, CDR length


class RosbagRecorder:
    """Records one mission (observe after each step); `zip_bytes()` any time, from any thread.

    At most `max_bytes` of spooled messages and `max_duration_s` of mission time from the first
    (then `full`, and nothing more is recorded); `close()` deletes the spool."""

    def __init__(self, *, pose_hz: float = 10.0, cloud_hz: float = 1.0, grid_hz: float = 1.0, scan_hz: float = 1.0,
                 path_hz: float = 0.5, max_bytes: float = math.inf, max_duration_s: float = math.inf):
        self._period = {"pose": 1.0 / pose_hz, "cloud": 1.0 / cloud_hz, "grid": 1.0 / grid_hz,
                        "scan": 1.0 / scan_hz, "path": 1.0 / path_hz}
        self._next: dict[str, float] = {}
        self._seen: dict[str, object] = {}
        # (time [ns], topic, CDR) entries, appended as recorded; an anonymous file, gone when closed
        self._spool = tempfile.TemporaryFile(prefix="uavexp-rosbag-")
        self._lock = threading.Lock()  # the mission thread appends while a web thread zips
        self._types = dict(TOPIC_TYPES)
        self._events = 0
        self.max_bytes, self.max_duration_s = max_bytes, max_duration_s
        self._t0: float | None = None
        self.full = False
        self.messages = 0

    @classmethod
    def from_config(cls, c) -> RosbagRecorder:
        """At the `[recording]` rates and caps (app/config.py RecordingConfig), as the MCAP recording."""
        return cls(**c.rates(), max_bytes=c.max_mb * 1e6, max_duration_s=c.max_duration_s)

    @property
    def spooled_bytes(self) -> int:
        with self._lock:
            return self._spool.tell()

    def _due(self, key: str, kind: str, t: float, version=None) -> bool:
        if t < self._next.get(key, -np.inf) or (version is not None and self._seen.get(key) == version):
            return False
        self._next[key], self._seen[key] = t + self._period[kind] - 1e-9, version
        return True

    def _add(self, topic: str, msgtype: str, t_s: float, msg) -> None:
        raw = TYPESTORE.serialize_cdr(msg, msgtype)
        name = topic.encode()
        with self._lock:
            if self.full:
                return
            self._t0 = t_s if self._t0 is None else self._t0
            if self._spool.tell() + _ENTRY.size + len(name) + len(raw) > self.max_bytes \
                    or t_s - self._t0 > self.max_duration_s:
                self.full = True
                return
            self._types.setdefault(topic, msgtype)
            self._spool.write(_ENTRY.pack(int(round(t_s * 1e9)), len(name), len(raw)) + name + bytes(raw))
            self.messages += 1

    def _spooled(self) -> tuple[dict[str, str], list[tuple[int, str, int, int]]]:
        """The topics' types, and (time [ns], topic, offset, length) of every spooled message's CDR
        in the order recorded."""
        with self._lock:
            self._spool.flush()
            size, types = self._spool.tell(), dict(self._types)
        fd, out, offset = self._spool.fileno(), [], 0
        while offset < size:  # pread: the mission thread's appends go on at the file's own position
            t_ns, n_name, n_raw = _ENTRY.unpack(os.pread(fd, _ENTRY.size, offset))
            topic = os.pread(fd, n_name, offset + _ENTRY.size).decode()
            out.append((t_ns, topic, offset + _ENTRY.size + n_name, n_raw))
            offset += _ENTRY.size + n_name + n_raw
        return types, out

    def close(self) -> None:
        with self._lock:
            self._spool.close()
            self.full = True

    def observe(self, mission: Mission) -> None:
        t = mission.t
        merged = mission.merged_map()
        if merged is not None and self._due("/map", "grid", t, mission.fleet.map_version):
            grid, data = merged
            info = T["nav_msgs/msg/MapMetaData"](map_load_time=_time(t), resolution=float(grid.resolution),
                                                 width=int(data.shape[1]), height=int(data.shape[0]),
                                                 origin=_pose(pose2d(float(grid.origin[0]), float(grid.origin[1]), 0.0)))
            self._add("/map", TOPIC_TYPES["/map"], t,
                      T["nav_msgs/msg/OccupancyGrid"](header=_header(t, "map"), info=info, data=trinary(data).ravel()))
        if self._due("/uav/obstacles", "cloud", t, mission.obstacle_version):
            pts = np.ascontiguousarray(np.asarray(mission.obstacle_cloud(), np.float32).reshape(-1, 3))
            field = T["sensor_msgs/msg/PointField"]
            fields = [field(name=n, offset=4 * i, datatype=field.FLOAT32, count=1) for i, n in enumerate("xyz")]
            self._add("/uav/obstacles", TOPIC_TYPES["/uav/obstacles"], t,
                      T["sensor_msgs/msg/PointCloud2"](header=_header(t, "map"), height=1, width=len(pts), fields=fields,
                                                       is_bigendian=False, point_step=12, row_step=12 * len(pts),
                                                       data=pts.view(np.uint8).ravel(), is_dense=True))
        for name, est in mission.ugv_estimate_details().items():
            if self._due(f"/{name}/initialpose", "pose", t, (est.x, est.y, est.yaw, est.readings)):
                cov = planar_covariance_6x6(est.covariance)
                pwc = T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(pose2d(est.x, est.y, est.yaw)),
                                                                covariance=cov.ravel())
                self._add(f"/{name}/initialpose", "geometry_msgs/msg/PoseWithCovarianceStamped", t,
                          T["geometry_msgs/msg/PoseWithCovarianceStamped"](header=_header(t, "map"), pose=pwc))
        agents = {} if mission.fleet is None else mission.fleet.agents
        for name, a in agents.items():
            self._scan_and_plan(t, name, a)
        if self._due("/tf", "pose", t):
            tfs = [_transform(t, "map", "uav/base_link", mission.T_map_uav())]
            for name, a in agents.items():
                tfs += [_transform(t, "map", f"{name}/odom", a.T_map_odom),
                        _transform(t, f"{name}/odom", f"{name}/base_link", a.T_odom_base)]
                if a.scan is not None:
                    tfs.append(_transform(t, f"{name}/base_link", f"{name}/base_scan", a.scan.T_base_scan))
                if a.odom is not None:
                    cov = T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(a.odom.T_odom_base), covariance=np.zeros(36))
                    tw = T["geometry_msgs/msg/TwistWithCovariance"](twist=_twist(a.odom.v, a.odom.w), covariance=np.zeros(36))
                    self._add(f"/{name}/odom", "nav_msgs/msg/Odometry", t,
                              T["nav_msgs/msg/Odometry"](header=_header(a.odom.stamp_s, f"{name}/odom"),
                                                         child_frame_id=f"{name}/base_link", pose=cov, twist=tw))
            self._add("/tf", TOPIC_TYPES["/tf"], t, T["tf2_msgs/msg/TFMessage"](transforms=tfs))
        for e in mission.events(self._events):
            self._events = e.seq + 1
            self._add("/rosout", TOPIC_TYPES["/rosout"], e.t,
                      T["rcl_interfaces/msg/Log"](stamp=_time(e.t), level=LOG_LEVEL[e.level], name=e.source, msg=e.message,
                                                  file="", function="", line=0))

    def _scan_and_plan(self, t: float, name: str, a) -> None:
        scan = a.scan
        if scan is not None and self._due(f"/{name}/scan", "scan", t, scan.stamp_s):
            ranges = np.asarray(scan.ranges, np.float32)
            self._add(f"/{name}/scan", "sensor_msgs/msg/LaserScan", t, T["sensor_msgs/msg/LaserScan"](
                header=_header(scan.stamp_s, f"{name}/base_scan"), angle_min=float(scan.angle_min),
                angle_max=float(scan.angle_min + scan.angle_increment * max(len(ranges) - 1, 0)),
                angle_increment=float(scan.angle_increment), time_increment=0.0, scan_time=0.0,
                range_min=float(scan.range_min), range_max=float(scan.range_max), ranges=ranges,
                intensities=np.zeros(0, np.float32)))
        plan = np.asarray(a.nav.path_xy, float).reshape(-1, 2)
        if self._due(f"/{name}/plan", "path", t, plan.tobytes()):
            header = _header(t, "map")
            poses = [T["geometry_msgs/msg/PoseStamped"](header=header, pose=_pose(pose2d(float(x), float(y), 0.0)))
                     for x, y in plan]
            self._add(f"/{name}/plan", "nav_msgs/msg/Path", t, T["nav_msgs/msg/Path"](header=header, poses=poses))

    def zip_bytes(self, name: str) -> bytes:
        """The bag written to a directory `name/` (metadata.yaml + one .mcap), zipped."""
        types, spooled = self._spooled()
        with tempfile.TemporaryDirectory() as tmp:
            bag = Path(tmp) / name
            with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
                conns = {topic: writer.add_connection(topic, msgtype, typestore=TYPESTORE)
                         for topic, msgtype in types.items()}
                fd = self._spool.fileno()
                for t_ns, topic, offset, n in sorted(spooled, key=lambda m: m[0]):
                    writer.write(conns[topic], t_ns, os.pread(fd, n, offset))
            out = io.BytesIO()
            with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
                for f in sorted(bag.iterdir()):
                    z.write(f, f"{name}/{f.name}")
            return out.getvalue()
