"""Stand-in task functions for tests/test_sweep.py: light to import (each run is a fresh spawned
process), each a module-level function so that a worker can unpickle it by name.

The behaviour of a run is chosen by its seed and by files in the folder `SWEEP_TEST_DIR` names:
every call leaves `calls/<run id>.<pid>` there, so a test counts how often each run ran."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

CRASH_SEED = 13  # the worker dies (os._exit) on this seed
HANG_SEED = 21  # the run never ends (a timeout must end it)
RAISE_SEED = 34  # the task raises (as run_task reports a mission's exception: status error)
INTERRUPT_SEED = 50  # the first time: Ctrl-C to the sweep (SIGINT to the parent), as a user would


def _calls() -> Path:
    d = Path(os.environ["SWEEP_TEST_DIR"]) / "calls"
    d.mkdir(parents=True, exist_ok=True)
    return d


def fake_mission(task: dict) -> dict:
    (_calls() / f"{task['id']}.{os.getpid()}").touch()
    seed = task["seed"]
    if seed == CRASH_SEED:
        os._exit(3)
    if seed == HANG_SEED:
        time.sleep(600)
    if seed == RAISE_SEED:
        raise ValueError("a stand-in failure")
    marker = Path(os.environ["SWEEP_TEST_DIR"]) / "interrupted"
    if seed == INTERRUPT_SEED and not marker.exists():
        marker.touch()
        os.kill(os.getppid(), signal.SIGINT)
        time.sleep(0.5)
    off = any(o == "mission.uav_obstacles=false" for o in task["overrides"])
    report = {"phase": "done", "success": {"all": seed % 3 != 0 and not off},
              "localization": {"mean_position_error_m": 0.001 * (seed % 7), "max_position_error_m": 0.002 * (seed % 7)},
              "obstacles": {"truth": [{}, {}], "detected_count": 2, "false_detections": 0, "mean_center_error_m": 0.01},
              "exploration": {"coverage": 0.9 + 0.001 * (seed % 10), "map_iou": 0.95, "t90_s": 30.0, "time_s": 40.0,
                              "collisions": 2 if off else 0, "hole_falls": 0},
              "sim_time_s": 60.0, "real_time_factor": 10.0, "wall_time_s": 6.0}
    return {"status": "ok", "config_hash": "fake", "report": report, "wall_s": 0.01,
            "coverage_log": [[0.0, 0.1], [10.0 + seed % 5, 0.6], [30.0, 0.9 + 0.001 * (seed % 10)]]}
