"""Simulator speed: render rates of the depth and colour cameras and the LiDAR, and the real-time
factor of stepping the world with every sensor on.

    .venv/bin/python bench/sim.py [--quick]

Rates are medians over runs (frames per second of wall time) along a survey lane at 1.25 m over
`full_three_ugvs_trapped` (depth 848x480), colour (1280x720 and 640x480) over the UGVs with a
marker in view (the frames a runner renders); `*_full_hz` casts and shades every pixel
(render_tile_px = 1, color_shading_scale = 1) for comparison; `*_1thread_hz` with Open3D's ray
casting on one thread (`World.cast_threads = 1`, as in a render worker) instead of every core.
The real-time factor is simulated seconds per wall second with the UAV flying at 0.10 m/s, the
UGVs driving, colour and depth at 30 Hz, LiDAR at 5 Hz and odometry at 30 Hz, the frames
rendered in process (`sim.camera.render_workers = 0`) and in one worker (`_workers1`: here the
stepping has little else to do, so it waits on the worker; bench/mission.py measures the
whole mission). Last line: JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.config import Config  # noqa: E402
from app.sim.camera import ColorCamera, DepthCamera  # noqa: E402
from app.sim.engine import Simulation  # noqa: E402
from app.sim.lidar import Lidar  # noqa: E402
from app.sim.scenario import load_scenario  # noqa: E402
from app.sim.world import World  # noqa: E402
from pipeline.frames import pose2d  # noqa: E402

SCENARIO = "full_three_ugvs_trapped"


def _poses(n: int) -> list[np.ndarray]:
    """UAV poses along a lane over the UGVs and obstacles."""
    return [pose2d(0.5 + 3.0 * k / max(n - 1, 1), 1.2 + 0.4 * math.sin(k), 0.05 * k, z=1.25) for k in range(n)]


def _over_ugvs(world: World, n: int) -> list[np.ndarray]:
    """UAV poses near each UGV, turning, so its marker is in view."""
    names = list(world.ugv_poses)
    out = []
    for k in range(n):
        x, y, _ = world.ugv_poses[names[k % len(names)]]
        out.append(pose2d(x + 0.2 * math.cos(k), y + 0.15 * math.sin(k), 0.4 * k, z=1.25))
    return out


def _rate(fn, poses, runs: int) -> float:
    rates = []
    for _ in range(runs):
        t0 = time.perf_counter()
        for T in poses:
            fn(T)
        rates.append(len(poses) / (time.perf_counter() - t0))
    return statistics.median(rates)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames (under a minute)")
    args = ap.parse_args()
    frames, runs, sim_s = (10, 3, 3.0) if args.quick else (30, 5, 10.0)
    config = Config()
    full = config.with_changes({"sim.camera": {"render_tile_px": 1, "color_shading_scale": 1}})
    vga = config.with_changes({"camera": {"color_width": 640, "color_height": 480}})
    world = World(load_scenario(SCENARIO))
    rng = np.random.default_rng(0)
    poses = _poses(frames)
    views = _over_ugvs(world, frames)
    out = {}
    for tag, cfg in (("", config), ("_full", full)):
        depth = DepthCamera(world, cfg.camera, cfg.sim.camera)
        color = ColorCamera(world, cfg.camera, cfg.sim.camera, dictionary=cfg.localization.dictionary)
        depth.render(depth.T_map_camera(poses[0]), rng)  # warm-up
        color.render(color.T_map_camera(poses[0]), rng)
        n = frames if not tag else max(3, frames // 3)
        out[f"depth{tag}_hz"] = _rate(lambda T: depth.render(depth.T_map_camera(T), rng), poses[:n], runs)
        out[f"color{tag}_hz"] = _rate(lambda T: color.render(color.T_map_camera(T), rng), views[:n], runs)
        if not tag:
            world.cast_threads = 1
            out["depth_1thread_hz"] = _rate(lambda T: depth.render(depth.T_map_camera(T), rng), poses, runs)
            out["color_1thread_hz"] = _rate(lambda T: color.render(color.T_map_camera(T), rng), views, runs)
            world.cast_threads = 0
    color = ColorCamera(world, vga.camera, dictionary=vga.localization.dictionary)
    out["color_640x480_hz"] = _rate(lambda T: color.render(color.T_map_camera(T), rng), views, runs)
    lidar = Lidar(world, config.sim.ugv)
    bases = [world.T_map_base(name) @ pose2d(0.05 * k, 0.0, 0.1 * k) for k in range(20) for name in world.ugv_poses]
    out["lidar_hz"] = _rate(lambda T: lidar.scan(0.0, T, rng), bases, runs)

    for workers in (0, 1):
        sim = Simulation(config.with_changes({"sim.camera": {"render_workers": workers}}), load_scenario(SCENARIO),
                         seed=1)
        while workers and not sim.frames.ready():  # the worker's start-up is not what is measured
            time.sleep(0.05)
        for k, name in enumerate(sim.ugvs):
            sim.cmd_vel(name, 0.1, 0.2 * (k - 1))
        ticks = round(sim_s / sim.tick_s)
        n_frames = 0
        t0 = time.perf_counter()
        for k in range(ticks):
            t = (k + 1) * sim.tick_s
            step = sim.step(pose2d(0.5 + 0.10 * t, 1.5, 0.0, z=1.25))
            n_frames += len(step.color) + len(step.depth)
        wall = time.perf_counter() - t0
        sim.close()
        out["realtime_factor_all_sensors" + ("_workers1" if workers else "")] = sim_s / wall
    sim2 = Simulation(config, load_scenario(SCENARIO), seed=1)
    sim2.enable("color", False)
    sim2.enable("depth", False)
    t0 = time.perf_counter()
    for k in range(ticks):
        sim2.step(pose2d(0.5, 1.5, 0.0, z=1.25))
    out["realtime_factor_no_cameras"] = sim_s / (time.perf_counter() - t0)

    print(f"{'figure':32s} {'value':>10s}")
    for k, v in out.items():
        print(f"{k:32s} {v:10.1f}")
    print(f"(Open3D on every core over one thread: depth {out['depth_hz'] / out['depth_1thread_hz']:.2f}x, colour "
          f"{out['color_hz'] / out['color_1thread_hz']:.2f}x)")
    print(f"(tiled cast: depth {out['depth_hz'] / out['depth_full_hz']:.1f}x, colour "
          f"{out['color_hz'] / out['color_full_hz']:.1f}x faster than casting every pixel; "
          f"{n_frames} frames delivered in {sim_s:.0f} s simulated)")
    print(json.dumps({k: round(v, 2) for k, v in out.items()}))


if __name__ == "__main__":
    main()
