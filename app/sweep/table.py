"""The sweep's table: one row per run file, flattened from the report (DIR/results.csv).

A row holds what decided the run (scenario, seed, arm, grid values, every override, the config's
hash, the simulated time limit) beside what it gave, so the table alone is enough to repeat a run.
"""

from __future__ import annotations

import csv
import io
import os
import tempfile
from pathlib import Path

CRITERIA = ("ugvs_localized", "poses_support_merging", "obstacles_detected", "obstacles_in_costmaps", "safe_traversal")
HEAD = ("run_id", "scenario", "seed", "arm")
TAIL = ("overrides", "config_hash", "max_sim_s", "status", "error", "phase", "success",
        *(f"success_{c}" for c in CRITERIA),
        "collisions", "hole_falls", "localization_mean_m", "localization_max_m", "localization_yaw_mean_deg",
        "obstacles_truth", "obstacles_detected", "obstacles_false", "obstacles_center_error_m",
        "coverage", "map_iou", "t90_s", "exploration_time_s", "sim_time_s", "real_time_factor",
        "mission_wall_s", "wall_s")


def row_of(rec: dict) -> dict:
    rep = rec.get("report") or {}
    loc = rep.get("localization") or {}
    obs = rep.get("obstacles") or {}
    ex = rep.get("exploration") or {}
    success = rep.get("success") or {}
    row = {"run_id": rec["id"], "scenario": rec["scenario"], "seed": rec["seed"], "arm": rec["arm"],
           **rec["grid"], "overrides": ";".join(rec["overrides"]), "config_hash": rec.get("config_hash"),
           "max_sim_s": rec["max_sim_s"], "status": rec["status"], "error": rec.get("error"),
           "phase": rep.get("phase"), "success": success.get("all"),
           **{f"success_{c}": success.get(c) for c in CRITERIA},
           "collisions": ex.get("collisions"), "hole_falls": ex.get("hole_falls"),
           "localization_mean_m": loc.get("mean_position_error_m"), "localization_max_m": loc.get("max_position_error_m"),
           "localization_yaw_mean_deg": loc.get("mean_yaw_error_deg"),
           "obstacles_truth": len(obs["truth"]) if "truth" in obs else None,
           "obstacles_detected": obs.get("detected_count"), "obstacles_false": obs.get("false_detections"),
           "obstacles_center_error_m": obs.get("mean_center_error_m"),
           "coverage": ex.get("coverage"), "map_iou": ex.get("map_iou"), "t90_s": ex.get("t90_s"),
           "exploration_time_s": ex.get("time_s"), "sim_time_s": rep.get("sim_time_s"),
           "real_time_factor": rep.get("real_time_factor"), "mission_wall_s": rep.get("wall_time_s"),
           "wall_s": rec.get("wall_s")}
    return row


def rows_of(records: dict[str, dict]) -> tuple[list[str], list[dict]]:
    """The columns (grid keys between the run's identity and its results) and the rows, in a stable order."""
    grid_keys: list[str] = []
    for rec in records.values():
        grid_keys.extend(k for k in rec["grid"] if k not in grid_keys)
    rows = sorted((row_of(r) for r in records.values()),
                  key=lambda r: (r["scenario"], [str(r.get(k)) for k in grid_keys], r["arm"], r["seed"]))
    return [*HEAD, *grid_keys, *TAIL], rows


def write_table(out: Path, records: dict[str, dict]) -> None:
    columns, rows = rows_of(records)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(out / "results.csv", buf.getvalue())


def write_atomic(path: Path, text: str) -> None:
    """A temporary file renamed over `path`: a reader (or a crash) never sees half a file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
