"""A mission recording (MCAP, app/export/mcap_sink.py) read back for a replay: the state at any time.

Both encodings the console has written are read: foxglove-sdk's protobuf messages (decoded with the
protobuf descriptors in the file's Schema records, through mcap-protobuf-support) and the JSON
messages of recordings made before them (JSON schemas, base64 bytes). Each message is read as the
same dict (protobuf fields by their names, bytes as base64, enums as numbers), so one reading
serves both.

:class:`RecordingIndex` reads the file once, chunk by chunk (one decompressed chunk in memory at a
time), and keeps per topic the log time and the place (chunk, position) of every message, plus
the few things a seek bar shows whole: the events, the UAV's path, the report's numbers over time
and the phases. `state(t)` then reads only the chunks that hold the latest message of each topic
at or before `t` (a few, kept in a small cache while the operator scrubs).

The index is bounded: at most `max_messages` messages are indexed (the recording's own caps keep a
console's files far below it); a longer file is indexed up to there and says so (`truncated`).
A file still being written (the current mission's) is read up to its last complete record.
On /tf, each child frame is its own topic ("/tf:uav/base_link"), since they share one channel.
The recording's arena (/arena, a foxglove.SceneUpdate, recorded once) is read with the index
(`arena`), so that a replay draws the arena it was recorded in, not the live one.
"""

from __future__ import annotations

import base64
import bisect
import io
import json
import os
import struct
import threading
from array import array
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from google.protobuf.json_format import MessageToDict
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from app.export.mcap_sink import LOG_LEVEL
from pipeline.frames import GridMap

LEVEL_NAME = {v.value: k for k, v in LOG_LEVEL.items()}  # foxglove.LogLevel's numbers, in both encodings
MAGIC = b"\x89MCAP0\r\n"
MAX_MESSAGES = 2_000_000  # ~40 MB of index at most
MAX_EVENTS = 5000
MAX_PATH_POINTS = 4000  # the UAV path kept for drawing; a longer flight is thinned evenly
CHUNK_CACHE = 4  # decompressed chunks kept while scrubbing
STATUS_TOPIC, REPORT_TOPIC = "/console/status", "/console/report"
ARENA_TOPIC = "/arena"


class RecordingError(ValueError):
    """The file is not an MCAP recording this console can replay."""


@dataclass
class _Topic:
    times: array = field(default_factory=lambda: array("q"))  # log time [ns]
    chunks: array = field(default_factory=lambda: array("i"))  # chunk number, -1: a top-level message
    places: array = field(default_factory=lambda: array("q"))  # position in the chunk, or file offset


