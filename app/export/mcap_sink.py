"""The MCAP/Foxglove sink: samples (app/samples.py) as foxglove-sdk's own messages
(`foxglove.messages`, protobuf-encoded, with the SDK's schemas), written to an MCAP file as the
mission runs (:class:`McapStream`) or at once (:func:`write_mcap`), and served live by the
Foxglove server (app/web/foxglove_live.py): :func:`encode` is the one way a sample becomes a
Foxglove message. Topics no foxglove message fits (the console's status and report,
app/export/console_topics.py) stay JSON under their own JSON schema.

Foxglove opens the file with no extra definitions; `mcap` readers decode it with the protobuf
descriptors in its Schema records (app/replay/reader.py does, through mcap-protobuf-support).

Time base: a message's log time and its `timestamp` are `epoch_ns` + its mission time, the epoch
being the wall clock (UTC) at the mission's launch minus the mission time then: the log times are
wall-clock UTC from the launch on (Foxglove shows the date it flew) and advance with mission time,
so they stay monotone at any simulated speed, and mission time = log time - epoch_ns exactly. The
`time_base` metadata record, written first, says so and holds the epoch.

Files are written by the SDK's writer (`foxglove.open_mcap`), one foxglove Context per file, with
each message's log time given explicitly; :class:`McapStream` opens the file itself (exclusively:
a recording never overwrites one) and hands it to the writer, so that it knows the file's
position for the size cap and can end a download of the recording in progress at the last
record written (`chunks`).
"""

from __future__ import annotations

import io
import json
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import cv2
import foxglove
import foxglove.messages as fm
import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer

from app.samples import (SAMPLE_TYPES, ArenaSample, CloudSample, GridSample, ImageSample, JsonSample, LogSample,
                         OdometrySample, PathSample, PoseSample, Sample, ScanSample, TransformSample, quaternion,
                         topic_of)

LOG_LEVEL = {"debug": fm.LogLevel.Debug, "info": fm.LogLevel.Info, "warning": fm.LogLevel.Warning,
             "error": fm.LogLevel.Error, "fatal": fm.LogLevel.Fatal}
_F32, _U8, _I8 = (fm.PackedElementFieldNumericType.Float32, fm.PackedElementFieldNumericType.Uint8,
                  fm.PackedElementFieldNumericType.Int8)
_IDENTITY = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
ARENA_FLOOR_RGBA = fm.Color(r=0.55, g=0.55, b=0.55, a=0.35)
ARENA_EDGE_RGBA = fm.Color(r=0.95, g=0.75, b=0.2, a=1.0)
ARENA_EDGE_HEIGHT_M = 0.05  # the boundary is drawn as a low kerb: the mission knows no wall height


def log_time_ns(t: float, epoch_ns: int = 0) -> int:
    """A mission time `t` [s] on the recording's time base [ns] (integer sum: no float rounding at epoch scale)."""
    return epoch_ns + max(int(round(t * 1e9)), 0)


def _stamp(ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _translation_rotation(T: np.ndarray) -> tuple[fm.Vector3, fm.Quaternion]:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"a transform must be 4x4, got shape {T.shape}")
    x, y, z, w = quaternion(T)
    return (fm.Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            fm.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)))


def _pose(T: np.ndarray) -> fm.Pose:
    position, orientation = _translation_rotation(T)
    return fm.Pose(position=position, orientation=orientation)


def _origin(x: float = 0.0, y: float = 0.0) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=float(x), y=float(y), z=0.0), orientation=_IDENTITY)


def _arena(s: ArenaSample, stamp: fm.Timestamp) -> fm.SceneUpdate:
    w, h = (float(v) for v in s.area)
    floor = fm.CubePrimitive(pose=fm.Pose(position=fm.Vector3(x=w / 2, y=h / 2, z=-0.005), orientation=_IDENTITY),
                             size=fm.Vector3(x=w, y=h, z=0.01), color=ARENA_FLOOR_RGBA)
    edge = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineLoop, pose=_origin(), thickness=0.02,
                            scale_invariant=False, color=ARENA_EDGE_RGBA,
                            points=[fm.Point3(x=x, y=y, z=ARENA_EDGE_HEIGHT_M)
                                    for x, y in ((0.0, 0.0), (w, 0.0), (w, h), (0.0, h))])
    entity = fm.SceneEntity(timestamp=stamp, frame_id=s.frame_id, id="survey_area", lifetime=fm.Duration(sec=0, nsec=0),
                            frame_locked=True, cubes=[floor], lines=[edge])
    return fm.SceneUpdate(entities=[entity])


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



