"""Mission results in the formats other tools open.

- The merged occupancy map as a map_server PGM + YAML pair (what ROS `map_saver` writes and
  `map_server` loads: P5, 254 free / 0 occupied / 205 unknown, top image row = highest y).
- The obstacle cloud as a binary little-endian PLY (Open3D, CloudCompare, MeshLab read it).
- A mission recording as MCAP with Foxglove's standard `foxglove.*` schemas, JSON-encoded with
  `jsonschema` schemas, so Foxglove opens it with no extra definitions: `foxglove.FrameTransform`
  on /tf, `foxglove.PoseInFrame`, `foxglove.PointCloud`, `foxglove.Grid` and `foxglove.Log`.

The recording is a stream of typed samples (:class:`TransformSample`, :class:`PoseSample`,
:class:`CloudSample`, :class:`GridSample`, :class:`LogSample`) stamped in simulated seconds,
collected at bounded rates by a :class:`Recorder`; :class:`SnapshotRecorder` fills one from the
mission's view snapshots and events (what the console records while it runs), and
:class:`McapStream` writes it to disk as it comes, within a size and a duration cap.
"""

from __future__ import annotations

import base64
import io
import json
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Union

import numpy as np
from mcap.records import DataEnd, Footer
from mcap.data_stream import RecordBuilder
from mcap.writer import Writer
from scipy.spatial.transform import Rotation

from pipeline.frames import GridMap, pose2d

# map_saver's defaults: occupancy >= 65 is occupied, <= 25 free, the rest unknown; the YAML's
# thresholds are the ones map_server uses to read the same values back.
SAVER_OCCUPIED = 65
SAVER_FREE = 25


def trinary(data: np.ndarray) -> np.ndarray:
    """(H, W) int8 -1 / 0 / 100 by map_saver's thresholds: what map_server loads from the PGM export."""
    d = np.asarray(data, np.int16)
    return np.where(d >= SAVER_OCCUPIED, 100, np.where((d >= 0) & (d <= SAVER_FREE), 0, -1)).astype(np.int8)
PGM_FREE, PGM_OCCUPIED, PGM_UNKNOWN = 254, 0, 205
YAML_OCCUPIED_THRESH = 0.65
YAML_FREE_THRESH = 0.196


# --- occupancy map --------------------------------------------------------------------------

def map_pgm(data: np.ndarray, *, occupied: int = SAVER_OCCUPIED, free: int = SAVER_FREE) -> bytes:
    """A nav_msgs occupancy grid (H, W) int8 (-1 unknown, 0..100) as a binary PGM (P5), map_saver style.

    Row 0 of `data` is the lowest y (nav_msgs); row 0 of the image is its top, so rows are flipped.
    """
    data = np.asarray(data)
    if data.ndim != 2:
        raise ValueError(f"occupancy grid must be 2-D (H, W), got shape {data.shape}")
    img = np.full(data.shape, PGM_UNKNOWN, np.uint8)
    img[(data >= 0) & (data <= free)] = PGM_FREE
    img[data >= occupied] = PGM_OCCUPIED
    h, w = img.shape
    return f"P5\n# CREATOR: uavexplore\n{w} {h}\n255\n".encode() + np.ascontiguousarray(img[::-1]).tobytes()


def map_yaml(grid: GridMap, *, image: str = "map.pgm") -> str:
    """The map_server YAML beside :func:`map_pgm`'s image: resolution [m/cell], origin [x, y, yaw]."""
    return (f"image: {image}\n"
            f"resolution: {grid.resolution:.6g}\n"
            f"origin: [{grid.origin[0]:.6g}, {grid.origin[1]:.6g}, 0.0]\n"
            f"negate: 0\n"
            f"occupied_thresh: {YAML_OCCUPIED_THRESH}\n"
            f"free_thresh: {YAML_FREE_THRESH}\n"
            f"mode: trinary\n")


# --- point cloud ----------------------------------------------------------------------------

