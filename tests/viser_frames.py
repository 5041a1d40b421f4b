"""viser's WebSocket frames as its browser client reads them (viser/infra/_infra.py
`_message_producer`): a zstd-compressed msgpack list of messages whose numpy arrays are placeholders
(`{"__binary_index": i, "dtype": ...}`) into raw buffers appended after it, each 8-byte aligned.
`SceneState` applies them in order: what the page's 3D view holds of each scene node."""

from __future__ import annotations

from typing import Any

import msgspec
import numpy as np
import zstandard
from scipy.spatial.transform import Rotation


def messages(frame: bytes) -> list[dict[str, Any]]:
    """The messages of one server-to-client frame, arrays as numpy (flat, as the client's typed views)."""
    size, compressed = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
    inner = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(frame[16:16 + compressed],
                                                                          max_output_size=size))
    buffers, offset = [], 16 + compressed
    for n in inner["binaryBufferLengths"]:
        offset += (8 - offset % 8) % 8
        buffers.append(frame[offset:offset + n])
        offset += n

    def filled(v):
        if isinstance(v, dict):
            if "__binary_index" in v:
                return np.frombuffer(buffers[v["__binary_index"]], dtype=np.dtype(v["dtype"]))
            return {k: filled(x) for k, x in v.items()}
        if isinstance(v, list):
            return [filled(x) for x in v]
        return v

    return [filled(m) for m in inner["messages"]]


class SceneState:
    """The line-segment nodes a client was sent and not told to remove (name -> their props, as
    last updated), and each node's pose as last set (position, wxyz)."""

    def __init__(self) -> None:
        self.lines: dict[str, dict[str, Any]] = {}
        self.positions: dict[str, tuple[float, float, float]] = {}
        self.orientations: dict[str, tuple[float, float, float, float]] = {}
        self.frames = 0

    def add(self, frame: bytes | str) -> None:
        if isinstance(frame, str):  # viser sends binary frames only; a text one is not its scene
            return
        self.frames += 1
        for m in messages(frame):
            kind, name = m.get("type"), m.get("name")
            if kind == "LineSegmentsMessage":
                self.lines[name] = m["props"]
            elif kind == "SceneNodeUpdateMessage" and name in self.lines:
                self.lines[name] = {**self.lines[name], **m["updates"]}
            elif kind == "SetPositionMessage":
                self.positions[name] = tuple(m["position"])
            elif kind == "SetOrientationMessage":
                self.orientations[name] = tuple(m["wxyz"])
            elif kind == "RemoveSceneNodeMessage":
                self.lines = {n: p for n, p in self.lines.items() if n != name and not n.startswith(name + "/")}

    def segments(self, name: str) -> np.ndarray | None:
        """The node's segments (N, 2, 3) [m], None when the client has no such node."""
        props = self.lines.get(name)
        return None if props is None else np.asarray(props["points"], np.float32).reshape(-1, 2, 3)

    def in_map(self, name: str, points: np.ndarray) -> np.ndarray:
        """`points` (N, 3) of a child of root node `name` in world coordinates, by its pose as set."""
        w, x, y, z = self.orientations.get(name, (1.0, 0.0, 0.0, 0.0))
        R = Rotation.from_quat([x, y, z, w]).as_matrix()
        return np.asarray(points, float) @ R.T + np.asarray(self.positions.get(name, (0.0, 0.0, 0.0)), float)

    def colors(self, name: str) -> np.ndarray:
        return np.asarray(self.lines[name]["colors"], np.uint8).reshape(-1, 3)
