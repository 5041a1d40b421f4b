"""Mission results in the formats other tools open.

- The merged occupancy map as a map_server PGM + YAML pair (what ROS `map_saver` writes and
  `map_server` loads: P5, 254 free / 0 occupied / 205 unknown, top image row = highest y).
- The obstacle cloud as a binary little-endian PLY (Open3D, CloudCompare, MeshLab read it).
- A mission recording as MCAP with Foxglove's standard `foxglove.*` schemas, JSON-encoded with
  `jsonschema` schemas, so Foxglove opens it with no extra definitions: `foxglove.FrameTransform`
  on /tf, `foxglove.PoseInFrame`, `foxglove.PointCloud`, `foxglove.Grid`, `foxglove.Log`,
  `foxglove.SceneUpdate` (the arena), `foxglove.CompressedImage`, `foxglove.LaserScan` and
  `foxglove.PosesInFrame` (the UAV's path, the UGVs' plans).

The recording is a stream of typed samples (:class:`TransformSample`, :class:`PoseSample`, ...)
stamped in mission seconds, collected at bounded rates by a :class:`Recorder`;
:class:`SnapshotRecorder` fills one from the mission's view snapshots, sensors and events (what the
console records while it runs), and :class:`McapStream` writes it to disk as it comes, within a
size and a duration cap. :func:`encode` is the one way a sample becomes a Foxglove message: the
MCAP writers and the live Foxglove server (app/web/foxglove_live.py) both go through it.

Time base: a message's log time and its `timestamp` are `epoch_ns` + its mission time, where the
epoch is the wall clock at the mission's launch minus the mission time then, so Foxglove shows the
date it flew; the epoch is in the file's `time_base` metadata, so mission time = log time - epoch.
"""

from __future__ import annotations

import base64
import io
import json
import math
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Union

import cv2
import numpy as np
from mcap.records import DataEnd, Footer
from mcap.data_stream import RecordBuilder
from mcap.writer import Writer
from scipy.spatial.transform import Rotation

from pipeline.costmap import INSCRIBED_INFLATED_OBSTACLE, LETHAL_OBSTACLE, NO_INFORMATION
from pipeline.frames import GridMap, pose2d
from pipeline.occupancy import FREE_THRESHOLD, OCCUPIED_THRESHOLD, trinary
from pipeline.images import colorize_depth, fit_width

PGM_FREE, PGM_OCCUPIED, PGM_UNKNOWN = 254, 0, 205
YAML_OCCUPIED_THRESH = 0.65
YAML_FREE_THRESH = 0.196


# --- occupancy map --------------------------------------------------------------------------

def map_pgm(data: np.ndarray, *, occupied: int = OCCUPIED_THRESHOLD, free: int = FREE_THRESHOLD) -> bytes:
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


# --- costmaps as maps -----------------------------------------------------------------------

def costmap_occupancy(costs: np.ndarray) -> np.ndarray:
    """A costmap_2d grid (H, W) uint8 as the nav_msgs occupancy grid nav2 publishes for it
    (costmap_2d_publisher's translation: free 0, 1..252 scaled to 1..98, inscribed 99, lethal 100,
    no information -1)."""
    c = np.asarray(costs, dtype=np.uint8)
    if c.ndim != 2:
        raise ValueError(f"a costmap must be 2-D (H, W), got shape {c.shape}")
    table = np.empty(256, np.int8)
    table[0] = 0
    table[1:253] = 1 + (97 * (np.arange(1, 253) - 1)) // 251
    table[INSCRIBED_INFLATED_OBSTACLE], table[LETHAL_OBSTACLE], table[NO_INFORMATION] = 99, 100, -1
    return table[c]


