"""The UAV's watch (issue 24): does keeping watch during the exploration hold the UGVs' poses?

    nice -n 19 python bench/watch.py [--arenas N] [--size WxH | --scenario NAME] [--timeout S] [--set key=value ...]
                                     [--max-wall-s S]

Over N random arenas (`random_arena(seed, size=--size)`, seeds 0..N-1), or with `--scenario NAME`
one scenario (a built-in such as corridor_featureless, or a file) under the simulator's seeds
0..N-1, under `sim.world.realism = "field"` (the heavy UGV drift: wheel slip, gyro bias), each arena
is run twice in this one run with the same seed: `uav.watch = false` and `uav.watch = true`. Per run, sampled every SAMPLE_S of the
exploration against the simulator's truth: each UGV's pose error (the mission's own pose of it: the
fleet's fused belief when there is one, else its live estimate): mean over the exploration and
final; with the watch, the mission time from the exploration's start to the first fix accepted
(`first_fix_s`); from the report: the merged map's IoU and wall error, collisions. Printed per arena and as
medians with the watch-on / watch-off ratio of each, the final error's per-arena on / off ratio
(median, arenas better, arenas halved; arenas where both runs ended `done`), and the pose error over
time (the UGVs' mean at each sample, the median over the arenas per TRACE_BIN_S of exploration).
Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.backends.compose import SimProvider  # noqa: E402
from app.config import load_config  # noqa: E402
from app.mission.mission import Mission, MissionConflict  # noqa: E402
from app.mission.runner import run_to_end  # noqa: E402
from app.session import open_session  # noqa: E402
from app.sim.arenas import random_arena  # noqa: E402
from app.sim.scenario import Scenario, load_scenario  # noqa: E402

SAMPLE_S = 1.0  # [s of mission time] between two pose-error samples
TRACE_BIN_S = 10.0  # [s of exploration] the error-over-time table's step
# a quicker survey than the thesis's 0.10 m/s, the same for both runs of an arena
QUICK = ("uav.speed_mps=0.3", "uav.transit_speed_mps=0.4")


def run(seed: int, scenario: Scenario, watch: bool, timeout_s: float, extra: list[str]) -> dict:
    config = load_config(None, scenario.site().config_overrides() + list(QUICK) + [
        "sim.world.realism=field", f"uav.watch={'true' if watch else 'false'}",
        f"mission.exploration_timeout_s={timeout_s}"] + extra)
    session = open_session(SimProvider(scenario), config, seed=seed)
    errors: list[float] = []  # every UGV's position error at each sample
    trace: list[list[float]] = []  # [s since the exploration began, the UGVs' mean position error] per sample
    finals: dict[str, float] = {}
    yaw_finals: dict[str, float] = {}
    due = [0.0]
    first_fix: list[float] = []

    def observe(m: Mission) -> None:
        session.observe(m)
        snap = m.snapshot()
        if snap.phase == "exploration" and snap.uav_fixes and not first_fix and snap.exploration_span[0] is not None:
            first_fix.append(snap.t - snap.exploration_span[0])
        if snap.phase != "exploration" or snap.t < due[0] or session.display is None:
            return
        due[0] = snap.t + SAMPLE_S
        truth = session.display.ghosts().ugv_poses
        poses = {n: b[:3] for n, b in snap.beliefs.items()} or snap.ugv_pose_estimate_live
        now = []
        for name, (x, y, yaw) in poses.items():
            if name in truth:
                tx, ty, tyaw = truth[name]
                finals[name] = math.hypot(x - tx, y - ty)
                yaw_finals[name] = abs(math.degrees(math.remainder(yaw - tyaw, math.tau)))
                errors.append(finals[name])
                now.append(finals[name])
        if now and snap.exploration_span[0] is not None:
            trace.append([round(snap.t - snap.exploration_span[0], 2), round(statistics.fmean(now), 4)])

    t0 = time.perf_counter()
    try:
        mission = session.mission
        mission.launch_survey()
        run_to_end(mission, max_sim_s=3600.0, observers=[observe])
        if mission.snapshot().phase == "map_initialised":  # run_to_end starts it; a refusal leaves it here
            raise MissionConflict(mission.snapshot().last_error)
        report = session.report()
    finally:
        session.close()
    expl = report.get("exploration") or {}
    w = expl.get("watch") or {}
    return {"seed": seed, "watch": watch, "phase": report.get("phase"), "wall_s": round(time.perf_counter() - t0, 1),
            "mean_error_m": statistics.fmean(errors) if errors else None,
            "final_error_m": statistics.fmean(finals.values()) if finals else None,
            "final_yaw_error_deg": statistics.fmean(yaw_finals.values()) if yaw_finals else None,
            "first_fix_s": round(first_fix[0], 2) if first_fix else None,
            "exploration_s": expl.get("time_s"), "map_iou": expl.get("map_iou"), "map_wall_error_m": expl.get("map_wall_error_m"),
            "collisions": expl.get("collisions"), "legs": w.get("legs_flown"), "fixes": w.get("fixes_accepted"),
            "rejected": w.get("fixes_rejected"), "reanchors": w.get("reanchors"),
            "battery_landed_pct": w.get("battery_at_landing_pct"), "trace": trace}


def median(rows: list[dict], key: str) -> float | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return statistics.median(vals) if vals else None


def error_over_time(rows: dict[bool, list[dict]]) -> list[list]:
    """[bin start [s], median error watch off, on [m]] per TRACE_BIN_S: each run's mean error in the
    bin, the median over the runs that reached it."""
    def binned(trace: list[list[float]]) -> dict[int, float]:
        by: dict[int, list[float]] = {}
        for t, e in trace:
            by.setdefault(int(t // TRACE_BIN_S), []).append(e)
        return {k: statistics.fmean(v) for k, v in by.items()}

    per = {b: [binned(r.get("trace") or []) for r in rows[b]] for b in (False, True)}
    last = max((k for b in per for d in per[b] for k in d), default=-1)
    out = []
    for k in range(last + 1):
        med = [statistics.median(v) if (v := [d[k] for d in per[b] if k in d]) else None for b in (False, True)]
        out.append([k * TRACE_BIN_S, *med])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--arenas", type=int, default=20)
    ap.add_argument("--size", default="5x4", help="random arena size WxH [m]")
    ap.add_argument("--scenario", default=None,
                    help="one scenario (built-in name or file) under seeds 0..N-1 instead of random arenas")
    ap.add_argument("--timeout", type=float, default=90.0, help="mission.exploration_timeout_s")
    ap.add_argument("--set", action="append", default=[], help="key=value for both runs")
    ap.add_argument("--watch", default="off,on", help="the runs per arena: off,on (both), off, on, or none")
    ap.add_argument("--rows", type=Path, action="append", default=[],
                    help="a previous run's output (repeatable): its rows stand in for a setting not run here, read "
                         "at the end (a lockstep run's rows do not depend on the load, and a change to the watch "
                         "alone leaves the off rows as they were)")
    ap.add_argument("--max-wall-s", type=float, default=math.inf,
                    help="start no further arena after this much wall time (the arenas done are summed up)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    w, h = (float(v) for v in args.size.split("x"))
    rows: dict[bool, list[dict]] = {False: [], True: []}
    settings = {setting == "on" for setting in args.watch.split(",") if setting != "none"}
    t0 = time.perf_counter()
    done = 0
    for seed in range(args.arenas):
        if time.perf_counter() - t0 > args.max_wall_s:
            break
        done += 1
        for watch in sorted(settings):
            try:
                scenario = load_scenario(args.scenario) if args.scenario else random_arena(seed, size=(w, h))
                r = run(seed, scenario, watch, args.timeout, args.set)
            except Exception as exc:  # noqa: BLE001 - one arena's failure is a row, not the end of the bench
                r = {"seed": seed, "watch": watch, "error": f"{type(exc).__name__}: {exc}"}
            rows[watch].append(r)
            print(json.dumps({k: v for k, v in r.items() if k != "trace"}), flush=True)
    earlier = [json.loads(line) for f in args.rows for line in f.read_text().splitlines() if line.startswith('{"seed"')]
    for watch in {False, True} - settings:
        rows[watch] = [next(r for r in earlier if r["seed"] == seed and r["watch"] == watch)
                       for seed in range(done) if any(r["seed"] == seed and r["watch"] == watch for r in earlier)]
    keys = ("mean_error_m", "final_error_m", "final_yaw_error_deg", "map_iou", "map_wall_error_m", "collisions")
    summary: dict = {"arenas": done, "scenario": args.scenario, "size_m": None if args.scenario else [w, h],
                     "exploration_timeout_s": args.timeout, "realism": "field"}
    for key in keys:
        off, on = median(rows[False], key), median(rows[True], key)
        summary[key] = {"off": off, "on": on,
                        "ratio_on_off": None if off in (None, 0) or on is None else round(on / off, 3)}
        print(f"{key:22s} median off {off!s:>22s}  on {on!s:>22s}  ratio {summary[key]['ratio_on_off']}")
    # the ratio of medians hides the arenas: each arena's own on / off ratio of the final error too
    on_by_seed = {r["seed"]: r for r in rows[True]}
    pairs = [(a["final_error_m"], b["final_error_m"]) for a in rows[False] if (b := on_by_seed.get(a["seed"]))
             and a.get("phase") == b.get("phase") == "done" and a.get("final_error_m") and b.get("final_error_m") is not None]
    ratios = [on / off for off, on in pairs]
    summary["final_error_per_arena"] = {
        "arenas": len(ratios), "median_ratio_on_off": round(statistics.median(ratios), 3) if ratios else None,
        "better": sum(r < 1.0 for r in ratios), "halved": sum(r <= 0.5 for r in ratios)}
    print(f"final_error per arena  median ratio {summary['final_error_per_arena']['median_ratio_on_off']}, "
          f"better in {summary['final_error_per_arena']['better']} of {len(ratios)}, "
          f"halved in {summary['final_error_per_arena']['halved']}")
    summary["collisions_total"] = {k: sum(r.get("collisions") or 0 for r in rows[b]) for k, b in (("off", False), ("on", True))}
    summary["fixes_median"] = median(rows[True], "fixes")
    summary["legs_median"] = median(rows[True], "legs")
    summary["first_fix_s_median"] = median(rows[True], "first_fix_s")
    summary["errors"] = [r for b in (False, True) for r in rows[b] if "error" in r]
    summary["error_over_time"] = error_over_time(rows)
    print(f"{'exploration s':>14s}{'error off m':>13s}{'error on m':>12s}")
    for t, off, on in summary["error_over_time"]:
        print(f"{t:>14.0f}{off if off is None else round(off, 3)!s:>13s}{on if on is None else round(on, 3)!s:>12s}")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
