"""`python -m app sweep`: whole headless missions over scenarios x seeds x grid points (x the control
arm), on all cores or a Ray cluster, into a resumable folder (README "Experiments at scale").

    python -m app sweep --scenarios SPEC [--scenarios SPEC ...] --seeds 0-99 --out DIR
        [--set key=value ...] [--grid key=v1,v2,... ...] [--control] [--workers N]
        [--ray local|auto|ADDRESS] [--timeout S] [--max-sim-s S] [--config FILE]

Writes DIR/runs/<id>.json (one per run, as it ends), DIR/results.csv (every run in DIR) and
DIR/report.md with its PNG plots. The same command again runs only what is missing.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from app.sweep.engine import PoolEngine, RayEngine, TaskFn, run_sweep
from app.sweep.plan import SweepError, parse_grid, parse_scenarios, parse_seeds, plan_runs
from app.sweep.report import write_report
from app.sweep.task import run_task


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m app sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", action="append", required=True, metavar="SPEC",
                   help="a built-in scenario, a TOML file, a folder of TOML files, or random[:key=value,...] "
                        "(size=WxH, n_ugvs, n_obstacles, holes, doorway_obstacles, room_m, door_m=MIN-MAX, "
                        "extra_doors, obstacle_size_m=MIN-MAX, obstacle_height_m=MIN-MAX, hole_depth_m=MIN-MAX, "
                        "terrain=flat|uneven, terrain_amplitude_m=MIN-MAX, terrain_wavelength_m=MIN-MAX; "
                        "metres, a range may be one number); repeatable")
    p.add_argument("--seeds", required=True, help="seeds: 0-99, 3, 0,5,7-9 (a random arena is made from its seed)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="a config override for every run (repeatable)")
    p.add_argument("--grid", action="append", default=[], metavar="SECTION.KEY=V1,V2,...",
                   help="a swept config key (repeatable: the grid is their product)")
    p.add_argument("--control", action="store_true",
                   help="each run again with mission.uav_obstacles=false (paired in the report)")
    p.add_argument("--workers", default=None, help="runs at once (default: the CPU count; with --ray: the cluster's CPUs)")
    p.add_argument("--ray", default=None, metavar="local|auto|ADDRESS",
                   help="run on Ray: local (a Ray of this machine), auto (the running cluster) or its address")
    p.add_argument("--timeout", default=None, metavar="S", help="wall seconds a run may take (default: no limit)")
    p.add_argument("--max-sim-s", default="3600", metavar="S", help="simulated seconds a mission may take (default 3600)")
    p.add_argument("--config", default=None, help="config file (default: config.toml)")
    p.add_argument("--out", required=True, metavar="DIR", help="the sweep's folder (created; reused to resume)")
    return p


def _number(flag: str, text: str | None, kind: type, lo: float) -> float | int | None:
    if text is None:
        return None
    try:
        value = kind(text)
    except ValueError:
        raise SweepError(flag, text, f"must be {'an integer' if kind is int else 'a number'} >= {lo:g}") from None
    if not value >= lo:
        raise SweepError(flag, text, f"must be {'an integer' if kind is int else 'a number'} >= {lo:g}")
    return value


def main(argv: list[str], *, task_fn: TaskFn = run_task, progress: bool = True) -> int:
    """`task_fn` is the worker's task (tests give a fast stand-in); exit 2 on a bad argument, nothing written."""
    args = parser().parse_args(argv)
    try:
        workers = _number("--workers", args.workers, int, 1)
        timeout = _number("--timeout", args.timeout, float, 0.1)
        max_sim_s = _number("--max-sim-s", args.max_sim_s, float, 1.0)
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise SweepError("--out", args.out, "exists and is not a folder")
        runs = plan_runs(parse_scenarios(args.scenarios), parse_seeds(args.seeds), parse_grid(args.grid),
                         args.overrides, control=args.control, config_path=args.config)
        if args.ray is not None and not args.ray:
            raise SweepError("--ray", args.ray, "local, auto or a cluster address")
    except SweepError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.ray is None:
        engine: PoolEngine | RayEngine = PoolEngine(workers or os.cpu_count() or 1, task_fn, timeout)
    else:
        try:
            engine = RayEngine(args.ray, workers, task_fn, timeout)
        except ImportError:
            print("error: --ray: ray is not installed (pip install .[cluster])", file=sys.stderr)
            return 2
        except (ConnectionError, ValueError, RuntimeError) as exc:  # no cluster there, a bad address
            print(f"error: --ray {args.ray!r}: {exc}", file=sys.stderr)
            return 2
    try:
        result = run_sweep(runs, out, engine, max_sim_s=max_sim_s, timeout_s=timeout, config_path=args.config,
                           progress=progress)
    except KeyboardInterrupt:
        print(f"\ninterrupted: {out}/results.csv holds every run that finished; the same command resumes",
              file=sys.stderr)
        return 130
    report = write_report(out, result.records)
    print(f"{len(result.ran)} run(s) ran, {result.skipped} already done; {out / 'results.csv'}, {report}")
    return 0
