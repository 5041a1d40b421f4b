"""The mission report (DESIGN section 6): what the mission found, scored against ground truth.

`Evaluator(truth)` watches one mission (`observe` after each step: the coverage over time that
t90 needs) and writes its report. It is the only reader of ground truth besides the simulator:
with `truth=None` (real robots) the report holds the mission's own figures and leaves every
error, score and success criterion that needs the truth at null.
"""

from __future__ import annotations

import math
import threading
from dataclasses import asdict
from typing import Any

import numpy as np

from app.mission.mission import Mission
from app.mission.views import FleetFigures, MissionFindings, MissionSnapshot
from app.sim.truth import SimTruth
from pipeline.evaluation import TruthObstacle, arena_walls, evaluate, pose_errors, score_map
from pipeline.frames import GridMap
from pipeline.merge import resample

# a found obstacle is in a costmap when this share of its points' cells are marked (points at the
# edge of the costmap's height window are not marked, by the costmap's own rule)
IN_COSTMAP_SHARE = 0.9


class Evaluator:
    """Thread-safe: the stepping thread observes while a request's report reads the same bookkeeping."""

    def __init__(self, truth: SimTruth | None):
        self.truth = truth
        self.coverage_log: list[tuple[float, float]] = []  # (time since exploration start [s], coverage)
        self._lock = threading.Lock()
        self._t0: float | None = None  # the exploration start of the coverage log
        self._map_version = -1
        self._truth_free: np.ndarray | None = None  # true reachable free cells on the merged map's grid

    # --- over time ----------------------------------------------------------------------------

    def observe(self, snapshot: MissionSnapshot) -> None:
        """After a mission step (cheap unless the merged map changed)."""
        start, _ = snapshot.exploration_span
        if snapshot.merged_map is not None and start is not None:
            grid, data = snapshot.merged_map
            self.observe_map(snapshot.t, t0=start, map_grid=grid, merged=data, version=snapshot.map_version)

    def observe_map(self, t: float, *, t0: float, map_grid: GridMap, merged: np.ndarray | None, version: int) -> None:
        """The merged map `merged` (version `version`, on `map_grid`) of the exploration that began
        at `t0` [s], at mission time `t` [s]: its coverage goes into the log when it changed."""
        if self.truth is None or merged is None:
            return
        with self._lock:
            if t0 != self._t0 or self._truth_free is None:
                self._t0, self._map_version, self.coverage_log = t0, -1, []
                self._truth_free = self._on_grid(self.truth, map_grid)
            if version != self._map_version:
                self._map_version = version
                self.coverage_log.append((t - t0, self._coverage(self._truth_free, merged)))

    @staticmethod
    def _on_grid(truth: SimTruth, map_grid: GridMap) -> np.ndarray:
        """The true reachable free cells resampled onto `map_grid` (as score_map does)."""
        grid, _, free = truth.free_space(map_grid.resolution)
        rc = grid.world_to_cell(map_grid.cell_centers().reshape(-1, 2))
        inside = grid.contains(rc)
        out = np.zeros(len(rc), bool)
        out[inside] = free[rc[inside, 0], rc[inside, 1]]
        return out.reshape(map_grid.shape)

    @staticmethod
    def _coverage(free: np.ndarray, data: np.ndarray) -> float:
        """score_map's coverage without the wall-distance part (cheap enough for every merge)."""
        return float(np.count_nonzero((data >= 0) & (data < 50) & free) / max(np.count_nonzero(free), 1))

    # --- the report ---------------------------------------------------------------------------

    def report(self, mission: Mission) -> dict:
        found = mission.findings()  # one consistent instant of the mission
        loc = self._localization(found)
        obs = self._obstacles(found, mission.site.area)
        fleet = found.fleet
        # the exploration's figures at its end once it ended, so that its time stops there
        t_end = found.exploration_end_t
        expl = None if fleet is None else self.exploration(fleet, found.t if t_end is None else t_end)
        state = self.success_state(found, loc, obs, expl)
        return {"scenario": mission.site.name, "seed": mission.seed, "phase": found.phase,
                "last_error": found.last_error,
                "config": mission.config.shown(), "localization": loc, "obstacles": obs,
                "exploration": expl, "timing": {**found.timing, **found.timers,
                                                "mission_time_s": found.mission_time_s},
                "survey": found.survey,
                "frames": [asdict(f) for f in found.frames],
                "success": {k: v == "pass" for k, v in state.items()}, "success_state": state,
                "ground_truth": self.truth is not None,
                "events": [e.as_dict() for e in mission.events() if e.level != "info"]}

    def success_state(self, found: MissionFindings, loc: dict, obs: dict, expl: dict | None) -> dict[str, str]:
        """DESIGN section 6's criteria as pending / pass / fail. A criterion is pending until the
        phase that decides it is over (the survey for localization and obstacles, the start of the
        exploration for the costmaps, its end for the traversal), and fails the moment it cannot
        pass any more: a contact or fall, an abort, a failure. `success` is `state == "pass"`."""
        phase = found.phase
        # nothing pending can pass any more (an interrupted survey that can resume still may)
        over = phase == "aborted" or (phase == "failed" and not found.resume_available)
        surveyed = phase in ("map_initialised", "exploration", "done") or over
        known = self.truth is not None
        ugvs = loc["ugvs"]

        def decide(ok: bool | None, decided: bool) -> str:
            if ok:
                return "pass" if decided else "pending"
            return "fail" if decided or over else "pending"

        localized = bool(ugvs) and all(u["estimated_pose"] is not None for u in ugvs)
        state = {"ugvs_localized": "pass" if localized else decide(False, surveyed)}
        if known:
            merging = localized and all(u["position_error_m"] is not None and u["position_error_m"] <= 0.10
                                        and u["yaw_error_deg"] <= 5.0 for u in ugvs)
            state["poses_support_merging"] = decide(merging, surveyed)
            state["obstacles_detected"] = decide(all(o["detected"] for o in obs["truth"]), surveyed)
        else:  # no truth to score against: never decidable
            state["poses_support_merging"] = state["obstacles_detected"] = "fail" if over else "pending"
        started = found.fleet is not None
        state["obstacles_in_costmaps"] = decide(self._obstacles_in_costmaps(found), started)
        # contacts as the robots' own bumpers and cliff sensors said, and as the truth counted them;
        # a robot not following commands (app/mission/fleet.py) did not traverse under control
        touched = found.fleet is not None and (bool(found.fleet.contacts)
                                               or bool(found.fleet.summary["not_following_commands"]))
        if expl is not None and known and ((expl["collisions"] or 0) > 0 or (expl["hole_falls"] or 0) > 0):
            touched = True
        if touched:
            state["safe_traversal"] = "fail"
        elif phase == "done" and started:
            state["safe_traversal"] = "pass" if known and expl is not None and expl["collisions"] == 0 \
                and expl["hole_falls"] == 0 else "pending"
        else:
            state["safe_traversal"] = "fail" if over else "pending"
        values = list(state.values())
        state["all"] = "fail" if "fail" in values else "pass" if all(v == "pass" for v in values) else "pending"
        return state

    def _localization(self, found: MissionFindings) -> dict:
        rows, perr, yerr = [], [], []
        for u in found.localization:
            true = None if self.truth is None else list(self.truth.start_pose(u.name))
            row: dict[str, Any] = {"name": u.name, "marker_id": u.marker_id, "true_pose": true, "estimated_pose": None,
                                   "position_error_m": None, "yaw_error_deg": None, "readings": u.readings}
            e = u.estimate
            if e is None:
                row["reason"] = u.reason
            else:
                row["estimated_pose"] = [e[0], e[1], math.degrees(e[2])]
                if true is not None:
                    d, dy = pose_errors(true, row["estimated_pose"])
                    row.update(position_error_m=d, yaw_error_deg=dy)
                    perr.append(d)
                    yerr.append(dy)
            rows.append(row)
        return {"estimator": found.estimator, "ugvs": rows,
                "mean_position_error_m": float(np.mean(perr)) if perr else None,
                "max_position_error_m": float(np.max(perr)) if perr else None,
                "mean_yaw_error_deg": float(np.mean(yerr)) if yerr else None}

    def _obstacles(self, found: MissionFindings, area: tuple[float, float]) -> dict:
        out: dict[str, Any] = {"mode": found.obstacle_mode, "truth": [], "detected_count": None,
                               "false_detections": None, "mean_center_error_m": None,
                               "clusters": len(found.obstacles), "wall_clusters": len(found.walls),
                               "cloud_points": found.cloud_points,
                               "wall_points": found.cloud_points - len(found.cloud_without_walls)}
        if self.truth is None:
            return out
        truth = [TruthObstacle(o.center, np.array(o.footprint()), o.height, o.kind) for o in self.truth.obstacles]
        walls = arena_walls(area, self.truth.walls())
        ev = evaluate(list(found.clusters), truth, walls, self.truth.ugv_poses())
        out.update(truth=[{"index": r.index, "kind": r.kind, "height_m": r.height_m, "detected": r.detected,
                           "center_error_m": r.center_error_m} for r in ev.truth],
                   detected_count=ev.detected_count, false_detections=ev.false_detections,
                   mean_center_error_m=ev.mean_center_error_m)
        return out

    def exploration(self, fleet: FleetFigures, t: float) -> dict:
        """The report's `exploration` at mission time `t` [s]."""
        out = {"time_s": round(t - fleet.t0, 2), **fleet.summary}
        if self.truth is None or fleet.merged is None:
            return {"coverage": None, "map_iou": None, "t90_s": None, "path_length_m": None, "overlap": None,
                    "collisions": None, "hole_falls": None, "map_wall_error_m": None, "scored_from": None, **out}
        self.observe_map(t, t0=fleet.t0, map_grid=fleet.map_grid, merged=fleet.merged, version=fleet.map_version)
        grid, occ, free = self.truth.free_space(fleet.map_grid.resolution)
        s = score_map(grid, occ, free, fleet.map_grid, fleet.merged)
        with self._lock:
            t90 = next((t for t, c in self.coverage_log if c >= 0.9), None)
        per_robot = 0.0
        for r in fleet.robots:
            own = resample(r.grid, r.T_map_odom, fleet.map_grid)
            per_robot += score_map(grid, occ, free, fleet.map_grid, own).coverage
        record = self.truth.ugv_record()  # empty while a robot side in another process has not reported

        def total(key: str):
            return sum(v[key] for v in record.values()) if record else None

        return {"coverage": round(s.coverage, 4), "map_iou": round(s.map_iou, 4),
                "t90_s": None if t90 is None else round(t90, 2),
                "path_length_m": None if not record else round(total("path_length_m"), 3),
                "overlap": round(per_robot - 1.0, 4) if len(fleet.robots) > 1 else 0.0,
                "collisions": total("collisions"), "hole_falls": total("hole_falls"),
                # per UGV: its simulated motion, or an external robot's reported odometry (app/sim/ugv.py ReportedUgv)
                "scored_from": {name: v["scored_from"] for name, v in record.items()} or None,
                "map_wall_error_m": None if math.isnan(s.map_wall_error_m) else round(s.map_wall_error_m, 4),
                **out}

    def _obstacles_in_costmaps(self, found: MissionFindings) -> bool:
        """Every obstacle and hole the UAV found (the arena's wall bases apart) is in every UGV's
        costmap: IN_COSTMAP_SHARE of its points' cells marked by the UAV layer. With nothing found,
        right only where the truth says there is nothing to find."""
        if found.fleet is None:
            return False
        if not found.obstacles:
            return self.truth is not None and not self.truth.obstacles
        if not found.uav_obstacles:
            return False
        return all(share >= IN_COSTMAP_SHARE for shares in found.fleet.uav_shares.values() for share in shares)