def _message(s: Sample, stamp: fm.Timestamp):
    """The foxglove message of one sample (not a JsonSample), stamped `stamp`."""
    if isinstance(s, TransformSample):
        translation, rotation = _translation_rotation(s.T)
        return fm.FrameTransform(timestamp=stamp, parent_frame_id=s.parent, child_frame_id=s.child,
                                 translation=translation, rotation=rotation)
    if isinstance(s, PoseSample):
        return fm.PoseInFrame(timestamp=stamp, frame_id=s.frame_id, pose=_pose(s.T))
    if isinstance(s, OdometrySample):
        return fm.Odometry(timestamp=stamp, frame_id=s.frame_id, body_frame_id=s.child_frame_id, pose=_pose(s.T),
                           linear_velocity=fm.Vector3(x=float(s.v), y=0.0, z=0.0),
                           angular_velocity=fm.Vector3(x=0.0, y=0.0, z=float(s.w)))
    if isinstance(s, CloudSample):
        pts = np.asarray(s.points, dtype=np.float32).reshape(-1, 3)
        fields = [fm.PackedElementField(name=n, offset=4 * i, type=_F32) for i, n in enumerate("xyz")]
        if s.rgba is None:
            stride, payload = 12, pts.tobytes()
        else:
            rec = np.empty(len(pts), dtype=[("xyz", "<f4", 3), ("rgba", "u1", 4)])
            rec["xyz"], rec["rgba"] = pts, s.rgba
            fields += [fm.PackedElementField(name=n, offset=12 + i, type=_U8)
                       for i, n in enumerate(("red", "green", "blue", "alpha"))]
            stride, payload = 16, rec.tobytes()
        return fm.PointCloud(timestamp=stamp, frame_id=s.frame_id, pose=_origin(), point_stride=stride,
                             fields=fields, data=payload)
    if isinstance(s, GridSample):
        data = np.asarray(s.data, dtype=np.int8)
        if data.shape != s.grid.shape:
            raise ValueError(f"grid data shape {data.shape} does not match the GridMap {s.grid.shape}")
        g = s.grid
        return fm.Grid(timestamp=stamp, frame_id=s.frame_id, pose=_origin(*g.origin), column_count=g.width,
                       cell_size=fm.Vector2(x=g.resolution, y=g.resolution), row_stride=g.width, cell_stride=1,
                       fields=[fm.PackedElementField(name="occupancy", offset=0, type=_I8)],
                       data=np.ascontiguousarray(data).tobytes())
    if isinstance(s, LogSample):
        return fm.Log(timestamp=stamp, level=LOG_LEVEL.get(s.level, fm.LogLevel.Unknown), message=s.message,
                      name=s.source, file="", line=0)
    if isinstance(s, ImageSample):
        return fm.CompressedImage(timestamp=stamp, frame_id=s.frame_id, format=s.format,
                                  data=_compressed(s.image, s.format, s.quality))
    if isinstance(s, ScanSample):
        r = np.asarray(s.ranges, dtype=float).ravel()
        return fm.LaserScan(timestamp=stamp, frame_id=s.frame_id, pose=_origin(), start_angle=float(s.angle_min),
                            end_angle=float(s.angle_min + s.angle_increment * max(len(r) - 1, 0)),
                            ranges=[float(v) for v in r], intensities=[])
    if isinstance(s, PathSample):
        pts = np.asarray(s.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] not in (2, 3):
            raise ValueError(f"a path must be (N, 2) or (N, 3), got shape {pts.shape}")
        z = pts[:, 2] if pts.shape[1] == 3 else np.zeros(len(pts))
        poses = [fm.Pose(position=fm.Vector3(x=float(x), y=float(y), z=float(zz)), orientation=_IDENTITY)
                 for (x, y), zz in zip(pts[:, :2], z)]
        return fm.PosesInFrame(timestamp=stamp, frame_id=s.frame_id, poses=poses)
    if isinstance(s, ArenaSample):
        return _arena(s, stamp)
    raise TypeError(f"not a recording sample: {type(s).__name__}")


@dataclass(frozen=True)
class Encoded:
    """One sample as a Foxglove message: `data` in `message_encoding` (protobuf, or json for a
    JsonSample) on `topic` under `schema`, at `log_time_ns` on the recording's time base."""
    log_time_ns: int
    topic: str
    schema: foxglove.Schema
    message_encoding: str
    data: bytes