def combined_map(merged: np.ndarray, uav_layer: np.ndarray) -> np.ndarray:
    """The map the UGVs drove on, as one map_server grid (H, W) int8: the merged occupancy grid
    (trinary, map_saver's thresholds) with every cell the UAV obstacle layer holds lethal (its
    boxes and the holes the LiDAR cannot see) occupied. Both grids on the same GridMap."""
    merged, uav_layer = np.asarray(merged), np.asarray(uav_layer)
    if merged.shape != uav_layer.shape:
        raise ValueError(f"merged map {merged.shape} and UAV layer {uav_layer.shape} differ in shape")
    out = trinary(merged)
    out[uav_layer == LETHAL_OBSTACLE] = 100
    return out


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
class ImageSample:
    """A camera image (H, W) grey or (H, W, 3) BGR uint8, as foxglove.CompressedImage on `topic`;
    compressed (`format` jpeg or png) only when it is written."""
    t: float
    topic: str
    frame_id: str
    image: np.ndarray
    format: str = "jpeg"
    quality: int = 80  # JPEG quality [1, 100]


@dataclass(frozen=True)
class ScanSample:
    """A planar scan, as foxglove.LaserScan: `ranges` (B,) [m] from `angle_min` by `angle_increment`
    [rad] in `frame_id`; no return (inf, nan) is written as 0 (JSON has no infinity)."""
    t: float
    topic: str
    frame_id: str
    ranges: np.ndarray
    angle_min: float
    angle_increment: float


@dataclass(frozen=True)
class PathSample:
    """A path (N, 2) or (N, 3) [m] in `frame_id` (the UAV's flown path, a UGV's plan), as
    foxglove.PosesInFrame (what nav_msgs/Path is to ROS)."""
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
    topics defined outside this module, e.g. the console's status (app/export/console_topics.py)."""
    t: float
    topic: str
    schema: dict
    message: dict


