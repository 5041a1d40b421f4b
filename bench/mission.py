"""Whole headless missions on the built-in scenarios: survey length and duration, wall time,
real-time factor, and the mission's own figures (localization, obstacles, exploration).

    python bench/mission.py [--quick] [--scenario NAME ...] [--set key=value ...]

Also the survey alone (simulated PX4 + ground link over the in-memory MAVLink pipe, no cameras),
to show what the flight itself costs. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two scenarios, survey only (under a minute)")
    ap.add_argument("--scenario", action="append", default=None)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    names = args.scenario or (["localization_single", "full_two_ugvs"] if args.quick else builtin_scenarios())
    rows = []
    print(f"{'scenario':26s} {'lanes':>5s} {'path m':>7s} {'sim s':>7s} {'wall s':>7s} {'RTF':>6s} "
          f"{'survey RTF':>10s} {'loc cm':>7s} {'obst':>6s} {'false':>5s} {'cover':>6s} {'IoU':>5s} {'coll':>4s} {'ok':>3s}")
    for name in names:
        scenario = load_scenario(name)
        overrides = scenario.site().config_overrides() + args.overrides
        if args.quick:
            overrides.append("mission.explore=false")
        config = load_config(None, overrides)
        flight = survey_only(config, scenario)
        r = run_scenario(config, scenario)
        loc = r["localization"]["mean_position_error_m"]
        obs = r["obstacles"]
        ex = r["exploration"] or {}
        row = {"scenario": name, "lanes": flight["lanes"], "survey_length_m": flight["length_m"],
               "survey_sim_s": flight["sim_s"], "survey_only_rtf": flight["rtf"],
               "mission_sim_s": r["sim_time_s"], "mission_wall_s": r["wall_time_s"],
               "mission_rtf": r["real_time_factor"], "loc_mean_cm": None if loc is None else round(100 * loc, 2),
               "obstacles_detected": f"{obs['detected_count']}/{len(obs['truth'])}",
               "false_detections": obs["false_detections"], "coverage": ex.get("coverage"),
               "map_iou": ex.get("map_iou"), "collisions": ex.get("collisions"),
               "success": r["success"]["all"], "phase": r["phase"]}
        rows.append(row)
        print(f"{name:26s} {row['lanes']:5d} {row['survey_length_m']:7.2f} {row['mission_sim_s']:7.1f} "
              f"{row['mission_wall_s']:7.2f} {row['mission_rtf']:6.1f} {row['survey_only_rtf']:10.1f} "
              f"{row['loc_mean_cm'] if row['loc_mean_cm'] is not None else float('nan'):7.2f} "
              f"{row['obstacles_detected']:>6s} {row['false_detections']:5d} "
              f"{row['coverage'] if row['coverage'] is not None else float('nan'):6.3f} "
              f"{row['map_iou'] if row['map_iou'] is not None else float('nan'):5.3f} "
              f"{row['collisions'] if row['collisions'] is not None else -1:4d} {'yes' if row['success'] else 'no':>3s}",
              flush=True)
    summary = {"median_mission_rtf": statistics.median(r["mission_rtf"] for r in rows),
               "min_mission_rtf": min(r["mission_rtf"] for r in rows),
               "median_survey_only_rtf": statistics.median(r["survey_only_rtf"] for r in rows),
               "all_success": all(r["success"] for r in rows), "quick": args.quick, "runs": rows}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
