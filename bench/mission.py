"""Whole headless missions on the built-in scenarios: survey length and duration, wall time,
real-time factor, and the mission's own figures (localization, obstacles, exploration).

    python bench/mission.py [--quick] [--scenario NAME ...] [--workers N ...] [--before DIR] [--realism R] [--set key=value ...]

Each scenario runs once per `sim.camera.render_workers` setting (`--workers`, default 0 and 1:
the cameras rendered in process, before issue 23, and in one worker process, after), under
`sim.world.realism` `--realism` (default "lab": the calibration errors of a motion-capture lab,
issue 24; "ideal" for the thesis-calibrated world of the figures before it), back to back
so that both see the same load; the table gives the RTF of each, each one's ratio to the first
(`x w=N`), and whether the
reports are equal (all but the wall-time figures and the setting itself). `--before DIR` runs
each mission first with the code of another checkout (e.g. the main branch's, before a change: in a
process of its own, with the first `--workers` setting), and adds its RTF, each setting's ratio to it
(`/bef`) and its report to the equality check. Also the survey alone
(simulated PX4 + ground link over the in-memory MAVLink pipe, no cameras), to show what the
flight itself costs. The load average is printed with the figures: on a shared machine they are
only comparable within one run, and the JSON has each run's CPU seconds (`cpu_s_*`: this process's
and its children's, the render workers and `--before`), which the load does not change much. Last
line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.config import load_config  # noqa: E402
from app.sweep.task import run_scenario  # noqa: E402
from app.sim.px4 import SimulatedPx4  # noqa: E402
from app.sim.scenario import builtin_scenarios, load_scenario  # noqa: E402
from app.mavlink.transport import memory_pipe  # noqa: E402
from app.mavlink.link import UavLink, run_lockstep  # noqa: E402
from pipeline.survey import CameraFov, plan_survey  # noqa: E402


def survey_only(config, scenario) -> dict:
    """Fly the survey with vehicle and link only; wall time and real-time factor."""
    cam = config.camera
    plan = plan_survey(scenario.arena.size, config.uav,
                       cameras=[CameraFov(cam.color_hfov_deg, cam.color_width, cam.color_height),
                                CameraFov(cam.depth_hfov_deg, cam.depth_width, cam.depth_height)],
                       start_xy=scenario.uav.start)
    ground, vehicle_end = memory_pipe()
    vehicle = SimulatedPx4(config, scenario, vehicle_end, seed=scenario.seed)
    link = UavLink(config, ground)
    link.fly_survey(plan)
    t0 = time.perf_counter()
    t = run_lockstep(vehicle.step, link.update, stop=lambda: link.done, dt_s=config.backend.tick_s)
    wall = time.perf_counter() - t0
    return {"lanes": plan.n_lanes, "length_m": round(plan.length_m, 2), "sim_s": round(t, 1),
            "wall_s": round(wall, 2), "rtf": round(t / wall, 1), "phase": link.phase}


# what differs between two runs of one mission by wall time alone, or by the setting compared
WALL_KEYS = ("timing", "wall_time_s", "real_time_factor", "config")


# the mission of another checkout's code (`--before`): its report as the last line
BEFORE = """
import json, logging, sys
sys.path.insert(0, sys.argv[1])
logging.basicConfig(level=logging.WARNING)
from app.config import load_config
from app.sim.scenario import load_scenario
from app.sweep.task import run_scenario
print(json.dumps(run_scenario(load_config(None, json.loads(sys.argv[3])), load_scenario(sys.argv[2])), default=str))
"""


def run_before(root: str, name: str, overrides: list[str]) -> dict:
    """The report of scenario `name` run by the code in `root` (a checkout of this repository)."""
    out = subprocess.run([sys.executable, "-c", BEFORE, root, name, json.dumps(overrides)], cwd=root,
                         env={**os.environ, "PYTHONPATH": root}, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def cpu_s() -> tuple[float, float]:
    """CPU seconds so far of this process and of its ended children (render workers, `--before`)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime, kids.ru_utime + kids.ru_stime


def with_cpu(run) -> tuple[dict, dict]:
    """`run()`'s report and the CPU seconds it took here (`own`) and in child processes (`children`):
    on a loaded machine the wall time says little, the CPU time what the work costs."""
    (o0, c0) = cpu_s()
    report = run()
    (o1, c1) = cpu_s()
    return report, {"own": round(o1 - o0, 2), "children": round(c1 - c0, 2)}