def cloud_ply(points: np.ndarray, *, rgb: tuple[int, int, int] | None = None) -> bytes:
    """Points (N, 3) [m] in `map` as a binary little-endian PLY (float32 x y z, optional uchar colour)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    props = ["property float x", "property float y", "property float z"]
    if rgb is None:
        body = pts.tobytes()
    else:
        props += ["property uchar red", "property uchar green", "property uchar blue"]
        rec = np.empty(len(pts), dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
        rec["xyz"], rec["rgb"] = pts, rgb
        body = rec.tobytes()
    header = "\n".join(["ply", "format binary_little_endian 1.0", "comment frame_id map",
                        f"element vertex {len(pts)}", *props, "end_header"]) + "\n"
    return header.encode() + body


# --- MCAP recording -------------------------------------------------------------------------

@dataclass(frozen=True)
class TransformSample:
    """`T_parent_child` (4x4) at time `t` [s]; written to /tf as foxglove.FrameTransform."""
    t: float
    parent: str
    child: str
    T: np.ndarray


@dataclass(frozen=True)
class PoseSample:
    """A pose (4x4, in `frame_id`) of a vehicle or estimate, as foxglove.PoseInFrame on `topic`."""
    t: float
    topic: str
    frame_id: str
    T: np.ndarray


@dataclass(frozen=True)
class CloudSample:
    """Points (N, 3) [m] in `frame_id`, as foxglove.PointCloud on `topic`."""
    t: float
    topic: str
    frame_id: str
    points: np.ndarray
    rgba: tuple[int, int, int, int] | None = None


@dataclass(frozen=True)
class GridSample:
    """A nav_msgs occupancy grid (H, W) int8 with its geometry, as foxglove.Grid on `topic`."""
    t: float
    topic: str
    frame_id: str
    grid: GridMap
    data: np.ndarray


@dataclass(frozen=True)
class LogSample:
    """A mission event (level info | warning | error), as foxglove.Log on /events."""
    t: float
    level: str
    source: str
    message: str


@dataclass(frozen=True)
class JsonSample:
    """A JSON `message` on `topic` under its own JSON `schema` (whose "title" names it in the MCAP):
    topics defined outside this module, e.g. the console's status (app/export/console_topics.py)."""
    t: float
    topic: str
    schema: dict
    message: dict


Sample = Union[TransformSample, PoseSample, CloudSample, GridSample, LogSample, JsonSample]

_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _xyz(title: str, keys: str = "xyz") -> dict:
    return {"title": title, "type": "object", "properties": {k: {"type": "number"} for k in keys}}


_VEC3 = _xyz("foxglove.Vector3")
_QUAT = _xyz("foxglove.Quaternion", "xyzw")
_POSE = {"title": "foxglove.Pose", "type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_NUMERIC = {"title": "foxglove.NumericType",
            "oneOf": [{"title": n, "const": i} for i, n in enumerate(
                ("UNKNOWN", "UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32", "FLOAT32", "FLOAT64"))]}
_FIELDS = {"type": "array", "items": {"title": "foxglove.PackedElementField", "type": "object", "properties": {
    "name": {"type": "string"}, "offset": {"type": "integer", "minimum": 0}, "type": _NUMERIC}}}
_BYTES = {"type": "string", "contentEncoding": "base64"}
UINT8, INT8, FLOAT32 = 1, 2, 7
LOG_LEVEL = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


def _schema(name: str, properties: dict) -> dict:
    return {"title": f"foxglove.{name}", "type": "object", "properties": {"timestamp": _TIME, **properties}}


