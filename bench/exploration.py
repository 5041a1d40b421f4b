"""Exploration: coverage, t90, time, path, overlap, map IoU, collisions and hole falls.

Two parts:

1. Exploration alone on the built-in full scenarios and on random seeded arenas
   (app/sim/arenas.py, 8 x 6 m, rooms and doorways, short obstacles and holes where the robots
   drive): the fleet starts from the TRUE initial poses and its UAV layer is a cloud sampled over
   the TRUE obstacle footprints (app.evaluation.exploration.explore_from_truth), no survey (a survey costs minutes
   of wall time per run). Three configurations per arena: K-means with the UAV layer, K-means
   without it (the control), nearest frontier with the UAV layer (the baseline).
2. Whole missions (`run_scenario`: survey, localization, obstacle detection, exploration; the
   real pipeline end to end) on the built-in full scenarios and the first `--missions` random
   arenas, with and without the UAV layer.

Then the costmap update + global plan timing of bench/costmap_planning.py (20 x 20 m at 5 cm).

    .venv/bin/python bench/exploration.py [--quick] [--seeds N] [--missions N] [--jobs N]

Medians over runs; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app.config import Config, load_config  # noqa: E402
from app.sweep.task import run_scenario  # noqa: E402
from app.evaluation.exploration import explore_from_truth  # noqa: E402
from app.sim.arenas import random_arena, truth_obstacle_cloud  # noqa: E402
from app.sim.scenario import load_scenario  # noqa: E402

BUILTIN = ("full_two_ugvs", "full_three_ugvs_trapped")
CONFIGS = {"kmeans_uav": ("kmeans", True), "kmeans_no_uav": ("kmeans", False), "nearest_uav": ("nearest", True)}
FIELDS = ("coverage", "map_iou", "t90_s", "time_s", "path_length_m", "overlap", "collisions", "hole_falls")
MAX_TIME_S = 600.0  # simulated seconds per exploration run


def _scenario(key: str):
    return load_scenario(key) if key in BUILTIN else random_arena(int(key.split("_")[1]))


def _explore(job: tuple[str, str]) -> dict:
    """One exploration-only run: (scenario key, configuration name) -> report row."""
    key, cfg_name = job
    strategy, uav = CONFIGS[cfg_name]
    config = Config().with_changes({"exploration": {"strategy": strategy}})
    s = _scenario(key)
    t0 = time.perf_counter()
    report, fleet = explore_from_truth(config, s, uav_obstacles=truth_obstacle_cloud(s) if uav else None,
                                       max_time_s=MAX_TIME_S)
    row = {"scenario": key, "config": cfg_name, **{k: report[k] for k in FIELDS}, "done": report["done"],
           "ugvs": len(s.ugvs), "out_of_service": len(report["out_of_service"]),
           "wall_s": round(time.perf_counter() - t0, 2)}
    return row


def _mission(job: tuple[str, bool]) -> dict:
    """One whole mission (survey included): (scenario key, UAV layer on) -> report row."""
    name, uav = job
    s = _scenario(name)
    config = load_config(overrides=s.site().config_overrides() + [f"mission.uav_obstacles={str(uav).lower()}"])
    t0 = time.perf_counter()
    rep = run_scenario(config, s)
    ex = rep.get("exploration") or {}
    return {"scenario": name, "config": "mission_uav" if uav else "mission_no_uav",
            **{k: ex.get(k) for k in FIELDS}, "done": ex.get("done"),
            "localization_max_error_m": (rep.get("localization") or {}).get("max_position_error_m"),
            "success_all": (rep.get("success") or {}).get("all"), "wall_s": round(time.perf_counter() - t0, 2)}


def _median(rows, key):
    vals = [r[key] for r in rows if r.get(key) is not None]
    return round(statistics.median(vals), 3) if vals else None


def _costmap_planning(quick: bool) -> dict:
    cmd = [sys.executable, str(ROOT / "bench" / "costmap_planning.py")] + (["--quick"] if quick else [])
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()
    return json.loads(out[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 random arenas, no whole missions")
    ap.add_argument("--seeds", type=int, default=None, help="random arenas (default 20, quick 3)")
    ap.add_argument("--missions", type=int, default=None,
                    help="random arenas also run as whole missions (default 3, quick 0)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    n_seeds = args.seeds if args.seeds is not None else (3 if args.quick else 20)
    keys = list(BUILTIN) + [f"random_{i}" for i in range(n_seeds)]
    jobs = [(k, c) for k in keys for c in CONFIGS]
    n_missions = args.missions if args.missions is not None else (0 if args.quick else 3)
    mission_keys = ([] if args.quick else list(BUILTIN)) + [f"random_{i}" for i in range(n_missions)]
    missions = [(k, u) for k in mission_keys for u in (True, False)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        rows = list(pool.map(_explore, jobs))
        mrows = list(pool.map(_mission, missions))
    wall = time.perf_counter() - t0

    print(f"Exploration alone (no survey: TRUE initial poses, UAV layer = cloud over the TRUE obstacle "
          f"footprints); {n_seeds} random 8 x 6 m arenas + {len(BUILTIN)} built-in; limit {MAX_TIME_S:.0f} s")
    head = f"{'scenario':<24}{'config':<15}{'cov':>6}{'iou':>6}{'t90':>7}{'time':>7}{'path':>7}{'ovl':>6}{'coll':>5}{'fall':>5}{'done':>5}{'wall':>6}"
    print(head)
    for r in rows + mrows:
        t90 = "-" if r["t90_s"] is None else f"{r['t90_s']:.0f}"
        print(f"{r['scenario']:<24}{r['config']:<15}{r['coverage'] or 0:>6.3f}{r['map_iou'] or 0:>6.3f}{t90:>7}"
              f"{r['time_s'] or 0:>7.0f}{r['path_length_m'] or 0:>7.1f}{r['overlap'] or 0:>6.2f}"
              f"{r['collisions'] or 0:>5}{r['hole_falls'] or 0:>5}{str(bool(r['done']))[0]:>5}{r['wall_s']:>6.0f}")
    summary = {}
    print(f"\n{'config (random arenas)':<24}{'cov med':>8}{'cov min':>8}{'iou med':>8}{'t90 med':>8}{'time med':>9}"
          f"{'path med':>9}{'ovl med':>8}{'coll':>6}{'falls':>6}{'done':>6}")
    for c in CONFIGS:
        rr = [r for r in rows if r["config"] == c and r["scenario"].startswith("random")]
        s = {"coverage_median": _median(rr, "coverage"), "coverage_min": min(r["coverage"] for r in rr),
             "map_iou_median": _median(rr, "map_iou"), "map_iou_min": min(r["map_iou"] for r in rr),
             "t90_median_s": _median(rr, "t90_s"), "time_median_s": _median(rr, "time_s"),
             "path_median_m": _median(rr, "path_length_m"), "overlap_median": _median(rr, "overlap"),
             "collisions": sum(r["collisions"] for r in rr), "hole_falls": sum(r["hole_falls"] for r in rr),
             "runs_with_contact": sum(r["collisions"] + r["hole_falls"] > 0 for r in rr),
             "done": sum(bool(r["done"]) for r in rr), "runs": len(rr),
             "coverage_ge_095": sum(r["coverage"] >= 0.95 for r in rr), "iou_ge_090": sum(r["map_iou"] >= 0.90 for r in rr)}
        summary[c] = s
        print(f"{c:<24}{s['coverage_median']:>8.3f}{s['coverage_min']:>8.3f}{s['map_iou_median']:>8.3f}"
              f"{s['t90_median_s'] or 0:>8.1f}{s['time_median_s']:>9.1f}{s['path_median_m']:>9.1f}"
              f"{s['overlap_median']:>8.2f}{s['collisions']:>6}{s['hole_falls']:>6}{s['done']:>4}/{s['runs']}")
    # K-means against nearest frontier, per arena (same arena, same seed), as ratios of medians.
    km = {r["scenario"]: r for r in rows if r["config"] == "kmeans_uav" and r["scenario"].startswith("random")}
    nf = {r["scenario"]: r for r in rows if r["config"] == "nearest_uav" and r["scenario"].startswith("random")}
    t90_ratio = [km[k]["t90_s"] / nf[k]["t90_s"] for k in km if km[k]["t90_s"] and nf[k]["t90_s"]]
    time_ratio = [km[k]["time_s"] / nf[k]["time_s"] for k in km if nf[k]["time_s"]]
    ovl_km, ovl_nf = summary["kmeans_uav"]["overlap_median"], summary["nearest_uav"]["overlap_median"]
    cmp = {"t90_ratio_median": round(statistics.median(t90_ratio), 3) if t90_ratio else None,
           "time_ratio_median": round(statistics.median(time_ratio), 3) if time_ratio else None,
           "overlap_ratio_of_medians": round(ovl_km / ovl_nf, 3) if ovl_nf else None,
           "kmeans_faster_t90_arenas": sum(r < 1 for r in t90_ratio), "arenas": len(t90_ratio)}
    print(f"\nK-means / nearest frontier (random arenas, UAV layer on): t90 ratio median {cmp['t90_ratio_median']}, "
          f"end time ratio median {cmp['time_ratio_median']}, overlap ratio of medians {cmp['overlap_ratio_of_medians']}; "
          f"K-means reached 90% first on {cmp['kmeans_faster_t90_arenas']}/{cmp['arenas']} arenas")
    for r in mrows:
        print(f"mission {r['scenario']}/{r['config']}: success.all {r['success_all']}, "
              f"max localization error {r['localization_max_error_m']} m")
    uav_rows = [r for r in rows if r["config"] != "kmeans_no_uav"] + [r for r in mrows if r["config"] == "mission_uav"]
    safe = all(r["collisions"] == 0 and r["hole_falls"] == 0 for r in uav_rows if r["collisions"] is not None)
    blind = [r for r in mrows if r["config"] == "mission_no_uav" and r["collisions"] is not None]
    print(f"with the UAV layer: {'no collision and no hole fall on any run' if safe else 'CONTACTS on some runs'}; "
          f"without it: contacts on {summary['kmeans_no_uav']['runs_with_contact']}/{summary['kmeans_no_uav']['runs']} random arenas, "
          f"{sum(r['collisions'] + r['hole_falls'] > 0 for r in blind)}/{len(blind)} whole missions")
    cp = _costmap_planning(args.quick)
    print(f"costmap update + global plan, 20 x 20 m at 5 cm, one core (bench/costmap_planning.py): "
          f"far {cp['update_plus_plan_far_ms']} ms, near {cp['update_plus_plan_near_ms']} ms cpu (target {cp['target_ms']} ms)")
    print(f"total wall time {wall:.0f} s with {args.jobs} worker(s); load average {os.getloadavg()[0]:.1f}")
    out = {"seeds": n_seeds, "uav_layer_safe": safe, **{f"{c}_{k}": v for c, s in summary.items() for k, v in s.items()},
           "kmeans_vs_nearest": cmp,
           "builtin": {f"{r['scenario']}/{r['config']}": {k: r[k] for k in FIELDS} for r in rows
                       if not r["scenario"].startswith("random")},
           "missions": {f"{r['scenario']}/{r['config']}": {**{k: r[k] for k in FIELDS}, "success_all": r["success_all"]}
                        for r in mrows},
           "update_plus_plan_far_ms": cp["update_plus_plan_far_ms"], "update_plus_plan_near_ms": cp["update_plus_plan_near_ms"],
           "wall_s": round(wall, 1)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