def json_schema(schema: dict) -> foxglove.Schema:
    """A JSON schema (its "title" names it) as the Schema of a JSON channel."""
    return foxglove.Schema(name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode())


def encode(s: Sample, *, epoch_ns: int = 0) -> Encoded:
    """The one encoding of a sample (MCAP files and the live Foxglove server); TypeError / ValueError
    for a bad one. `epoch_ns` is the time base (see the module doc); 0 keeps mission time."""
    if not isinstance(s, SAMPLE_TYPES):
        raise TypeError(f"not a recording sample: {type(s).__name__}")
    ns = log_time_ns(s.t, epoch_ns)
    if isinstance(s, JsonSample):
        return Encoded(ns, s.topic, json_schema(s.schema), "json",
                       json.dumps(s.message, separators=(",", ":")).encode())
    msg = _message(s, _stamp(ns))
    return Encoded(ns, topic_of(s), msg.get_schema(), "protobuf", msg.encode())


class _Channels:
    """A foxglove Context's channels, one per topic, opened on first use; every sink of the
    Context (an MCAP writer) gets each message at its explicit log time."""

    def __init__(self, context: foxglove.Context):
        self.context = context
        self._channels: dict[str, foxglove.Channel] = {}

    def log(self, e: Encoded) -> None:
        channel = self._channels.get(e.topic)
        if channel is None:
            channel = foxglove.Channel(e.topic, schema=e.schema, message_encoding=e.message_encoding,
                                       context=self.context)
            self._channels[e.topic] = channel
        channel.log(e.data, log_time=e.log_time_ns)


def _open_writer(out: BinaryIO, chunk_bytes: int = 1 << 18) -> tuple[foxglove.mcap.MCAPWriter, _Channels]:
    context = foxglove.Context()  # its own: nothing logged elsewhere in the process gets in
    options = foxglove.mcap.MCAPWriteOptions(chunk_size=chunk_bytes, profile="")
    return foxglove.open_mcap(out, context=context, writer_options=options), _Channels(context)


FORMAT = "foxglove-protobuf"  # the `time_base` metadata's `format`; recordings before it had none (JSON)


def time_base(epoch_ns: int) -> dict[str, str]:
    """The `time_base` metadata: what the log times are and how to get mission time back."""
    return {"epoch_ns": str(epoch_ns), "clock": "wall" if epoch_ns else "mission", "format": FORMAT,
            "log_time": "epoch_ns + mission time: the wall clock (UTC) at the launch, advancing with mission time",
            "timestamp": "the message's `timestamp` fields equal its log time",
            "mission_time": "log_time - epoch_ns (simulated seconds on the embedded simulator)"}


def write_mcap(out: BinaryIO, samples: Iterable[Sample], *, metadata: dict[str, str] | None = None,
               epoch_ns: int = 0) -> None:
    """Write `samples` (any order; written by time) to `out` as an MCAP file Foxglove opens."""
    # encode everything before writing, so a bad sample leaves `out` untouched
    encoded = sorted((encode(s, epoch_ns=epoch_ns) for s in samples), key=lambda e: e.log_time_ns)
    writer, channels = _open_writer(out)
    writer.write_metadata("time_base", time_base(epoch_ns))
    for e in encoded:
        channels.log(e)
    if metadata:
        writer.write_metadata("mission", {k: str(v) for k, v in metadata.items()})
    writer.close()


def mcap_bytes(samples: Iterable[Sample], *, metadata: dict[str, str] | None = None, epoch_ns: int = 0) -> bytes:
    """:func:`write_mcap` into memory."""
    buf = io.BytesIO()
    write_mcap(buf, samples, metadata=metadata, epoch_ns=epoch_ns)
    return buf.getvalue()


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
        self._writer, self._channels = _open_writer(self._file, chunk_bytes)
        # first, so that a download of the recording in progress has it too
        self._writer.write_metadata("time_base", time_base(epoch_ns))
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
            self._channels.log(e)
            self.messages += 1
            return True

    def finish(self, metadata: dict[str, str] | None = None) -> None:
        """Write the summary and close the file (it stays: recordings are never deleted)."""
        with self._lock:
            if self.finished:
                return
            if metadata:
                self._writer.write_metadata("mission", {k: str(v) for k, v in metadata.items()})
            self._writer.close()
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
