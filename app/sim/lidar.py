"""LDS-01-like 2D LiDAR on a UGV: one horizontal fan of beams ray cast in the World.

The scan plane is `sim.ugv.lidar_height_m` above the floor under the robot, so the short obstacles
and the holes the UAV must find are invisible to it (the point of the thesis). Beams start at
`lidar_range_min_m` from the scanner centre, outside the robot's own body (footprint radius
0.105 m), so a robot never sees itself; another robot closer than that is not seen either.

Output follows sensor_msgs/LaserScan in the frame `robot_k/base_scan` (base_link's axes, at the
scanner): `angle_min = 0`, counter-clockwise, `ranges[i]` at `i * angle_increment`, float32 metres,
as REP-117 has them: `+inf` where nothing is within range_max (a miss, which may clear free space
along the beam), NaN for a dropped beam (no measurement at all: it says nothing of what is along
it, and a consumer must not clear with it). The scan is taken at one instant (the LDS-01's 0.2 s
sweep is not modelled).
"""

from __future__ import annotations

import math
import numpy as np

from app.interfaces import LaserScan
from app.config import SimUgvConfig
from app.sim.world import World
from pipeline.frames import pose2d


class Lidar:
    """LDS-01-like scanner; `scan(T_map_base)` ray casts one scan from a base_link pose."""

    def __init__(self, world: World, config: SimUgvConfig, *, frame_id: str = "base_scan"):
        self.world = world
        self.config = config
        self.frame_id = frame_id
        n = config.lidar_beams
        self.angle_increment = 2 * math.pi / n
        a = self.angle_increment * np.arange(n)
        self._dirs = np.stack([np.cos(a), np.sin(a), np.zeros(n)], 1)  # (n, 3) in base_scan
        self.T_base_scan = pose2d(config.lidar_x_m, 0.0, 0.0, z=config.lidar_height_m)

    def scan(self, stamp_s: float, T_map_base: np.ndarray, rng: np.random.Generator) -> LaserScan:
        """One scan from the robot pose `T_map_base` (base_link at floor level, in map)."""
        cfg = self.config
        T = T_map_base @ self.T_base_scan
        d = self._dirs @ T[:3, :3].T
        o = T[:3, 3] + cfg.lidar_range_min_m * d
        hits = self.world.cast(np.concatenate([o, d], 1).astype(np.float32))
        r = hits.t_hit.astype(np.float64) + cfg.lidar_range_min_m
        r += cfg.lidar_noise_m * rng.standard_normal(len(r))
        r[(r > cfg.lidar_range_max_m) | ~np.isfinite(hits.t_hit)] = np.inf
        r = np.maximum(r, cfg.lidar_range_min_m)
        r[rng.random(len(r)) < cfg.lidar_dropout] = np.nan
        return LaserScan(stamp_s, r.astype(np.float32), 0.0, self.angle_increment, cfg.lidar_range_min_m,
                         cfg.lidar_range_max_m, self.T_base_scan.copy(), self.frame_id)
