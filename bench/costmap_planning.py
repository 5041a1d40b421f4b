"""Costmap update plus a global plan on a 20 x 20 m map at 5 cm (400 x 400 cells), one core.

Per cycle, as a UGV does it: the LiDAR layer takes a scan (ray tracing), the layers combine and
inflate, then the planner searches from the robot to its goal. The static layer (the merged map)
changes only at the merge rate and is timed separately. Goals: a far one (the opposite corner,
the whole map searched) and a near one (5 m, a typical frontier). Medians over the runs, of wall
time and of the thread's CPU time (the figure held to the 50 ms target: the machine is shared).

    .venv/bin/python bench/costmap_planning.py [--quick]
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"  # one core, before numpy loads

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pipeline.costmap import Costmap  # noqa: E402
from pipeline.frames import GridMap, pose2d  # noqa: E402
from pipeline.occupancy import OccupancyGrid  # noqa: E402
from pipeline.planning import GlobalPlanner  # noqa: E402

TARGET_MS = 50.0


def world(rng: np.random.Generator, grid: GridMap):
    """A 20 x 20 m merged map: walls, rooms, a quarter still unknown; a UAV cloud of boxes."""
    occ = np.zeros(grid.shape, np.uint8)
    h, w = grid.shape
    occ[[0, -1], :] = 1
    occ[:, [0, -1]] = 1
    for _ in range(14):  # wall segments with doorways
        r, c = rng.integers(20, h - 20, 2)
        length = int(rng.integers(60, 200))
        if rng.random() < 0.5:
            occ[r, c:min(c + length, w - 1)] = 1
        else:
            occ[r:min(r + length, h - 1), c] = 1
    data = np.where(occ > 0, 100, 0).astype(np.int8)
    data[h // 2:, w // 2:][rng.random((h - h // 2, w - w // 2)) < 0.9] = -1  # unexplored quarter
    boxes = []
    for _ in range(25):
        cx, cy = rng.uniform(1, 19, 2)
        sx, sy = rng.uniform(0.05, 0.4, 2)
        xs, ys = np.meshgrid(np.arange(cx - sx / 2, cx + sx / 2, 0.01), np.arange(cy - sy / 2, cy + sy / 2, 0.01))
        boxes.append(np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, rng.uniform(-0.1, 0.15))]))
    return OccupancyGrid(data, grid), occ, np.vstack(boxes)


def scan_from(occ: np.ndarray, grid: GridMap, x: float, y: float) -> np.ndarray:
    """(360,) ranges [m] ray-marched on the wall raster (a stand-in for the simulator's LiDAR)."""
    angles = np.radians(np.arange(360.0))
    r = np.arange(0.12, 3.5, grid.resolution / 2)
    px = x + np.cos(angles)[:, None] * r[None]
    py = y + np.sin(angles)[:, None] * r[None]
    rc = grid.world_to_cell(np.column_stack([px.ravel(), py.ravel()])).reshape(360, len(r), 2)
    rc = np.clip(rc, 0, np.array(grid.shape) - 1)
    hit = occ[rc[..., 0], rc[..., 1]] > 0
    first = np.where(hit.any(axis=1), hit.argmax(axis=1), -1)
    return np.where(first >= 0, r[np.maximum(first, 0)], np.inf)


def median_ms(samples) -> float:
    return float(np.median(samples) * 1e3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer runs (under a minute)")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    cv2.setNumThreads(1)
    runs = 10 if args.quick else 40
    rng = np.random.default_rng(7)
    grid = GridMap((0.0, 0.0), 0.05, 400, 400)
    merged, occ, cloud = world(rng, grid)
    costmap = Costmap(grid)
    planner = GlobalPlanner()
    t = time.perf_counter()
    costmap.update_static(merged)
    costmap.mark_uav_obstacles(cloud)
    costmap.update()
    planner.plan(costmap, (1.0, 1.0), (19.0, 19.0))  # builds the graph structure once
    setup_s = time.perf_counter() - t

    clocks = {"wall": time.perf_counter, "cpu": time.thread_time}
    keys = ("static", "scan", "layers", "plan_far", "plan_near", "total_far", "total_near")
    times = {(c, k): [] for c in clocks for k in keys}
    angles = np.radians(np.arange(360.0))
    for i in range(runs):
        x, y = 1.0 + 0.1 * i, 1.0 + 0.05 * i
        ranges = scan_from(occ, grid, x, y)
        T = pose2d(x, y, 0.0)
        stamps = []
        for step in (lambda: costmap.update_static(merged),
                     lambda: costmap.update_scan(ranges, angles, T),
                     costmap.update,
                     lambda: planner.plan(costmap, (x, y), (19.0, 19.0)),
                     lambda: planner.plan(costmap, (x, y), (x + 4.0, y + 3.0))):
            stamps.append({c: f() for c, f in clocks.items()})
            step()
        stamps.append({c: f() for c, f in clocks.items()})
        for c in clocks:
            d = [b[c] - a[c] for a, b in zip(stamps[:-1], stamps[1:])]
            for k, v in zip(keys, d + [d[1] + d[2] + d[3], d[1] + d[2] + d[4]]):
                times[(c, k)].append(v)
    med = {ck: median_ms(v) for ck, v in times.items()}
    print(f"costmap + global plan, {grid.width}x{grid.height} cells at {grid.resolution} m, one core, "
          f"{runs} runs (setup {setup_s * 1e3:.0f} ms); load average {os.getloadavg()[0]:.1f}")
    print(f"{'step':<34}{'wall ms':>10}{'cpu ms':>10}")
    rows = [("static layer from merged map", "static"), ("LiDAR layer (ray tracing)", "scan"),
            ("layers + inflation", "layers"), ("plan to the far corner (25 m)", "plan_far"),
            ("plan to a near goal (5 m)", "plan_near"),
            ("costmap update + far plan", "total_far"), ("costmap update + near plan", "total_near")]
    for label, key in rows:
        print(f"{label:<34}{med[('wall', key)]:>10.1f}{med[('cpu', key)]:>10.1f}")
    # CPU time is what one core spends; on a shared machine wall time also counts waiting.
    far, near = med[("cpu", "total_far")], med[("cpu", "total_near")]
    print(f"target {TARGET_MS:.0f} ms (cpu): far {'met' if far <= TARGET_MS else 'MISSED'}, "
          f"near {'met' if near <= TARGET_MS else 'MISSED'}")
    out = {"cells": grid.width * grid.height, "runs": runs, "load_average": round(os.getloadavg()[0], 2)}
    for c in clocks:
        for key in keys:
            out[f"{key}_{c}_ms"] = round(med[(c, key)], 2)
    out.update({"update_plus_plan_far_ms": round(far, 2), "update_plus_plan_near_ms": round(near, 2),
                "target_ms": TARGET_MS, "within_target": bool(far <= TARGET_MS)})
    print(json.dumps(out))


if __name__ == "__main__":
    main()