def comparable(report: dict) -> str:
    return json.dumps({k: v for k, v in report.items() if k not in WALL_KEYS}, sort_keys=True, default=str)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two scenarios, survey only (under a minute)")
    ap.add_argument("--scenario", action="append", default=None)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 1],
                    help="sim.camera.render_workers settings to compare; the first is the baseline")
    ap.add_argument("--before", metavar="DIR", default=None,
                    help="a checkout whose code runs each mission first (with the first --workers setting)")
    ap.add_argument("--realism", choices=("ideal", "lab", "field"), default="lab",
                    help="sim.world.realism of every run (default lab)")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    names = args.scenario or (["localization_single", "full_two_ugvs"] if args.quick else builtin_scenarios())
    load_before = os.getloadavg()
    print(f"load average {load_before[0]:.2f} {load_before[1]:.2f} {load_before[2]:.2f} on {os.cpu_count()} cores; "
          f"render_workers {' vs '.join(map(str, args.workers))}; realism {args.realism}")
    rows = []
    print(f"{'scenario':26s} {'lanes':>5s} {'path m':>7s} {'sim s':>7s} {'wall s':>7s} "
          + " ".join(f"{f'RTF w={w}':>8s}" for w in args.workers) + " "
          + " ".join(f"{f'x w={w}':>6s}" for w in args.workers[1:])
          + ("" if args.before is None else f" {'RTF bef':>8s} " + " ".join(f"{f'/bef w={w}':>9s}" for w in args.workers))
          + f" {'same':>4s} "
          f"{'survey RTF':>10s} {'loc cm':>7s} {'obst':>6s} {'false':>5s} {'cover':>6s} {'IoU':>5s} {'coll':>4s} {'ok':>3s} "
          f"{'load':>5s}")
    for name in names:
        scenario = load_scenario(name)
        overrides = scenario.site().config_overrides() + [f"sim.world.realism={args.realism}"] + args.overrides
        if args.quick:
            overrides.append("mission.explore=false")
        config = load_config(None, overrides)
        flight = survey_only(config, scenario)
        first = [f"sim.camera.render_workers={args.workers[0]}"]
        before, before_cpu = (None, None) if args.before is None else \
            with_cpu(lambda: run_before(args.before, name, overrides + first))
        runs, cpu = {}, {}
        for w in args.workers:
            config_w = load_config(None, overrides + [f"sim.camera.render_workers={w}"])
            runs[w], cpu[w] = with_cpu(lambda: run_scenario(config_w, scenario))
        r = runs[args.workers[-1]]
        rtf = {w: runs[w]["real_time_factor"] for w in args.workers}
        loc = r["localization"]["mean_position_error_m"]
        obs = r["obstacles"]
        ex = r["exploration"] or {}
        row = {"scenario": name, "lanes": flight["lanes"], "survey_length_m": flight["length_m"],
               "survey_sim_s": flight["sim_s"], "survey_only_rtf": flight["rtf"],
               "mission_sim_s": r["sim_time_s"], "mission_wall_s": r["wall_time_s"],
               "mission_rtf": r["real_time_factor"], "rtf_by_workers": rtf, "cpu_s_by_workers": cpu,
               "ratio_by_workers": {w: round(rtf[w] / rtf[args.workers[0]], 2) for w in args.workers[1:]},
               "reports_equal": len({comparable(x) for x in [*runs.values(), *([before] if before else [])]}) == 1,
               "loc_mean_cm": None if loc is None else round(100 * loc, 2),
               "obstacles_detected": f"{obs['detected_count']}/{len(obs['truth'])}",
               "false_detections": obs["false_detections"], "coverage": ex.get("coverage"),
               "map_iou": ex.get("map_iou"), "collisions": ex.get("collisions"),
               "success": r["success"]["all"], "phase": r["phase"], "load_average_1min": round(os.getloadavg()[0], 2)}
        if before is not None:
            row["rtf_before"] = before["real_time_factor"]
            row["cpu_s_before"] = before_cpu
            row["ratio_to_before"] = {w: round(rtf[w] / before["real_time_factor"], 2) for w in args.workers}
        rows.append(row)
        print(f"{name:26s} {row['lanes']:5d} {row['survey_length_m']:7.2f} {row['mission_sim_s']:7.1f} "
              f"{row['mission_wall_s']:7.2f} " + " ".join(f"{rtf[w]:8.1f}" for w in args.workers)
              + " " + " ".join(f"{row['ratio_by_workers'][w]:6.2f}" for w in args.workers[1:])
              + ("" if before is None else f" {row['rtf_before']:8.1f} "
                 + " ".join(f"{row['ratio_to_before'][w]:9.2f}" for w in args.workers))
              + f" {'yes' if row['reports_equal'] else 'NO':>4s} {row['survey_only_rtf']:10.1f} "
              f"{row['loc_mean_cm'] if row['loc_mean_cm'] is not None else float('nan'):7.2f} "
              f"{row['obstacles_detected']:>6s} {row['false_detections']:5d} "
              f"{row['coverage'] if row['coverage'] is not None else float('nan'):6.3f} "
              f"{row['map_iou'] if row['map_iou'] is not None else float('nan'):5.3f} "
              f"{row['collisions'] if row['collisions'] is not None else -1:4d} {'yes' if row['success'] else 'no':>3s} "
              f"{row['load_average_1min']:5.1f}",
              flush=True)
    load_after = os.getloadavg()
    ratios = {w: statistics.median(r["ratio_by_workers"][w] for r in rows) for w in args.workers[1:]}
    print("median ratio over render_workers " + f"{args.workers[0]}: "
          + ", ".join(f"{ratios[w]:.2f} with {w}" for w in args.workers[1:])
          + ("" if args.before is None else "; median ratio to before: " + ", ".join(
              f"{statistics.median(r['ratio_to_before'][w] for r in rows):.2f} with {w}" for w in args.workers))
          + f"; reports equal: {all(r['reports_equal'] for r in rows)}; "
          f"load average now {load_after[0]:.2f} {load_after[1]:.2f} {load_after[2]:.2f}")
    summary = {"workers": args.workers, "realism": args.realism,
               "median_rtf_by_workers": {w: statistics.median(r["rtf_by_workers"][w] for r in rows)
                                         for w in args.workers},
               "median_ratio_by_workers": ratios,
               "median_ratio_to_before": None if args.before is None else {
                   w: statistics.median(r["ratio_to_before"][w] for r in rows) for w in args.workers},
               "reports_equal": all(r["reports_equal"] for r in rows),
               "load_average_before": [round(x, 2) for x in load_before],
               "load_average_after": [round(x, 2) for x in load_after], "cpu_count": os.cpu_count(),
               "median_mission_rtf": statistics.median(r["mission_rtf"] for r in rows),
               "min_mission_rtf": min(r["mission_rtf"] for r in rows),
               "median_survey_only_rtf": statistics.median(r["survey_only_rtf"] for r in rows),
               "all_success": all(r["success"] for r in rows), "quick": args.quick, "runs": rows}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
