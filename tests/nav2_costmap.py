"""A costmap-like consumer: nav2's ObstacleLayer rules applied to a sensor_msgs/PointCloud2, to
check that what the console publishes for nav2 is marked with the README's settings.

The rules, from ros-navigation/navigation2 (nav2_costmap_2d/src/observation_buffer.cpp and
plugins/obstacle_layer.cpp, branches kilted, jazzy, lyrical and main):

- ObservationBuffer::bufferCloud: the sensor origin is the origin of `sensor_frame` (the cloud's
  frame_id when empty) in the costmap's global frame; the cloud goes into the global frame and
  keeps the points with the source's min_obstacle_height <= z <= max_obstacle_height (defaults
  0.0 and 0.0: every nav2_params.yaml source sets max_obstacle_height 2.0).
- ObstacleLayer::updateBounds drops points below the layer's min_obstacle_height (0.0) or above
  its max_obstacle_height (2.0), then, by release:
  * kilted: the 3D squared distance from the origin must be < obstacle_max_range^2 (2.5 m) and
    >= obstacle_min_range^2 (0.0), and the point inside the costmap;
  * jazzy, lyrical and main: the origin itself must be inside the costmap (else the whole observation is
    skipped), the point inside it, its planar world distance <= obstacle_max_range, and its
    distance in cells, int(hypot(dx, dy)), <= cellDistance(obstacle_max_range) = ceil(r / res).
  A point that passes marks its cell LETHAL. `lethal` applies the rules of both: a point marks only
  when every release would mark it.

Run as a module it is a plain rclpy subscriber in a process of its own, subscribed as nav2's
obstacle layer subscribes (SensorDataQoS, depth 50: best effort, volatile): it prints one JSON line
for the first cloud it gets and exits.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
import threading
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import yaml  # a dependency of ros-rclpy, which every user of this module has

RELEASES = ("kilted", "jazzy")  # jazzy's rules are lyrical's and main's


@dataclass(frozen=True)
class Source:
    """An observation source's parameters, nav2's defaults unless set."""
    min_obstacle_height: float = 0.0
    max_obstacle_height: float = 0.0
    obstacle_max_range: float = 2.5
    obstacle_min_range: float = 0.0


def readme_source() -> dict:
    """The nav2 observation source of the README (section "nav2"), as its YAML snippet has it."""
    text = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    snippet = re.search(r"```yaml\n(global_costmap:.*?)```", text, re.S)
    assert snippet is not None, "the README's nav2 snippet"
    layer = yaml.safe_load(snippet.group(1))["global_costmap"]["global_costmap"]["ros__parameters"]["uav_obstacle_layer"]
    return layer[layer["observation_sources"]]


# the README's source in the global costmap; in a local costmap its range at the default (2.5 m)
GLOBAL_SOURCE = Source(**{f.name: readme_source()[f.name] for f in fields(Source) if f.name in readme_source()})
LOCAL_SOURCE = dataclasses.replace(GLOBAL_SOURCE, obstacle_max_range=Source().obstacle_max_range)


@dataclass(frozen=True)
class Costmap:
    """A costmap's geometry in its global frame: lower-left corner `origin` [m], `size` in cells."""
    origin: tuple[float, float]
    size: tuple[int, int]
    resolution: float = 0.05

    @classmethod
    def around(cls, x: float, y: float, width_m: float, height_m: float, resolution: float = 0.05) -> Costmap:
        """A rolling window of width_m x height_m [m] centred on (x, y), as the local costmap's."""
        return cls((x - width_m / 2, y - height_m / 2), (round(width_m / resolution), round(height_m / resolution)),
                   resolution)

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Costmap2D::worldToMap: (mx, my) of each point (N, 2), and which are inside."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        rel = (xy - np.asarray(self.origin)) / self.resolution
        m = np.floor(rel).astype(np.int64)  # (int) of a non-negative value
        inside = (rel >= 0).all(axis=1) & (m[:, 0] < self.size[0]) & (m[:, 1] < self.size[1])
        return m, inside


def cloud_points(fields: list, data: bytes, point_step: int, width: int, height: int,
                 is_bigendian: bool) -> np.ndarray:
    """(N, 3) float32 x y z of a PointCloud2 from its fields (float32 x, y, z at their offsets)."""
    offsets = {f.name: f.offset for f in fields}
    dtype = np.dtype({"names": ["x", "y", "z"], "formats": [(">f4" if is_bigendian else "<f4")] * 3,
                      "offsets": [offsets["x"], offsets["y"], offsets["z"]], "itemsize": point_step})
    a = np.frombuffer(bytes(data), dtype=dtype, count=width * height)
    return np.stack([a["x"], a["y"], a["z"]], axis=1).astype(np.float64)


