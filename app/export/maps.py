"""Mission maps in the formats other tools open (the console's downloads).

- The merged occupancy map, a costmap, or the map the UGVs drove on as a map_server PGM + YAML
  pair (what ROS `map_saver` writes and `map_server` loads: P5, 254 free / 0 occupied / 205
  unknown, top image row = highest y).
- The obstacle cloud as a binary little-endian PLY (Open3D, CloudCompare, MeshLab read it).
"""

from __future__ import annotations

import numpy as np

from pipeline.costmap import INSCRIBED_INFLATED_OBSTACLE, LETHAL_OBSTACLE, NO_INFORMATION
from pipeline.frames import GridMap
from pipeline.occupancy import FREE_THRESHOLD, OCCUPIED_THRESHOLD, trinary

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