Sample = Union[TransformSample, PoseSample, CloudSample, GridSample, LogSample, JsonSample, ImageSample, ScanSample,
               PathSample, ArenaSample]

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
_COLOR = _xyz("foxglove.Color", "rgba")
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
    "CompressedImage": _schema("CompressedImage", {"frame_id": {"type": "string"}, "data": _BYTES,
                                                   "format": {"type": "string"}}),
    "LaserScan": _schema("LaserScan", {"frame_id": {"type": "string"}, "pose": _POSE,
                                       "start_angle": {"type": "number"}, "end_angle": {"type": "number"},
                                       "ranges": {"type": "array", "items": {"type": "number"}},
                                       "intensities": {"type": "array", "items": {"type": "number"}}}),
    "PosesInFrame": _schema("PosesInFrame", {"frame_id": {"type": "string"},
                                             "poses": {"type": "array", "items": _POSE}}),
    "SceneUpdate": {"title": "foxglove.SceneUpdate", "type": "object", "properties": {
        "deletions": {"type": "array", "items": {"title": "foxglove.SceneEntityDeletion", "type": "object",
                                                 "properties": {"timestamp": _TIME, "type": {"type": "integer"},
                                                                "id": {"type": "string"}}}},
        "entities": {"type": "array", "items": {"title": "foxglove.SceneEntity", "type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": {"title": "duration", "type": "object", "properties": {
                "sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0}}},
            "frame_locked": {"type": "boolean"},
            "cubes": {"type": "array", "items": {"title": "foxglove.CubePrimitive", "type": "object", "properties": {
                "pose": _POSE, "size": _VEC3, "color": _COLOR}}},
            "lines": {"type": "array", "items": {"title": "foxglove.LinePrimitive", "type": "object", "properties": {
                "type": {"type": "integer", "minimum": 0, "maximum": 2}, "pose": _POSE,
                "thickness": {"type": "number", "minimum": 0}, "scale_invariant": {"type": "boolean"},
                "points": {"type": "array", "items": _xyz("foxglove.Point3")}, "color": _COLOR,
                "colors": {"type": "array", "items": _COLOR},
                "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}}}}}}}}}},
    "Log": _schema("Log", {"level": {"title": "foxglove.LogLevel", "oneOf": [
        {"title": n.upper(), "const": v} for n, v in {"unknown": 0, **LOG_LEVEL}.items()]},
        "message": {"type": "string"}, "name": {"type": "string"},
        "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}}),
}


def log_time_ns(t: float, epoch_ns: int = 0) -> int:
    """A mission time `t` [s] on the recording's time base [ns] (integer sum: no float rounding at epoch scale)."""
    return epoch_ns + max(int(round(t * 1e9)), 0)


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _r(v: float) -> float:
    return round(float(v), 4)  # [m], [rad]: 0.1 mm is far below any sensor here, and JSON shrinks


def _pose_json(T: np.ndarray) -> tuple[dict, dict]:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"a transform must be 4x4, got shape {T.shape}")
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()  # scipy: scalar-last, as Foxglove
    tx, ty, tz = (float(v) for v in T[:3, 3])
    return {"x": tx, "y": ty, "z": tz}, {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


_IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


_QUAT_IDENTITY = _IDENTITY_POSE["orientation"]
ARENA_FLOOR_RGBA = {"r": 0.55, "g": 0.55, "b": 0.55, "a": 0.35}
ARENA_EDGE_RGBA = {"r": 0.95, "g": 0.75, "b": 0.2, "a": 1.0}
ARENA_EDGE_HEIGHT_M = 0.05  # the boundary is drawn as a low kerb: the mission knows no wall height


def _arena(s: ArenaSample, stamp: dict) -> dict:
    w, h = (float(v) for v in s.area)
    floor = {"pose": {"position": {"x": w / 2, "y": h / 2, "z": -0.005}, "orientation": _QUAT_IDENTITY},
             "size": {"x": w, "y": h, "z": 0.01}, "color": ARENA_FLOOR_RGBA}
    corners = [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)]
    edge = {"type": 1, "pose": _IDENTITY_POSE, "thickness": 0.02, "scale_invariant": False,  # 1: LINE_LOOP
            "points": [{"x": x, "y": y, "z": ARENA_EDGE_HEIGHT_M} for x, y in corners],
            "color": ARENA_EDGE_RGBA, "colors": [], "indices": []}
    entity = {"timestamp": stamp, "frame_id": s.frame_id, "id": "survey_area", "lifetime": {"sec": 0, "nsec": 0},
              "frame_locked": True, "cubes": [floor], "lines": [edge]}
    return {"deletions": [], "entities": [entity]}


def _compressed(image: np.ndarray, fmt: str, quality: int) -> bytes:
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3):
        raise ValueError(f"an image must be (H, W) or (H, W, 3) uint8, got {img.dtype} {img.shape}")
    if fmt not in ("jpeg", "png"):
        raise ValueError(f"image format {fmt!r}: must be jpeg or png")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", img, params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {img.shape} image as {fmt}")
    return buf.tobytes()


def _message(s: Sample, stamp: dict) -> tuple[str, str, dict]:
    """(topic, schema name, JSON message) for one sample, stamped `stamp`."""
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
    if isinstance(s, LogSample):
        return "/events", "Log", {"timestamp": stamp, "level": LOG_LEVEL.get(s.level, 0), "message": s.message,
                                  "name": s.source, "file": "", "line": 0}
    if isinstance(s, ImageSample):
        return s.topic, "CompressedImage", {"timestamp": stamp, "frame_id": s.frame_id, "format": s.format,
                                            "data": base64.b64encode(_compressed(s.image, s.format, s.quality)).decode()}
    if isinstance(s, ScanSample):
        r = np.asarray(s.ranges, dtype=float).ravel()
        r = np.where(np.isfinite(r), r, 0.0)
        return s.topic, "LaserScan", {"timestamp": stamp, "frame_id": s.frame_id, "pose": _IDENTITY_POSE,
                                      "start_angle": float(s.angle_min),
                                      "end_angle": float(s.angle_min + s.angle_increment * max(len(r) - 1, 0)),
                                      "ranges": [_r(v) for v in r], "intensities": []}
    if isinstance(s, PathSample):
        pts = np.asarray(s.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] not in (2, 3):
            raise ValueError(f"a path must be (N, 2) or (N, 3), got shape {pts.shape}")
        z = pts[:, 2] if pts.shape[1] == 3 else np.zeros(len(pts))
        poses = [{"position": {"x": _r(x), "y": _r(y), "z": _r(zz)}, "orientation": _QUAT_IDENTITY}
                 for (x, y), zz in zip(pts[:, :2], z)]
        return s.topic, "PosesInFrame", {"timestamp": stamp, "frame_id": s.frame_id, "poses": poses}
    if isinstance(s, ArenaSample):
        return s.topic, "SceneUpdate", _arena(s, stamp)
    raise TypeError(f"not a recording sample: {type(s).__name__}")


@dataclass(frozen=True)
class Encoded:
    """One sample as a Foxglove message: JSON `data` on `topic` with the `foxglove.<schema>` schema,
    at `log_time_ns` on the recording's time base."""
    log_time_ns: int
    topic: str
    schema: str
    data: bytes
    own_schema: bytes | None = None  # a JsonSample's schema; its `schema` is then the schema's full name

    @property
    def schema_name(self) -> str:
        return self.schema if self.own_schema is not None else f"foxglove.{self.schema}"

    @property
    def schema_data(self) -> bytes:
        return self.own_schema if self.own_schema is not None else SCHEMA_BYTES[self.schema]


SCHEMA_BYTES = {name: json.dumps(schema).encode() for name, schema in SCHEMAS.items()}


def topic_of(s: Sample) -> str:
    """The topic a sample is written on (without encoding it)."""
    return {TransformSample: "/tf", LogSample: "/events"}.get(type(s)) or s.topic


def encode(s: Sample, *, epoch_ns: int = 0) -> Encoded:
    """The one encoding of a sample (MCAP files and the live Foxglove server); TypeError / ValueError
    for a bad one. `epoch_ns` is the time base (see the module doc); 0 keeps mission time."""
    if not isinstance(s, Sample.__args__):
        raise TypeError(f"not a recording sample: {type(s).__name__}")
    ns = log_time_ns(s.t, epoch_ns)
    if isinstance(s, JsonSample):  # a topic under its own schema (app/export/console_topics.py)
        return Encoded(ns, s.topic, s.schema["title"], json.dumps(s.message, separators=(",", ":")).encode(),
                       own_schema=json.dumps(s.schema).encode())
    topic, schema, msg = _message(s, _stamp(ns))
    return Encoded(ns, topic, schema, json.dumps(msg, separators=(",", ":")).encode())


class _Channels:
    """An MCAP writer's schemas and channels, registered on first use."""

    def __init__(self, writer: Writer):
        self.writer = writer
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq = 0

    def add(self, e: Encoded) -> None:
        if e.schema not in self._schemas:
            self._schemas[e.schema] = self.writer.register_schema(e.schema_name, "jsonschema", e.schema_data)
        if e.topic not in self._channels:
            self._channels[e.topic] = self.writer.register_channel(e.topic, "json", self._schemas[e.schema])
        self.writer.add_message(self._channels[e.topic], log_time=e.log_time_ns, publish_time=e.log_time_ns,
                                sequence=self._seq, data=e.data)
        self._seq += 1


def time_base(epoch_ns: int) -> dict[str, str]:
    """The `time_base` metadata: how to get mission time back from a log time."""
    return {"epoch_ns": str(epoch_ns), "clock": "wall" if epoch_ns else "mission",
            "mission_time": "log_time - epoch_ns (simulated seconds on the embedded simulator)"}


def write_mcap(out: BinaryIO, samples: Iterable[Sample], *, metadata: dict[str, str] | None = None,
               epoch_ns: int = 0) -> None:
    """Write `samples` (any order; written by time) to `out` as an MCAP file Foxglove opens."""
    # encode everything before writing, so a bad sample leaves `out` untouched
    encoded = sorted((encode(s, epoch_ns=epoch_ns) for s in samples), key=lambda e: e.log_time_ns)
    writer = Writer(out)
    writer.start(profile="", library="uavexplore")
    channels = _Channels(writer)
    for e in encoded:
        channels.add(e)
    if metadata:
        writer.add_metadata("mission", {k: str(v) for k, v in metadata.items()})
    if epoch_ns:
        writer.add_metadata("time_base", time_base(epoch_ns))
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
    refused (`full` says so). The file must not exist yet: a recording never overwrites one.
    Thread-safe; `chunks()` reads it back for a download at any time."""

    READ_BYTES = 1 << 20  # download block

    def __init__(self, path: Path, *, max_bytes: int, max_duration_s: float, chunk_bytes: int = 1 << 18,
                 epoch_ns: int = 0):
        self.path = Path(path)
        self.max_bytes = max_bytes
        self.max_duration_s = max_duration_s
        self.epoch_ns = epoch_ns
        self._lock = threading.Lock()
        self._file = open(self.path, "xb")  # never over another file: FileExistsError instead
        self._writer = Writer(self._file, chunk_size=chunk_bytes)
        self._writer.start(profile="", library="uavexplore")
        # first, so that a download of the recording in progress has it too
        self._writer.add_metadata("time_base", time_base(epoch_ns))
        self._channels = _Channels(self._writer)
        self._t0: float | None = None
        self.full = False  # a cap was reached: nothing more is written
        self.finished = False
        self.messages = 0

    def add(self, s: Sample) -> bool:
        """Write one sample; False when it is refused (a cap reached, or finished)."""
        with self._lock:
            if self.finished or self.full:
                return False  # refused before it is encoded: a full recording costs nothing
        e = encode(s, epoch_ns=self.epoch_ns)
        with self._lock:
            if self.finished or self.full:
                return False
            self._t0 = s.t if self._t0 is None else self._t0
            if self._file.tell() + len(e.data) > self.max_bytes or s.t - self._t0 > self.max_duration_s:
                self.full = True
                return False
            self._channels.add(e)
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


def mcap_bytes(samples: Iterable[Sample], *, metadata: dict[str, str] | None = None, epoch_ns: int = 0) -> bytes:
    """:func:`write_mcap` into memory (for the web download)."""
    buf = io.BytesIO()
    write_mcap(buf, samples, metadata=metadata, epoch_ns=epoch_ns)
    return buf.getvalue()


class Recorder:
    """Collects a mission's recording as samples, rate-limited on the simulated clock.

    Poses and transforms are kept at most every `1/pose_hz` s per topic (or child frame); clouds,
    grids, images, scans and paths when their `version` changed and at most every `1/cloud_hz`,
    `1/grid_hz`, `1/image_hz`, `1/scan_hz`, `1/path_hz` s; a pose or transform given a `version`
    (a constant one: an initial pose, a sensor mount) only when that changed; every log line.
    Memory stays bounded by the rates, whatever the tick rate of the caller, and an image is
    made (`make()`) only when it is due.
    """

    def __init__(self, *, pose_hz: float = 10.0, cloud_hz: float = 1.0, grid_hz: float = 1.0,
                 image_hz: float = 0.2, scan_hz: float = 1.0, path_hz: float = 0.5,
                 sink: Callable[[Sample], object] | None = None):
        self._period = {"pose": 1.0 / pose_hz, "cloud": 1.0 / cloud_hz, "grid": 1.0 / grid_hz,
                        "image": 1.0 / image_hz, "scan": 1.0 / scan_hz, "path": 1.0 / path_hz}
        self._last: dict[tuple[str, str], tuple[float, object]] = {}
        self._samples: list[Sample] = []
        # where samples go: kept in memory (samples()) by default, or handed on (McapStream.add)
        self._sink = self._samples.append if sink is None else sink

    def _due(self, kind: str, key: str, t: float, version: object = None) -> bool:
        last = self._last.get((kind, key))
        # the 1e-9 s slack keeps a rate exact when ticks add up to the period in floating point
        if last is not None and (t - last[0] < self._period[kind] - 1e-9 or (version is not None and version == last[1])):
            return False
        self._last[(kind, key)] = (t, version)
        return True

    def transform(self, t: float, parent: str, child: str, T: np.ndarray, *, version: object = None) -> None:
        if self._due("pose", "tf:" + child, t, version):
            self._sink(TransformSample(t, parent, child, np.array(T, dtype=float)))

    def pose(self, t: float, topic: str, frame_id: str, T: np.ndarray, *, version: object = None) -> None:
        if self._due("pose", topic, t, version):
            self._sink(PoseSample(t, topic, frame_id, np.array(T, dtype=float)))

    def cloud(self, t: float, topic: str, frame_id: str, points: np.ndarray, *, version: int,
              rgba: tuple[int, int, int, int] | None = None) -> None:
        if self._due("cloud", topic, t, version):
            self._sink(CloudSample(t, topic, frame_id, np.array(points, dtype=np.float32).reshape(-1, 3), rgba))

    def grid(self, t: float, topic: str, frame_id: str, grid: GridMap, data: np.ndarray, *, version: int) -> None:
        if self._due("grid", topic, t, version):
            self._sink(GridSample(t, topic, frame_id, grid, np.array(data, dtype=np.int8)))

    def image(self, t: float, topic: str, frame_id: str, make: Callable[[], np.ndarray], *, version: object,
              format: str = "jpeg", quality: int = 80) -> None:
        """`make()` returns the uint8 image to record; it is called only when one is due."""
        if self._due("image", topic, t, version):
            self._sink(ImageSample(t, topic, frame_id, make(), format, quality))

    def scan(self, t: float, topic: str, frame_id: str, ranges: np.ndarray, angle_min: float,
             angle_increment: float, *, version: object) -> None:
        if self._due("scan", topic, t, version):
            self._sink(ScanSample(t, topic, frame_id, np.array(ranges, dtype=np.float32), float(angle_min),
                                  float(angle_increment)))

    def path(self, t: float, topic: str, frame_id: str, points: np.ndarray, *, version: object) -> None:
        if self._due("path", topic, t, version):
            self._sink(PathSample(t, topic, frame_id, np.array(points, dtype=float)))

    def arena(self, t: float, topic: str, frame_id: str, area: tuple[float, float]) -> None:
        if self._due("path", topic, t, tuple(area)):
            self._sink(ArenaSample(t, topic, frame_id, (float(area[0]), float(area[1]))))

    def log(self, t: float, level: str, source: str, message: str) -> None:
        self._sink(LogSample(t, level, source, message))

    def samples(self) -> list[Sample]:
        """A copy of everything recorded so far in memory (the recording goes on; empty with a sink)."""
        return list(self._samples)


OBSTACLE_RGBA = (30, 200, 60, 255)  # the console's green obstacle cloud


@dataclass(frozen=True)
class Sensors:
    """The newest raw readings the mission took in: its latest processed colour and depth frames
    (app/interfaces.py ColorImage / DepthImage, or None) and each UGV's latest LaserScan."""
    color: object = None
    depth: object = None
    scans: dict = None


@dataclass(frozen=True)
class ImageOptions:
    """How camera images are recorded: at most `width` px wide, colour as JPEG of `quality`, depth as
    a TURBO-coloured JPEG over [0, `depth_range_m`] m."""
    width: int = 640
    quality: int = 75
    depth_range_m: float = 3.0


COLOR_TOPIC = "/uav/camera/color/compressed"
DEPTH_TOPIC = "/uav/camera/depth/compressed"


def thinned(points: np.ndarray, max_points: int) -> np.ndarray:
    """`points` (N, k) with at most `max_points` + 1 of them: every 2**j-th, and the last one. A power
    of two, so that the points kept stay the same from one call to the next while the path grows
    (a recorded path does not flicker), until the path doubles."""
    n = len(points)
    if n <= max_points:
        return points
    step = 1 << math.ceil(math.log2(n / max_points))
    kept = points[::step]
    return kept if (n - 1) % step == 0 else np.concatenate([kept, points[-1:]])


class SnapshotRecorder:
    """A mission's recording taken from its view snapshots (`Mission.snapshot()`), sensors and events.

    Topics: /tf with map -> uav/base_link, map -> NAME/base_link (each UGV's own localization
    during exploration), map -> NAME/ground_truth (the simulator's truth), and, when they change,
    the sensor mounts uav/base_link -> the camera frames and NAME/base_link -> NAME/base_scan;
    /arena (SceneUpdate of the site's survey area, once); NAME/initial_pose (the UAV's estimate,
    PoseInFrame, when it changes); /obstacles (PointCloud); /map (the merged Grid); /uav/path and
    /NAME/plan (PosesInFrame, when they change); the camera images (CompressedImage) and
    /NAME/scan (LaserScan) at their rates; /events (Log).
    """

    def __init__(self, *, sink: Callable[[Sample], object] | None = None, area: tuple[float, float] | None = None,
                 images: ImageOptions = ImageOptions(), path_max_points: int = 1000, **rates: float):
        self.recorder = Recorder(sink=sink, **rates)
        self.area = area
        self.path_max_points = path_max_points
        self.images = images
        self._last_seq = -1

    def add(self, t: float, snapshot: dict, events: list, sensors: Sensors | None = None) -> None:
        """One snapshot taken at simulated time `t` [s], the sensors' newest readings and the mission's
        events (already seen ones are skipped)."""
        rec = self.recorder
        if self.area is not None:
            rec.arena(t, "/arena", "map", self.area)
        rec.transform(t, "map", "uav/base_link", snapshot["T_map_uav"])
        for name, (x, y, yaw) in snapshot["ugv_truth"].items():
            rec.transform(t, "map", f"{name}/ground_truth", pose2d(x, y, yaw))
        for name, (x, y, yaw) in (snapshot.get("ugv_pose_estimate_live") or {}).items():
            rec.transform(t, "map", f"{name}/base_link", pose2d(x, y, yaw))
        for name, (x, y, yaw) in snapshot["ugv_estimate"].items():
            rec.pose(t, f"/{name}/initial_pose", "map", pose2d(x, y, yaw), version=(x, y, yaw))
        rec.cloud(t, "/obstacles", "map", snapshot["obstacle_cloud"], version=snapshot["obstacle_version"],
                  rgba=OBSTACLE_RGBA)
        if snapshot.get("merged_map") is not None:
            grid, data = snapshot["merged_map"]
            rec.grid(t, "/map", "map", grid, data, version=snapshot["map_version"])
        path = snapshot.get("uav_path")
        if path is not None and len(path):
            # it only grows: its length is its version; each message carries it whole (a PosesInFrame
            # is drawn alone), so at a bounded size, or the recording grows with the square of time
            rec.path(t, "/uav/path", "map", thinned(path, self.path_max_points), version=len(path))
        for name, plan in (snapshot.get("paths") or {}).items():
            plan = np.asarray(plan, dtype=float).reshape(-1, 2)
            rec.path(t, f"/{name}/plan", "map", plan, version=plan.tobytes())
        if sensors is not None:
            self._sensors(t, sensors)
        for e in events:
            if e.seq > self._last_seq:
                rec.log(e.t, e.level, e.source, e.message)
                self._last_seq = e.seq

    def _sensors(self, t: float, sensors: Sensors) -> None:
        rec, opt = self.recorder, self.images
        for frame, topic, depth in ((sensors.color, COLOR_TOPIC, False), (sensors.depth, DEPTH_TOPIC, True)):
            if frame is None:
                continue
            rec.transform(t, "uav/base_link", frame.frame_id, frame.T_uav_camera,
                          version=np.asarray(frame.T_uav_camera, float).tobytes())
            if depth:
                make = lambda f=frame: colorize_depth(f.depth, min_m=0.0, max_m=opt.depth_range_m, width_px=opt.width)
            else:
                make = lambda f=frame: fit_width(f.image, opt.width)[0]
            rec.image(t, topic, frame.frame_id, make, version=(frame.stamp_s, frame.seq), quality=opt.quality)
        for name, scan in (sensors.scans or {}).items():
            if scan is None:
                continue
            frame = f"{name}/base_scan"
            rec.transform(t, f"{name}/base_link", frame, scan.T_base_scan,
                          version=np.asarray(scan.T_base_scan, float).tobytes())
            rec.scan(t, f"/{name}/scan", frame, scan.ranges, scan.angle_min, scan.angle_increment,
                     version=scan.stamp_s)

    @staticmethod
    def topics(ugvs: Iterable[str]) -> dict[str, str]:
        """Every topic this records for UGVs named `ugvs`, with its schema name (without `foxglove.`)."""
        out = {"/tf": "FrameTransform", "/arena": "SceneUpdate", "/obstacles": "PointCloud", "/map": "Grid",
               "/uav/path": "PosesInFrame", COLOR_TOPIC: "CompressedImage", DEPTH_TOPIC: "CompressedImage",
               "/events": "Log"}
        for name in ugvs:
            out.update({f"/{name}/initial_pose": "PoseInFrame", f"/{name}/plan": "PosesInFrame",
                        f"/{name}/scan": "LaserScan"})
        return out

    @property
    def next_event(self) -> int:
        """The first event sequence number not recorded yet (for `Mission.events(since)`)."""
        return self._last_seq + 1

    @next_event.setter
    def next_event(self, seq: int) -> None:
        self._last_seq = seq - 1

    def samples(self) -> list[Sample]:
        return self.recorder.samples()