def lethal(points: np.ndarray, T_global_cloud: np.ndarray, T_global_sensor: np.ndarray, source: Source,
           costmap: Costmap, *, layer_min_z: float = 0.0, layer_max_z: float = 2.0,
           release: str | None = None) -> np.ndarray:
    """The (size_y, size_x) bool mask of the cells the obstacle layer marks LETHAL from `points`
    (N, 3) in the cloud's frame; T_global_cloud and T_global_sensor (4x4) are what TF gives at the
    cloud's stamp. `release` one of RELEASES, None: marked by every release."""
    if release is None:
        out = np.ones((costmap.size[1], costmap.size[0]), bool)
        for r in RELEASES:
            out &= lethal(points, T_global_cloud, T_global_sensor, source, costmap, layer_min_z=layer_min_z,
                          layer_max_z=layer_max_z, release=r)
        return out
    origin = np.asarray(T_global_sensor, float)[:3, 3]
    p = np.asarray(points, float).reshape(-1, 3) @ np.asarray(T_global_cloud)[:3, :3].T + np.asarray(T_global_cloud)[:3, 3]
    p = p[(p[:, 2] >= source.min_obstacle_height) & (p[:, 2] <= source.max_obstacle_height)]  # bufferCloud
    p = p[(p[:, 2] >= layer_min_z) & (p[:, 2] <= layer_max_z)]
    mask = np.zeros((costmap.size[1], costmap.size[0]), bool)
    cells, inside = costmap.cells(p[:, :2])
    if release == "kilted":
        d2 = ((p - origin) ** 2).sum(axis=1)
        keep = inside & (d2 < source.obstacle_max_range ** 2) & (d2 >= source.obstacle_min_range ** 2)
    else:
        o_cell, o_inside = costmap.cells(origin[None, :2])
        if not o_inside[0]:
            return mask  # "Sensor origin is out of map bounds": the whole observation skipped
        d2 = ((p[:, :2] - origin[:2]) ** 2).sum(axis=1)
        dist_cells = np.floor(np.hypot(*(cells - o_cell[0]).T)).astype(np.int64)
        keep = inside & (d2 <= source.obstacle_max_range ** 2) & (d2 >= source.obstacle_min_range ** 2) \
            & (dist_cells <= math.ceil(source.obstacle_max_range / costmap.resolution)) \
            & (dist_cells >= math.ceil(source.obstacle_min_range / costmap.resolution))
    mask[cells[keep, 1], cells[keep, 0]] = True
    return mask


def _listen(args: dict) -> None:
    """Subscribe as nav2's obstacle layer does; print the first cloud's stamp, frame and marked
    cells, with the costmap, source and robot pose (the TF lookups) given in `args`."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from app.ros2 import convert
    from app.ros2.node import RosNode
    from pipeline.frames import pose2d

    got: list[PointCloud2] = []
    heard = threading.Event()

    def on_cloud(msg: PointCloud2) -> None:
        got.append(msg)
        heard.set()

    ros = RosNode("nav2_like_costmap")
    # nav2::qos::SensorDataQoS(50) (rclcpp::SensorDataQoS().keep_last(50) before Lyrical)
    qos = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE,
                     history=HistoryPolicy.KEEP_LAST, depth=50)
    ros.node.create_subscription(PointCloud2, args["topic"], on_cloud, qos)
    print(json.dumps({"subscribed": True}), flush=True)
    try:
        heard.wait()  # the test that started this process ends it if nothing comes
    finally:
        ros.close()
    msg = got[0]
    pts = cloud_points(msg.fields, msg.data, msg.point_step, msg.width, msg.height, msg.is_bigendian)
    cm = Costmap(tuple(args["origin"]), tuple(args["size"]), args["resolution"])
    mask = lethal(pts, np.eye(4), pose2d(*args["robot"]), Source(**args["source"]), cm)
    cells, inside = cm.cells(pts[:, :2])
    print(json.dumps({"stamp": convert.stamp_s(msg.header.stamp), "frame_id": msg.header.frame_id,
                      "points": len(pts), "inside": int(inside.sum()),
                      "marked": int(mask[cells[inside, 1], cells[inside, 0]].sum())}), flush=True)


if __name__ == "__main__":
    _listen(json.loads(sys.argv[1]))
