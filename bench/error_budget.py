"""Error budget: what each simulated error source alone, and all of "lab" together, costs the survey.

    python bench/error_budget.py [--quick] [--seeds N] [--set key=value ...]

Each row is a whole headless survey (`run_scenario`, `mission.explore = false`) on the same
scenarios and seeds: `localization_single` and a small random arena per seed (5 x 4 m, 4 obstacles,
`random_arena(seed)`), the mission seeded with the same seed. "ideal" is the simulator as
calibrated to the thesis (every error key at its default); each source row turns on that one
source's keys at their `sim.world.realism = "lab"` values (REALISM in app/config.py); "lab" turns
them all on, every one of them with `localization.self_calibrate` off (what each source costs
uncalibrated); "lab + self-calibration" is "lab" as the mission runs it by default (the camera's
tilt taken from the survey's floor, pipeline/mount_calibration.py, marker readings and obstacles
placed again), and "ideal + self-calibration" shows what it costs with nothing to calibrate. Every source is drawn from its own stream of the seed (app/sim/realism.py), so a
source's draw is the same alone and in "lab".

Figures: UGV localization error at the end of the survey (mean and max over every UGV of every
run, position [cm] and yaw [deg]) and the obstacle centre error (mean over the obstacles found).
The UGV odometry sources of "field" are not here: the UGVs do not drive during the survey.
Last line: one JSON object.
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

from app.sweep.task import run_scenario  # noqa: E402
from app.config import REALISM, Config, load_config  # noqa: E402
from app.sim.arenas import random_arena  # noqa: E402
from app.sim.scenario import Scenario, load_scenario  # noqa: E402

# the error sources, each the "lab" keys it turns on (their values are the preset's)
SOURCES = {
    "camera mount": ("sim.camera.mount_error_sigma_deg",),
    "focal length": ("sim.camera.focal_error_pct",),
    "principal point": ("sim.camera.principal_point_error_px",),
    "marker print size": ("sim.camera.marker_size_error_pct",),
    "UAV attitude bias": ("sim.px4.est_att_bias_sigma_deg",),
    "UAV position bias": ("sim.px4.est_pos_bias_sigma_m",),
}
ARENA_M = (5.0, 4.0)


def source_changes(keys: tuple[str, ...]) -> dict[str, dict]:
    """`{section: {key: lab value}}` for the dotted `keys`."""
    out: dict[str, dict] = {}
    for dotted in keys:
        section, _, key = dotted.rpartition(".")
        out.setdefault(section, {})[key] = REALISM["lab"][section][key]
    return out


def rows_config(base: Config) -> dict[str, Config]:
    """The configurations measured, by row name: ideal, each source alone, lab (each as it costs
    uncalibrated), then lab and ideal with the self-calibration."""
    ideal = base.with_changes({"sim.world": {"realism": "ideal"}, "mission": {"explore": False},
                               "localization": {"self_calibrate": False}})
    missing = {f"{s}.{k}" for s, v in REALISM["lab"].items() for k in v} - {k for ks in SOURCES.values() for k in ks}
    if missing:  # a "lab" key nobody measures would make the budget's rows not add up to its "lab" row
        raise SystemExit(f"error_budget: lab keys without a row: {sorted(missing)}")
    out = {"ideal": ideal}
    out.update({name: ideal.with_changes(source_changes(keys)) for name, keys in SOURCES.items()})
    out["lab (all)"] = ideal.with_changes({"sim.world": {"realism": "lab"}})
    # what the survey's own floor calibrates away (pipeline/mount_calibration.py), and that it costs
    # nothing where there is nothing to calibrate
    selfcal = {"localization": {"self_calibrate": True}}
    out["lab + self-calibration"] = out["lab (all)"].with_changes(selfcal)
    out["ideal + self-calibration"] = ideal.with_changes(selfcal)
    return out


def scenarios(seeds: list[int]) -> list[tuple[Scenario, int]]:
    single = load_scenario("localization_single")
    out = []
    for seed in seeds:
        out += [(single, seed), (random_arena(seed, size=ARENA_M, n_obstacles=4), seed)]
    return out


def measure(config: Config, runs: list[tuple[Scenario, int]], max_sim_s: float) -> dict:
    pos, yaw, centre, missed = [], [], [], 0
    for scenario, seed in runs:
        rep = run_scenario(config, scenario, seed=seed, max_sim_s=max_sim_s)
        for u in rep["localization"]["ugvs"]:
            if u["position_error_m"] is None:
                missed += 1
            else:
                pos.append(u["position_error_m"])
                yaw.append(abs(u["yaw_error_deg"]))
        centre += [o["center_error_m"] for o in rep["obstacles"]["truth"] if o["detected"]]
    return {"loc_mean_cm": 100 * statistics.fmean(pos) if pos else None,
            "loc_max_cm": 100 * max(pos) if pos else None,
            "yaw_mean_deg": statistics.fmean(yaw) if yaw else None,
            "yaw_max_deg": max(yaw) if yaw else None,
            "obstacle_centre_cm": 100 * statistics.fmean(centre) if centre else None,
            "ugvs": len(pos), "not_localized": missed, "obstacles_found": len(centre)}


def _f(v: float | None, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one seed (a couple of minutes)")
    ap.add_argument("--seeds", type=int, default=4, help="seeds 1..N (default 4)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    ap.add_argument("--max-sim-s", type=float, default=900.0, help="simulated time cap per survey [s]")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    seeds = list(range(1, 2 if args.quick else args.seeds + 1))
    runs = scenarios(seeds)
    results, t0 = {}, time.perf_counter()
    print(f"seeds {seeds}; per seed localization_single and random_arena(seed, size={ARENA_M}, n_obstacles=4)")
    print(f"{'source (at its lab value)':28} | {'loc mean / max [cm]':19} | {'yaw mean / max [deg]':20} | "
          f"{'obstacle centre [cm]':20} | UGVs (missed), obstacles")
    for name, config in rows_config(load_config(overrides=args.set)).items():
        r = measure(config, runs, args.max_sim_s)
        results[name] = r
        print(f"{name:28} | {_f(r['loc_mean_cm']):>8} / {_f(r['loc_max_cm']):<8} | "
              f"{_f(r['yaw_mean_deg'], 3):>9} / {_f(r['yaw_max_deg'], 3):<8} | {_f(r['obstacle_centre_cm']):>20} | "
              f"{r['ugvs']} ({r['not_localized']}), {r['obstacles_found']}", flush=True)
    print(json.dumps({"bench": "error_budget", "seeds": seeds, "wall_s": round(time.perf_counter() - t0, 1),
                      "rows": results}))


if __name__ == "__main__":
    main()