def _matrix(translation: dict, rotation: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([rotation["x"], rotation["y"], rotation["z"], rotation["w"]]).as_matrix()
    T[:3, 3] = (translation["x"], translation["y"], translation["z"])
    return T


def pose2d_of(T: np.ndarray) -> tuple[float, float, float]:
    """(x [m], y [m], yaw [rad]) of a 4x4 pose."""
    return float(T[0, 3]), float(T[1, 3]), float(np.arctan2(T[1, 0], T[0, 0]))


def cloud_points(msg: dict) -> np.ndarray:
    """A foxglove.PointCloud (as read: bytes in base64) as (N, 3) float32 x, y, z in its frame."""
    raw = base64.b64decode(msg["data"])
    stride = int(msg["point_stride"])
    offsets = {f["name"]: int(f["offset"]) for f in msg["fields"]}
    n = len(raw) // stride if stride else 0
    rec = np.frombuffer(raw[:n * stride], dtype=np.uint8).reshape(n, stride)
    return np.stack([rec[:, offsets[k]:offsets[k] + 4].copy().view("<f4")[:, 0] for k in "xyz"], axis=1)


def grid_of(msg: dict) -> tuple[GridMap, np.ndarray]:
    """A foxglove.Grid (as read, one int8 occupancy field) as (GridMap, (H, W) int8)."""
    data = np.frombuffer(base64.b64decode(msg["data"]), dtype=np.int8)
    w = int(msg["column_count"])
    h = len(data) // max(w, 1)
    p = msg["pose"]["position"]
    grid = GridMap((float(p["x"]), float(p["y"])), float(msg["cell_size"]["x"]), w, h)
    return grid, data[:w * h].reshape(h, w).copy()


@dataclass(frozen=True)
class ReplayState:
    """The recording at `t` [s from its start]: the latest message of each topic at or before it."""
    t: float
    transforms: dict[str, np.ndarray]  # child frame -> T_map_child (4x4)
    poses: dict[str, np.ndarray]  # topic -> pose (4x4), e.g. /robot_1/initial_pose
    obstacles: np.ndarray  # (N, 3) float32 in map
    grid: tuple[GridMap, np.ndarray] | None  # the merged map, None before it exists
    status: dict | None  # /console/status
    report: dict | None  # /console/report
    events: list[dict]  # every event at or before t (oldest first)
    uav_path: np.ndarray  # (K, 3) the UAV's recorded positions up to t
    versions: dict[str, int]  # topic -> the index of the message shown (changes when it does)
    arena: dict | None = None  # the recorded arena (foxglove.SceneUpdate, RecordingIndex.arena)


class RecordingIndex:
    """The index of one MCAP file (see the module's docstring); thread-safe `state(t)`."""

    def __init__(self, path: Path, *, max_messages: int = MAX_MESSAGES):
        self.path = Path(path)
        self.max_messages = max_messages
        self.truncated = False
        self.metadata: dict[str, str] = {}
        self._file = open(self.path, "rb")
        try:
            self._topics: dict[str, _Topic] = {}
            self._chunks = array("q")  # file offset of each chunk record
            self._channels: dict[int, Channel] = {}
            self._schemas: dict[int, Schema] = {}
            self._decoders = DecoderFactory()
            self._events: list[tuple[int, dict]] = []
            self._path_t: list[int] = []
            self._path_xyz: list[tuple[float, float, float]] = []
            self._path_every = 1
            self._path_seen = 0
            self.series: list[dict] = []  # the report's numbers over time, for plots
            self.phases: list[tuple[float, str]] = []  # (t [s], phase) at each change of phase
            self.messages = 0
            self._scan()
        except Exception:
            self._file.close()
            raise
        if self.messages == 0:
            self._file.close()
            raise RecordingError(f"{self.path.name}: no messages recorded")
        ends = [tp.times[-1] for tp in self._topics.values()]
        # the seek bar starts at the launch (the first status): the events logged while the
        # console sat idle before it are recorded at their own, earlier times
        status = self._topics.get(STATUS_TOPIC)
        starts = [status.times[0]] if status is not None else [tp.times[0] for tp in self._topics.values()]
        self.start_ns, self.end_ns = min(starts), max(ends)
        self._rel()
        self._cache: OrderedDict[int, list] = OrderedDict()
        self._lock = threading.Lock()
        # the recorded arena (foxglove.SceneUpdate), None in a recording without one: its last message
        self.arena: dict | None = None
        if ARENA_TOPIC in self._topics:
            self.arena = self._message(ARENA_TOPIC, len(self._topics[ARENA_TOPIC].times) - 1)

    # --- the one pass ---------------------------------------------------------------------------

    def _scan(self) -> None:
        f = self._file
        size = os.fstat(f.fileno()).st_size
        if f.read(8) != MAGIC:
            raise RecordingError(f"{self.path.name}: not an MCAP file (bad magic)")
        while True:
            pos = f.tell()
            head = f.read(9)
            if len(head) < 9:
                break
            opcode, length = struct.unpack("<BQ", head)
            if pos + 9 + length > size:  # a record still being written
                break
            if opcode == Opcode.DATA_END:
                break
            if opcode == Opcode.CHUNK:
                chunk = Chunk.read(ReadDataStream(io.BytesIO(f.read(length))))
                number = len(self._chunks)
                self._chunks.append(pos)
                k = 0
                for record in breakup_chunk(chunk):
                    if isinstance(record, Channel):
                        self._channels[record.id] = record
                    elif isinstance(record, Schema):
                        self._schemas[record.id] = record
                    elif isinstance(record, Message):
                        if not self._add(record, number, k):
                            return
                    k += 1
            elif opcode == Opcode.CHANNEL:
                c = Channel.read(ReadDataStream(io.BytesIO(f.read(length))))
                self._channels[c.id] = c
            elif opcode == Opcode.SCHEMA:
                schema = Schema.read(ReadDataStream(io.BytesIO(f.read(length))))
                self._schemas[schema.id] = schema
            elif opcode == Opcode.MESSAGE:
                m = Message.read(ReadDataStream(io.BytesIO(f.read(length))), length)
                if not self._add(m, -1, pos):
                    return
            elif opcode == Opcode.METADATA:
                md = Metadata.read(ReadDataStream(io.BytesIO(f.read(length))))
                self.metadata.update(md.metadata)
            else:
                f.seek(length, 1)

    def _add(self, m: Message, chunk: int, place: int) -> bool:
        if self.messages >= self.max_messages:
            self.truncated = True
            return False
        channel = self._channels.get(m.channel_id)
        if channel is None:
            return True  # a message before its channel: not a file this writer makes; skipped
        topic = key = channel.topic
        if topic == "/tf":
            child, xyz = self._transform_head(m)
            key = "/tf:" + child
            if child == "uav/base_link":
                self._path(m.log_time, xyz)
        elif topic == "/events" and len(self._events) < MAX_EVENTS:
            msg = self._decode(m)
            self._events.append((m.log_time, {"level": LEVEL_NAME.get(msg.get("level"), "info"), "source": msg.get("name", ""),
                                              "message": msg.get("message", "")}))
        elif topic == REPORT_TOPIC:
            self.series.append({"t_ns": m.log_time, **_numbers(self._decode(m))})
        elif topic == STATUS_TOPIC:
            phase = self._decode(m).get("phase")
            if not self.phases or self.phases[-1][1] != phase:
                self.phases.append((m.log_time, phase))
        tp = self._topics.setdefault(key, _Topic())
        tp.times.append(m.log_time)
        tp.chunks.append(chunk)
        tp.places.append(place)
        self.messages += 1
        return True

    def _path(self, t_ns: int, xyz: tuple[float, float, float]) -> None:
        """Keep every `_path_every`-th UAV position; halve the kept ones when there are too many."""
        self._path_seen += 1
        if (self._path_seen - 1) % self._path_every:
            return
        self._path_t.append(t_ns)
        self._path_xyz.append(xyz)
        if len(self._path_t) > MAX_PATH_POINTS:
            self._path_t, self._path_xyz = self._path_t[::2], self._path_xyz[::2]
            self._path_every *= 2

    def _rel(self) -> None:
        """Times in the series, phases and events as seconds from the recording's start."""
        s = self.start_ns
        for row in self.series:
            row["t"] = round((row.pop("t_ns") - s) * 1e-9, 3)
        self.phases = [(round((t - s) * 1e-9, 3), p) for t, p in self.phases]
        self._event_t = [t for t, _ in self._events]
        for t, e in self._events:
            e["t"] = round((t - s) * 1e-9, 3)
        self._path_arr = np.array(self._path_xyz, dtype=float).reshape(-1, 3)

    # --- reading --------------------------------------------------------------------------------

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9

    @property
    def topics(self) -> dict[str, int]:
        """Indexed topic -> message count."""
        return {k: len(v.times) for k, v in sorted(self._topics.items())}

    def close(self) -> None:
        with self._lock:  # not under a state() that is reading
            self._file.close()

    def _chunk_records(self, number: int) -> list:
        records = self._cache.get(number)
        if records is None:
            self._file.seek(self._chunks[number])
            _, length = struct.unpack("<BQ", self._file.read(9))
            records = breakup_chunk(Chunk.read(ReadDataStream(io.BytesIO(self._file.read(length)))))
            self._cache[number] = records
            while len(self._cache) > CHUNK_CACHE:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(number)
        return records

    def _message(self, key: str, i: int) -> dict:
        tp = self._topics[key]
        chunk, place = tp.chunks[i], tp.places[i]
        if chunk < 0:
            self._file.seek(place)
            _, length = struct.unpack("<BQ", self._file.read(9))
            m = Message.read(ReadDataStream(io.BytesIO(self._file.read(length))), length)
        else:
            m = self._chunk_records(chunk)[place]
        return self._decode(m)

    def _parsed(self, m: Message):
        """A message as its channel encodes it: a dict (JSON) or a protobuf message."""
        channel = self._channels[m.channel_id]
        if channel.message_encoding == "json":
            return json.loads(m.data)
        decode = self._decoders.decoder_for(channel.message_encoding, self._schemas.get(channel.schema_id))
        if decode is None:
            raise RecordingError(f"{self.path.name}: {channel.topic} is {channel.message_encoding!r} "
                                 "without a schema this console reads (json, or protobuf with its descriptors)")
        return decode(m.data)

    def _decode(self, m: Message) -> dict:
        """A message as a dict, whichever encoding its channel has (see the module's docstring)."""
        msg = self._parsed(m)
        if isinstance(msg, dict):
            return msg
        return MessageToDict(msg, preserving_proto_field_name=True, use_integers_for_enums=True,
                             always_print_fields_with_no_presence=True)

    def _transform_head(self, m: Message) -> tuple[str, tuple[float, float, float]]:
        """A FrameTransform's child frame and translation, read without the dict: the index reads
        every /tf message of the file."""
        msg = self._parsed(m)
        if isinstance(msg, dict):
            tr = msg["translation"]
            return msg["child_frame_id"], (tr["x"], tr["y"], tr["z"])
        tr = msg.translation
        return msg.child_frame_id, (tr.x, tr.y, tr.z)

    def _latest(self, key: str, t_ns: int) -> int:
        """Index of the last message of `key` at or before t_ns (-1: none yet)."""
        return bisect.bisect_right(self._topics[key].times, t_ns) - 1

    def clamp(self, t: float) -> float:
        return min(max(float(t), 0.0), self.duration_s)

    def state(self, t: float) -> ReplayState:
        """The recording at `t` [s from its start], clamped into its time range."""
        t = self.clamp(t)
        t_ns = self.start_ns + int(round(t * 1e9))
        with self._lock:
            if self._file.closed:
                raise RecordingError(f"{self.path.name}: the replay was closed")
            latest = {k: self._latest(k, t_ns) for k in self._topics if _shown(k)}
            latest = {k: i for k, i in latest.items() if i >= 0}
            msgs = {k: self._message(k, i) for k, i in latest.items()}
        transforms = {k[4:]: _matrix(m["translation"], m["rotation"]) for k, m in msgs.items() if k.startswith("/tf:")}
        poses = {k: _matrix(m["pose"]["position"], m["pose"]["orientation"]) for k, m in msgs.items()
                 if k.endswith("/initial_pose")}
        cloud = cloud_points(msgs["/obstacles"]) if "/obstacles" in msgs else np.zeros((0, 3), np.float32)
        grid = grid_of(msgs["/map"]) if "/map" in msgs else None
        n_events = bisect.bisect_right(self._event_t, t_ns)
        n_path = bisect.bisect_right(self._path_t, t_ns)
        return ReplayState(t=t, transforms=transforms, poses=poses, obstacles=cloud, grid=grid,
                           status=msgs.get(STATUS_TOPIC), report=msgs.get(REPORT_TOPIC),
                           events=[e for _, e in self._events[:n_events]], uav_path=self._path_arr[:n_path],
                           versions=latest, arena=self.arena)


def arena_bounds(update: dict | None) -> tuple[float, float, float, float] | None:
    """(xmin, ymin, xmax, ymax) [m] of a SceneUpdate's cubes and line points, None if it has none."""
    xs, ys = [], []
    for entity in (update or {}).get("entities", []):
        for cube in entity.get("cubes", []):
            p, s = cube["pose"]["position"], cube["size"]
            xs += [p["x"] - s["x"] / 2, p["x"] + s["x"] / 2]
            ys += [p["y"] - s["y"] / 2, p["y"] + s["y"] / 2]
        for line in entity.get("lines", []):
            o = line.get("pose", {}).get("position", {"x": 0.0, "y": 0.0})
            xs += [o["x"] + q["x"] for q in line.get("points", [])]
            ys += [o["y"] + q["y"] for q in line.get("points", [])]
    if not xs:
        return None
    return float(min(xs)), float(min(ys)), float(max(xs)), float(max(ys))


def _shown(key: str) -> bool:
    """A topic the replay shows from its latest message (the others, images and scans among them, are not read)."""
    return key.startswith("/tf:") or key.endswith("/initial_pose") or key in (
        "/obstacles", "/map", STATUS_TOPIC, REPORT_TOPIC)


def _numbers(report: dict) -> dict:
    """The report's numbers a plot follows: coverage [0..1], UGV pose errors [m], obstacles found."""
    ugvs = [u.get("position_error_m") for u in (report.get("localization") or {}).get("ugvs", [])]
    ugvs = [e for e in ugvs if e is not None]
    ex = report.get("exploration") or {}
    ob = report.get("obstacles") or {}
    return {"coverage": ex.get("coverage"), "pose_error_mean_m": float(np.mean(ugvs)) if ugvs else None,
            "pose_error_max_m": max(ugvs) if ugvs else None, "obstacles_detected": ob.get("detected_count"),
            "obstacle_error_m": ob.get("mean_center_error_m")}
