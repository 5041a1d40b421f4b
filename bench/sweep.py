"""Experiments at scale (`python -m app sweep`, issue 25): how a sweep spreads over cores, and how a
mission scales with its UGVs.

1. Per-step cost against the number of UGVs (1, 2, 5, 10) on the same 20 x 20 m random arena
   (exploration from the true poses, app.evaluation.exploration; CPU ms per tick, backend.tick_s).
2. The 10-UGV 20 x 20 m random arena as one whole mission through the sweep: completes (or its
   reason), its real-time factor and the peak RSS of its worker process.
3. N whole missions with 1 worker against the same N with 2 workers (same seeds, fresh folders):
   wall time of each sweep and their ratio (target <= 0.6).

    python bench/sweep.py [--quick] [--missions N] [--scenario NAME] [--big-speed M/S] [--realism lab|ideal|field]

Every mission runs under `sim.world.realism` (default "lab", as every bench; "ideal" for comparison).

The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app.config import Config  # noqa: E402
from app.evaluation.exploration import explore_from_truth  # noqa: E402
from app.sim.arenas import random_arena, truth_obstacle_cloud  # noqa: E402

UGV_COUNTS = (1, 2, 5, 10)
BIG = "random:size=20x20,n_ugvs=10"


def step_cost(n_ugvs: int, sim_s: float, realism: str) -> dict:
    """CPU and wall ms per tick of the fleet's exploration with `n_ugvs` UGVs for `sim_s` simulated seconds."""
    scenario = random_arena(0, size=(20.0, 20.0), n_ugvs=n_ugvs)
    steps = [0]
    c0, w0 = time.process_time(), time.perf_counter()
    config = Config().with_changes({"sim.world": {"realism": realism}})
    explore_from_truth(config, scenario, uav_obstacles=truth_obstacle_cloud(scenario), max_time_s=sim_s,
                       on_step=lambda backend, fleet: steps.__setitem__(0, steps[0] + 1))
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    return {"ugvs": n_ugvs, "steps": steps[0], "cpu_ms_per_step": round(1000 * cpu / max(steps[0], 1), 2),
            "wall_ms_per_step": round(1000 * wall / max(steps[0], 1), 2)}


def sweep(args: list[str], out: Path) -> tuple[float, list[dict]]:
    """`python -m app sweep ARGS --out OUT` in its own process: (wall s, the table's rows)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "app", "sweep", *args, "--out", str(out)], cwd=ROOT, check=True,
                   stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    with open(out / "results.csv") as f:
        return wall, list(csv.DictReader(f))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 missions per worker count, 10 s of stepping")
    ap.add_argument("--missions", type=int, default=None, help="missions per worker count (default 20, quick 4)")
    ap.add_argument("--scenario", default="full_two_ugvs", help="the scenario of part 3 (default full_two_ugvs)")
    ap.add_argument("--big-speed", type=float, default=0.25,
                    help="survey speed of the 10-UGV mission [m/s] (default 0.25 over its 386 m of lanes: "
                         "at 1.0 a marker gets 3 of the 10 readings localization needs, at 0.3 9)")
    ap.add_argument("--big-max-sim-s", type=float, default=3600.0, help="its simulated time limit [s]")
    ap.add_argument("--realism", choices=("ideal", "lab", "field"), default="lab",
                    help="sim.world.realism of every mission (default lab; ideal: the thesis-calibrated world)")
    args = ap.parse_args()
    world = ["--set", f"sim.world.realism={args.realism}"]
    logging.basicConfig(level=logging.WARNING)
    n = args.missions if args.missions is not None else (4 if args.quick else 20)
    loads = {"start": os.getloadavg()[0]}

    print("per-step cost against the UGV count (20 x 20 m random arena 0, exploration from true poses, one process)")
    costs = [step_cost(k, 10.0 if args.quick else 30.0, args.realism) for k in UGV_COUNTS]
    for c in costs:
        print(f"  {c['ugvs']:2d} UGVs: {c['cpu_ms_per_step']:7.2f} ms CPU, {c['wall_ms_per_step']:7.2f} ms wall per step "
              f"({c['steps']} steps); per UGV {c['cpu_ms_per_step'] / c['ugvs']:.2f} ms")
    per_ugv_growth = round((costs[-1]["cpu_ms_per_step"] / costs[-1]["ugvs"]) / costs[0]["cpu_ms_per_step"], 3)
    loads["after_steps"] = os.getloadavg()[0]

    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        # the 1540 s survey at 0.25 m/s outlasts the simulated 3000 mAh battery (at 0.3 it returned at lane 12)
        wall_big, rows = sweep(["--scenarios", BIG, "--seeds", "0", "--workers", "1",
                                "--set", f"uav.speed_mps={args.big_speed}", "--set", "sim.px4.bat_capacity_mah=8000",
                                "--max-sim-s", str(args.big_max_sim_s), *world], Path(tmp) / "big")
        big = rows[0]
        # the largest process waited for so far: the big mission's worker (its sweep parent is far smaller)
        peak_rss_mb = round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1)
        print(f"10 UGVs, 20 x 20 m ({BIG}, seed 0, survey at {args.big_speed} m/s, 8000 mAh): status {big['status']}, "
              f"phase {big['phase']}, success {big['success']}, {big['sim_time_s']} s simulated in "
              f"{big['mission_wall_s']} s (RTF {big['real_time_factor']}), coverage {big['coverage']}, "
              f"collisions {big['collisions']}, hole falls {big['hole_falls']}; peak RSS {peak_rss_mb} MB")
        loads["after_big"] = os.getloadavg()[0]

        common = ["--scenarios", args.scenario, "--seeds", f"0-{n - 1}", *world]
        wall_1, rows_1 = sweep([*common, "--workers", "1"], Path(tmp) / "w1")
        loads["after_1_worker"] = os.getloadavg()[0]
        wall_2, rows_2 = sweep([*common, "--workers", "2"], Path(tmp) / "w2")
        loads["after_2_workers"] = os.getloadavg()[0]
    ratio = round(wall_2 / wall_1, 3)
    same = sorted((r["seed"], r["success"]) for r in rows_1) == sorted((r["seed"], r["success"]) for r in rows_2)
    print(f"{n} x {args.scenario}: 1 worker {wall_1:.1f} s, 2 workers {wall_2:.1f} s: ratio {ratio} (target <= 0.6); "
          f"success {sum(r['success'] == 'True' for r in rows_1)}/{n} and {sum(r['success'] == 'True' for r in rows_2)}/{n}, "
          f"the same per seed: {same}")
    print(f"load average: {', '.join(f'{k} {v:.1f}' for k, v in loads.items())}")
    print(json.dumps({"step_cost": costs, "per_ugv_cost_10_vs_1": per_ugv_growth,
                      "big": {k: big[k] for k in ("status", "phase", "success", "sim_time_s", "mission_wall_s",
                                                  "real_time_factor", "coverage", "collisions", "hole_falls")},
                      "big_peak_rss_mb": peak_rss_mb, "big_sweep_wall_s": round(wall_big, 1),
                      "big_survey_speed_mps": args.big_speed, "missions": n, "realism": args.realism,
                      "scenario": args.scenario, "wall_1_worker_s": round(wall_1, 1), "wall_2_workers_s": round(wall_2, 1),
                      "ratio_2_to_1": ratio, "same_results": same, "load": loads}))


if __name__ == "__main__":
    main()
