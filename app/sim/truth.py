"""The simulator's ground truth, for the evaluation alone (report, scores, benchmarks, tests).

One object per simulated run: the scenario as it truly is, the world's reachable free space and
what happened to every UGV (path length, collisions, hole falls, where it is now): from the
simulation in this process, or, for a mission across processes, from what `app robots` reports on
/sim/truth (`record`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from app.sim.scenario import ObstacleSpec, Scenario
from app.sim.world import World
from pipeline.frames import GridMap, pose2d


class SimTruth:
    """`record()`: per UGV name, {"pose": (x, y, yaw), "path_length_m", "collisions", "hole_falls"}
    (empty while unknown)."""

    def __init__(self, scenario: Scenario, world: World, record: Callable[[], dict[str, dict]]):
        self.scenario = scenario
        self.world = world
        self._record = record
        self._grids: dict[float, tuple[GridMap, np.ndarray, np.ndarray]] = {}

    def start_pose(self, name: str) -> tuple[float, float, float]:
        """A UGV's true initial pose: x [m], y [m], yaw [deg] in map."""
        u = self.scenario.ugv(name)
        return float(u.pose[0]), float(u.pose[1]), float(u.pose[2])

    def T_map_odom(self, name: str) -> np.ndarray:
        """A UGV's odom frame (its true start pose) in map."""
        x, y, yaw = self.start_pose(name)
        return pose2d(x, y, math.radians(yaw))

    @property
    def obstacles(self) -> tuple[ObstacleSpec, ...]:
        return self.scenario.obstacles

    def walls(self) -> tuple:
        return self.scenario.arena.walls

    def ugv_poses(self) -> list[tuple[float, float, float]]:
        """Where the UGVs truly are now: (x [m], y [m], yaw [rad]) (their start while unknown)."""
        record = self._record()
        out = []
        for u in self.scenario.ugvs:
            pose = record.get(u.name, {}).get("pose")
            out.append(tuple(pose) if pose is not None else (u.pose[0], u.pose[1], math.radians(u.pose[2])))
        return out

    def free_space(self, resolution_m: float) -> tuple[GridMap, np.ndarray, np.ndarray]:
        """(grid, occupied, reachable free) at `resolution_m` (cached)."""
        if resolution_m not in self._grids:
            self._grids[resolution_m] = self.world.truth_grid(resolution_m)
        return self._grids[resolution_m]

    def ugv_record(self) -> dict[str, dict]:
        """Per UGV: path length [m], collisions, hole falls, true pose now; empty while unknown."""
        return self._record()
