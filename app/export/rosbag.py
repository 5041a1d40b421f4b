"""The mission recorded as a rosbag2 (MCAP storage, CDR), for `ros2 bag info/play`, RViz and Foxglove:
a sink of the one sampler (app/export/sampler.py), each sample in its one ROS 2 form
(app/ros2/cdr.py) under its ROS name (app/samples.py `ros_topic`).

Topics, standard types, all in `map` unless said: /map (nav_msgs/OccupancyGrid), /uav/obstacles
and /frontiers (sensor_msgs/PointCloud2), /NAME/initialpose (geometry_msgs/PoseWithCovarianceStamped),
/NAME/odom (nav_msgs/Odometry, NAME/odom -> NAME/base_footprint), /tf (tf2_msgs/TFMessage: map ->
uav/base_link, map -> NAME/odom, map -> NAME/base_link, NAME/base_link -> NAME/base_scan), /rosout
(rcl_interfaces/Log), /NAME/scan (sensor_msgs/LaserScan in NAME/base_scan) and /NAME/plan and /uav/path (nav_msgs/Path),
at the `[recording]` rates of the MCAP recording; no camera images.

Messages are serialized when they are recorded and appended to a spool file on disk, so memory
stays flat however long the mission (held in memory, the bag grew a survey of the 100 x 100 m
arena by about 10 MB per mission minute: its obstacle cloud, resent whole at each change); the
spool stops at the recording's caps on size and duration, as the MCAP recording does.
`zip_bytes()` writes the bag directory from the spool and returns it zipped.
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

from rosbags.rosbag2 import StoragePlugin, Writer

from app.config import RecordingConfig
from app.export.sampler import Sampler
from app.mission.mission import Mission
from app.mission.views import MissionSnapshot
from app.ros2.cdr import TYPESTORE, ros_message
from app.samples import Sample

_ENTRY = struct.Struct("<qHI")  # a spooled message's head: time [ns], topic length, CDR length


class RosbagRecorder:
    """Records one mission (observe after each step); `zip_bytes()` any time, from any thread.

    At most `max_bytes` of spooled messages and `max_duration_s` of mission time from the first
    (then `full`, and nothing more is recorded); `close()` deletes the spool."""

    def __init__(self, config: RecordingConfig, *, max_bytes: float = math.inf, max_duration_s: float = math.inf):
        self.sampler = Sampler.from_config(config, self.add, images=False)
        # (time [ns], topic, CDR) entries, appended as recorded; an anonymous file, gone when closed
        self._spool = tempfile.TemporaryFile(prefix="uavexp-rosbag-")
        self._lock = threading.Lock()  # the mission thread appends while a web thread zips
        self._types: dict[str, str] = {}
        self.max_bytes, self.max_duration_s = max_bytes, max_duration_s
        self._t0: float | None = None
        self.full = False
        self.messages = 0

    @classmethod
    def from_config(cls, c: RecordingConfig) -> RosbagRecorder:
        """At the `[recording]` rates and caps, as the MCAP recording."""
        return cls(c, max_bytes=c.max_mb * 1e6, max_duration_s=c.max_duration_s)

    @property
    def spooled_bytes(self) -> int:
        with self._lock:
            return self._spool.tell()

    def observe(self, mission: Mission, *, final: bool = False, view: MissionSnapshot | None = None) -> None:
        """After a step of `mission`: what the sampler finds due (`final`: its last state, at once;
        `view`: the step's snapshot, when the caller took it)."""
        self.sampler.observe(mission, final=final, view=view)

    def add(self, sample: Sample) -> None:
        """The sampler's sink: one sample spooled in its ROS form (none for images and the arena)."""
        m = ros_message(sample)
        if m is None:
            return
        name = m.topic.encode()
        with self._lock:
            if self.full:
                return
            self._t0 = m.t if self._t0 is None else self._t0
            if self._spool.tell() + _ENTRY.size + len(name) + len(m.cdr) > self.max_bytes \
                    or m.t - self._t0 > self.max_duration_s:
                self.full = True
                return
            self._types.setdefault(m.topic, m.msgtype)
            self._spool.write(_ENTRY.pack(int(round(m.t * 1e9)), len(name), len(m.cdr)) + name + m.cdr)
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