SCHEMAS: dict[str, dict] = {
    "FrameTransform": _schema("FrameTransform", {"parent_frame_id": {"type": "string"},
                                                 "child_frame_id": {"type": "string"},
                                                 "translation": _VEC3, "rotation": _QUAT}),
    "PoseInFrame": _schema("PoseInFrame", {"frame_id": {"type": "string"}, "pose": _POSE}),
    "PointCloud": _schema("PointCloud", {"frame_id": {"type": "string"}, "pose": _POSE,
                                         "point_stride": {"type": "integer", "minimum": 0},
                                         "fields": _FIELDS, "data": _BYTES}),
    "Grid": _schema("Grid", {"frame_id": {"type": "string"}, "pose": _POSE,
                             "column_count": {"type": "integer", "minimum": 0},
                             "cell_size": _xyz("foxglove.Vector2", "xy"),
                             "row_stride": {"type": "integer", "minimum": 0},
                             "cell_stride": {"type": "integer", "minimum": 0},
                             "fields": _FIELDS, "data": _BYTES}),
    "Log": _schema("Log", {"level": {"title": "foxglove.LogLevel", "oneOf": [
        {"title": n.upper(), "const": v} for n, v in {"unknown": 0, **LOG_LEVEL}.items()]},
        "message": {"type": "string"}, "name": {"type": "string"},
        "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}}),
}


def _stamp(t: float) -> dict:
    ns = max(int(round(t * 1e9)), 0)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose_json(T: np.ndarray) -> tuple[dict, dict]:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"a transform must be 4x4, got shape {T.shape}")
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()  # scipy: scalar-last, as Foxglove
    tx, ty, tz = (float(v) for v in T[:3, 3])
    return {"x": tx, "y": ty, "z": tz}, {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


_IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _message(s: Sample) -> tuple[str, str | dict, dict]:
    """(topic, schema name in SCHEMAS or the schema itself, JSON message) for one sample."""
    stamp = _stamp(s.t)
    if isinstance(s, TransformSample):
        tr, rot = _pose_json(s.T)
        return "/tf", "FrameTransform", {"timestamp": stamp, "parent_frame_id": s.parent,
                                         "child_frame_id": s.child, "translation": tr, "rotation": rot}
    if isinstance(s, PoseSample):
        pos, rot = _pose_json(s.T)
        return s.topic, "PoseInFrame", {"timestamp": stamp, "frame_id": s.frame_id,
                                        "pose": {"position": pos, "orientation": rot}}
    if isinstance(s, CloudSample):
        pts = np.asarray(s.points, dtype=np.float32).reshape(-1, 3)
        fields = [{"name": n, "offset": 4 * i, "type": FLOAT32} for i, n in enumerate("xyz")]
        if s.rgba is None:
            stride, payload = 12, pts.tobytes()
        else:
            rec = np.empty(len(pts), dtype=[("xyz", "<f4", 3), ("rgba", "u1", 4)])
            rec["xyz"], rec["rgba"] = pts, s.rgba
            fields += [{"name": n, "offset": 12 + i, "type": UINT8} for i, n in enumerate(("red", "green", "blue", "alpha"))]
            stride, payload = 16, rec.tobytes()
        return s.topic, "PointCloud", {"timestamp": stamp, "frame_id": s.frame_id, "pose": _IDENTITY_POSE,
                                       "point_stride": stride, "fields": fields,
                                       "data": base64.b64encode(payload).decode()}
    if isinstance(s, GridSample):
        data = np.asarray(s.data, dtype=np.int8)
        if data.shape != s.grid.shape:
            raise ValueError(f"grid data shape {data.shape} does not match the GridMap {s.grid.shape}")
        g = s.grid
        return s.topic, "Grid", {
            "timestamp": stamp, "frame_id": s.frame_id,
            "pose": {"position": {"x": g.origin[0], "y": g.origin[1], "z": 0.0}, "orientation": _IDENTITY_POSE["orientation"]},
            "column_count": g.width, "cell_size": {"x": g.resolution, "y": g.resolution},
            "row_stride": g.width, "cell_stride": 1,
            "fields": [{"name": "occupancy", "offset": 0, "type": INT8}],
            "data": base64.b64encode(np.ascontiguousarray(data).tobytes()).decode()}
    if isinstance(s, JsonSample):
        return s.topic, s.schema, s.message
    if isinstance(s, LogSample):
        return "/events", "Log", {"timestamp": stamp, "level": LOG_LEVEL.get(s.level, 0), "message": s.message,
                                  "name": s.source, "file": "", "line": 0}
    raise TypeError(f"not a recording sample: {type(s).__name__}")


def _encoded(s: Sample) -> tuple[float, str, str, bytes]:
    """(t, topic, schema name, JSON bytes) of one sample; TypeError / ValueError for a bad one."""
    if not isinstance(s, Sample.__args__):
        raise TypeError(f"not a recording sample: {type(s).__name__}")
    topic, schema, msg = _message(s)
    return s.t, topic, schema, json.dumps(msg, separators=(",", ":")).encode()


class _Channels:
    """An MCAP writer's schemas and channels, registered on first use."""

    def __init__(self, writer: Writer):
        self.writer = writer
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq = 0

    def add(self, t: float, topic: str, schema: str | dict, data: bytes) -> None:
        spec = SCHEMAS[schema] if isinstance(schema, str) else schema
        name = spec["title"]
        if name not in self._schemas:
            self._schemas[name] = self.writer.register_schema(name, "jsonschema", json.dumps(spec).encode())
        if topic not in self._channels:
            self._channels[topic] = self.writer.register_channel(topic, "json", self._schemas[name])
        ns = int(round(max(t, 0.0) * 1e9))
        self.writer.add_message(self._channels[topic], log_time=ns, publish_time=ns, sequence=self._seq, data=data)
        self._seq += 1


def write_mcap(out: BinaryIO, samples: Iterable[Sample], *, metadata: dict[str, str] | None = None) -> None:
    """Write `samples` (any order; written by time) to `out` as an MCAP file Foxglove opens."""
    # encode everything before writing, so a bad sample leaves `out` untouched
    encoded = sorted((_encoded(s) for s in samples), key=lambda e: e[0])
    writer = Writer(out)
    writer.start(profile="", library="uavexplore")
    channels = _Channels(writer)
    for e in encoded:
        channels.add(*e)
    if metadata:
        writer.add_metadata("mission", {k: str(v) for k, v in metadata.items()})
    writer.finish()


def _open_end() -> bytes:
    """What closes the data section of an MCAP file still being written: DataEnd, a Footer that
    points at no summary, and the magic (a valid file, read front to back)."""
    b = RecordBuilder()
    DataEnd(data_section_crc=0).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    return b.end() + b"\x89MCAP0\r\n"


class McapStream:
    """A recording written to `path` as it is made: MCAP in zstd chunks, so memory holds one
    chunk at most; samples past `max_bytes` of file or `max_duration_s` of recorded time are
    refused (`full` says so). Thread-safe; `chunks()` reads it back for a download at any time."""

    READ_BYTES = 1 << 20  # download block

    def __init__(self, path: Path, *, max_bytes: int, max_duration_s: float, chunk_bytes: int = 1 << 18):
        self.path = Path(path)
        self.max_bytes = max_bytes
        self.max_duration_s = max_duration_s
        self._lock = threading.Lock()
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_bytes)
        self._writer.start(profile="", library="uavexplore")
        self._channels = _Channels(self._writer)
        self._t0: float | None = None
        self.full = False  # a cap was reached: nothing more is written
        self.finished = False
        self.messages = 0

    def add(self, s: Sample) -> bool:
        """Write one sample; False when it is refused (a cap reached, or finished)."""
        t, topic, schema, data = _encoded(s)
        with self._lock:
            if self.finished or self.full:
                return False
            self._t0 = t if self._t0 is None else self._t0
            if self._file.tell() + len(data) > self.max_bytes or t - self._t0 > self.max_duration_s:
                self.full = True
                return False
            self._channels.add(t, topic, schema, data)
            self.messages += 1
            return True

    def finish(self, metadata: dict[str, str] | None = None) -> None:
        """Write the summary and close the file (it stays for downloads until `delete`)."""
        with self._lock:
            if self.finished:
                return
            if metadata:
                self._writer.add_metadata("mission", {k: str(v) for k, v in metadata.items()})
            self._writer.finish()
            self._file.close()
            self.finished = True

    def size(self) -> int:
        with self._lock:
            return self.path.stat().st_size if self.finished else self._file.tell()

    def chunks(self) -> Iterator[bytes]:
        """The recording so far as a valid MCAP file, in blocks of READ_BYTES (for a streamed download)."""
        with self._lock:
            if not self.finished:
                self._writer.flush()  # the chunk in progress goes to the file too
            size, open_end = (self.path.stat().st_size, b"") if self.finished else (self._file.tell(), _open_end())
        with open(self.path, "rb") as f:
            left = size
            while left > 0:
                block = f.read(min(self.READ_BYTES, left))
                if not block:
                    break
                left -= len(block)
                yield block
        if open_end:
            yield open_end

    def delete(self) -> None:
        self.finish()
        self.path.unlink(missing_ok=True)


def mcap_bytes(samples: Iterable[Sample], *, metadata: dict[str, str] | None = None) -> bytes:
    """:func:`write_mcap` into memory (for the web download)."""
    buf = io.BytesIO()
    write_mcap(buf, samples, metadata=metadata)
    return buf.getvalue()


class Recorder:
    """Collects a mission's recording as samples, rate-limited on the simulated clock.

    Poses and transforms are kept at most every `1/pose_hz` s per topic (or child frame); clouds and
    grids when their `version` changed and at most every `1/cloud_hz` / `1/grid_hz` s; every log
    line. Memory stays bounded by the rates, whatever the tick rate of the caller.
    """

    def __init__(self, *, pose_hz: float = 10.0, cloud_hz: float = 1.0, grid_hz: float = 1.0,
                 sink: Callable[[Sample], object] | None = None):
        self._period = {"pose": 1.0 / pose_hz, "cloud": 1.0 / cloud_hz, "grid": 1.0 / grid_hz}
        self._last: dict[tuple[str, str], tuple[float, int | None]] = {}
        self._samples: list[Sample] = []
        # where samples go: kept in memory (samples()) by default, or handed on (McapStream.add)
        self._sink = self._samples.append if sink is None else sink

    def _due(self, kind: str, key: str, t: float, version: int | None = None) -> bool:
        last = self._last.get((kind, key))
        # the 1e-9 s slack keeps a rate exact when ticks add up to the period in floating point
        if last is not None and (t - last[0] < self._period[kind] - 1e-9 or (version is not None and version == last[1])):
            return False
        self._last[(kind, key)] = (t, version)
        return True

    def transform(self, t: float, parent: str, child: str, T: np.ndarray) -> None:
        if self._due("pose", "tf:" + child, t):
            self._sink(TransformSample(t, parent, child, np.array(T, dtype=float)))

    def pose(self, t: float, topic: str, frame_id: str, T: np.ndarray) -> None:
        if self._due("pose", topic, t):
            self._sink(PoseSample(t, topic, frame_id, np.array(T, dtype=float)))

    def cloud(self, t: float, topic: str, frame_id: str, points: np.ndarray, *, version: int,
              rgba: tuple[int, int, int, int] | None = None) -> None:
        if self._due("cloud", topic, t, version):
            self._sink(CloudSample(t, topic, frame_id, np.array(points, dtype=np.float32).reshape(-1, 3), rgba))

    def grid(self, t: float, topic: str, frame_id: str, grid: GridMap, data: np.ndarray, *, version: int) -> None:
        if self._due("grid", topic, t, version):
            self._sink(GridSample(t, topic, frame_id, grid, np.array(data, dtype=np.int8)))

    def log(self, t: float, level: str, source: str, message: str) -> None:
        self._sink(LogSample(t, level, source, message))

    def samples(self) -> list[Sample]:
        """A copy of everything recorded so far in memory (the recording goes on; empty with a sink)."""
        return list(self._samples)


OBSTACLE_RGBA = (30, 200, 60, 255)  # the console's green obstacle cloud


class SnapshotRecorder:
    """A mission's recording taken from its view snapshots (`Mission.snapshot()`) and its events.

    Topics: /tf with map -> uav/base_link, map -> NAME/base_link (each UGV's own localization
    during exploration) and map -> NAME/ground_truth (the simulator's truth); NAME/initial_pose
    (the UAV's estimate, PoseInFrame); /obstacles (PointCloud); /map (the merged Grid); /events (Log).
    """

    def __init__(self, *, sink: Callable[[Sample], object] | None = None, **rates: float):
        self.recorder = Recorder(sink=sink, **rates)
        self._last_seq = -1

    def add(self, t: float, snapshot: dict, events: list) -> None:
        """One snapshot taken at simulated time `t` [s], and the mission's events (already seen ones are skipped)."""
        rec = self.recorder
        rec.transform(t, "map", "uav/base_link", snapshot["T_map_uav"])
        for name, (x, y, yaw) in snapshot["ugv_truth"].items():
            rec.transform(t, "map", f"{name}/ground_truth", pose2d(x, y, yaw))
        for name, (x, y, yaw) in (snapshot.get("ugv_pose_estimate_live") or {}).items():
            rec.transform(t, "map", f"{name}/base_link", pose2d(x, y, yaw))
        for name, (x, y, yaw) in snapshot["ugv_estimate"].items():
            rec.pose(t, f"/{name}/initial_pose", "map", pose2d(x, y, yaw))
        rec.cloud(t, "/obstacles", "map", snapshot["obstacle_cloud"], version=snapshot["obstacle_version"],
                  rgba=OBSTACLE_RGBA)
        if snapshot.get("merged_map") is not None:
            grid, data = snapshot["merged_map"]
            rec.grid(t, "/map", "map", grid, data, version=snapshot["map_version"])
        for e in events:
            if e.seq > self._last_seq:
                rec.log(e.t, e.level, e.source, e.message)
                self._last_seq = e.seq

    @property
    def next_event(self) -> int:
        """The first event sequence number not recorded yet (for `Mission.events(since)`)."""
        return self._last_seq + 1

    def samples(self) -> list[Sample]:
        return self.recorder.samples()
