"""Across processes as good as in process? The same scenarios, same seeds, in process (the embedded
simulator) and across processes (`app robots --pace` + the console's mission on the ros2 backend),
on a quiet machine and beside a CPU load (two busy processes of this benchmark's own).

    python bench/across.py [--quick] [--scenario NAME ...] [--speed 4] [--loads quiet,loaded]

Per run: success (the whole mission's criteria), mean localization error, map IoU, contacts
(collisions, hole falls), frames received and dropped (lost on the way or late, from the report's
`frames`), readings per marker. `--quick`: two scenarios. A whole run takes long (tens of minutes);
run it under `nice`. Last line: one JSON object, with the machine's load average at the start and
the largest IoU gap between in process and across under each load.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.ros2 import _row, across  # noqa: E402 - also picks the random ROS_DOMAIN_ID and localhost discovery
from app.config import load_config  # noqa: E402
from app.sim.scenario import load_scenario  # noqa: E402
from app.sweep.task import run_scenario  # noqa: E402

SCENARIOS = ("localization_single", "full_two_ugvs", "rooms_three_ugvs", "full_three_ugvs_trapped", "holes")
QUICK = ("localization_single", "full_two_ugvs")
BUSY = "while True: pass"  # one core's worth of load


class CpuLoad:
    """`n` busy processes for the length of a `with`; ended by their own handles."""

    def __init__(self, n: int):
        self.n = n
        self._procs: list[subprocess.Popen] = []

    def __enter__(self) -> "CpuLoad":
        self._procs = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(self.n)]
        return self

    def __exit__(self, *exc) -> None:
        for p in self._procs:
            p.kill()
            p.wait()


def in_process(name: str) -> dict:
    s = load_scenario(name)
    config = load_config(None, s.site().config_overrides())
    return _row(run_scenario(config, s))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two scenarios: " + ", ".join(QUICK))
    ap.add_argument("--scenario", action="append", default=None)
    ap.add_argument("--speed", type=float, default=4.0, help="the robot side's --speed")
    ap.add_argument("--loads", default="quiet,loaded", help="comma-separated: quiet, loaded (two busy processes)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    names = args.scenario or list(QUICK if args.quick else SCENARIOS)
    load_avg = os.getloadavg()
    rows = []
    print(f"{'scenario':24s} {'load':>6s} {'where':>8s} {'ok':>3s} {'loc cm':>6s} {'IoU':>6s} {'cont':>4s} "
          f"{'frames':>7s} {'dropped':>7s} {'wall s':>7s}  readings / last error")
    for load in args.loads.split(","):
        if load not in ("quiet", "loaded"):
            ap.error(f"--loads: {load!r} is neither quiet nor loaded")
        with CpuLoad(2 if load == "loaded" else 0):
            for name in names:
                for where in ("in-proc", "across"):
                    r = in_process(name) if where == "in-proc" else across(name, args.speed, True,
                                                                          robot_args=("--pace",))
                    r = {"scenario": name, "load": load, "where": where, **{k: v for k, v in r.items()
                                                                           if k in KEPT}}
                    rows.append(r)
                    print(f"{name:24s} {load:>6s} {where:>8s} {'yes' if r['success'] else 'no':>3s} "
                          f"{_f(r['loc_cm'], 6, 2)} {_f(r['iou'], 6, 3)} {_f(r['collisions'], 4, 0)} "
                          f"{r['frames_received']:7d} {r['frames_dropped']:7d} {r['wall_s']:7.1f}  "
                          f"{r['readings']} {r['last_error'][:80]}", flush=True)
    gaps = {}
    for load in {r["load"] for r in rows}:
        pairs = [(a, b) for a in rows for b in rows if a["load"] == b["load"] == load and a["scenario"] == b["scenario"]
                 and a["where"] == "in-proc" and b["where"] == "across"]
        iou = [abs(a["iou"] - b["iou"]) for a, b in pairs if a["iou"] is not None and b["iou"] is not None]
        gaps[load] = {"max_iou_gap": round(max(iou), 4) if iou else None,
                      "same_success": all(a["success"] == b["success"] for a, b in pairs)}
    print(json.dumps({"quick": args.quick, "speed": args.speed, "loadavg_at_start": [round(v, 2) for v in load_avg],
                      "gaps": gaps, "runs": rows}))
    return 0


KEPT = ("success", "phase", "loc_cm", "iou", "coverage", "collisions", "obstacles", "frames_received",
        "frames_dropped", "readings", "wall_s", "rtf", "last_error")


def _f(v, width: int, digits: int) -> str:
    return f"{'-':>{width}s}" if v is None else f"{v:{width}.{digits}f}"


if __name__ == "__main__":
    sys.exit(main())
