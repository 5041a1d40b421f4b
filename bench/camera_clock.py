"""Localization error against the camera clock's offset from PX4's, with and without TIMESYNC,
the thesis estimator beside ours (issue 13).

The camera host's clock (frame stamps) runs apart from PX4's time_boot by an offset, a drift and
a stamp jitter (camera.clock_*). With `mission.timesync` the ground link's TIMESYNC maps stamps
to vehicle time; without it the stamps are taken as vehicle time. Whole headless missions (the
survey and localization only) on `localization_single` and `map_init_three`, every UGV's error.

    .venv/bin/python bench/camera_clock.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.sweep.task import run_scenario  # noqa: E402
from app.config import load_config  # noqa: E402
from app.sim.scenario import load_scenario  # noqa: E402

DRIFT_PPM, JITTER_MS = 20.0, 5.0


def errors(scenario: str, offset_s: float, timesync: bool, estimator: str) -> list[float | None]:
    """Each UGV's position error [m], None for a UGV left unlocalized."""
    cfg = load_config("/dev/null", overrides=[
        "mission.explore=false", f"localization.estimator={estimator}", f"mission.timesync={str(timesync).lower()}",
        f"sim.camera.clock_offset_s={offset_s}", f"sim.camera.clock_drift_ppm={DRIFT_PPM}",
        f"sim.camera.clock_jitter_ms={JITTER_MS}"])
    report = run_scenario(cfg, load_scenario(scenario))
    return [u["position_error_m"] for u in report["localization"]["ugvs"]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="offset 0.3 s on localization_single only")
    args = ap.parse_args()
    offsets = [0.3] if args.quick else [0.0, 0.1, 0.3, 0.5]
    scenarios = ["localization_single"] if args.quick else ["localization_single", "map_init_three"]
    t0 = time.monotonic()
    figures = {}
    print(f"drift {DRIFT_PPM:g} ppm, jitter {JITTER_MS:g} ms; position error [cm] over {scenarios}")
    print(f"{'offset s':>8} {'timesync':>8} {'estimator':>9} {'mean':>6} {'max':>6} {'localized':>9}")
    for offset in offsets:
        for timesync in (True, False):
            for estimator in ("default", "thesis"):
                every = [x for s in scenarios for x in errors(s, offset, timesync, estimator)]
                e = [x for x in every if x is not None]
                mean, worst = 100 * float(np.mean(e)), 100 * float(np.max(e))
                print(f"{offset:8.1f} {str(timesync):>8} {estimator:>9} {mean:6.2f} {worst:6.2f} "
                      f"{len(e):>5d} / {len(every)}")
                key = f"{estimator}_{'ts' if timesync else 'raw'}_{offset:g}"
                figures[f"{key}_mean_cm"], figures[f"{key}_max_cm"] = round(mean, 2), round(worst, 2)
                figures[f"{key}_unlocalized"] = len(every) - len(e)
    figures["wall_s"] = round(time.monotonic() - t0, 1)
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
