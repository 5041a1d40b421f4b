"""The mission report (DESIGN section 6): what the mission found, scored against ground truth.

`Evaluator(truth)` watches one mission (`observe` after each step: the coverage over time that
t90 needs) and writes its report. It is the only reader of ground truth besides the simulator:
with `truth=None` (real robots) the report holds the mission's own figures and leaves every
error, score and success criterion that needs the truth at null.
"""

from __future__ import annotations

import math

import numpy as np

from app.mission.fleet import Fleet
from app.mission.mission import Mission
from app.sim.truth import SimTruth
from pipeline.evaluation import TruthObstacle, arena_walls, evaluate, pose_errors, score_map
from pipeline.frames import GridMap
from pipeline.merge import resample

# a found obstacle is in a costmap when this share of its points' cells are marked (points at the
# edge of the costmap's height window are not marked, by the costmap's own rule)
IN_COSTMAP_SHARE = 0.9


class Evaluator:
    def __init__(self, truth: SimTruth | None):
        self.truth = truth
        self.coverage_log: list[tuple[float, float]] = []  # (time since exploration start [s], coverage)
        self._fleet: Fleet | None = None
        self._map_version = -1
        self._truth_free: np.ndarray | None = None  # true reachable free cells on the merged map's grid

    # --- over time ----------------------------------------------------------------------------

    def observe(self, mission: Mission) -> None:
        """After a mission step (cheap unless the merged map changed); under the mission's lock, as
        `report` is, since a request's report and the stepping thread share this bookkeeping."""
        if mission.fleet is not None:
            with mission.lock:
                self.observe_fleet(mission.fleet, mission.t)

    def observe_fleet(self, fleet: Fleet, t: float) -> None:
        if self.truth is None or fleet.merged is None:
            return
        if fleet is not self._fleet:
            self._fleet, self._map_version, self.coverage_log = fleet, -1, []
            self._truth_free = self._on_grid(fleet.map_grid)
        if fleet.map_version != self._map_version:
            self._map_version = fleet.map_version
            self.coverage_log.append((t - fleet.t0, self._coverage(fleet.merged.data)))

    def _on_grid(self, map_grid: GridMap) -> np.ndarray:
        """The true reachable free cells resampled onto `map_grid` (as score_map does)."""
        grid, _, free = self.truth.free_space(map_grid.resolution)
        rc = grid.world_to_cell(map_grid.cell_centers().reshape(-1, 2))
        inside = grid.contains(rc)
        out = np.zeros(len(rc), bool)
        out[inside] = free[rc[inside, 0], rc[inside, 1]]
        return out.reshape(map_grid.shape)

    def _coverage(self, data: np.ndarray) -> float:
        """score_map's coverage without the wall-distance part (cheap enough for every merge)."""
        free = self._truth_free
        return float(np.count_nonzero((data >= 0) & (data < 50) & free) / max(np.count_nonzero(free), 1))

    # --- the report ---------------------------------------------------------------------------

    def report(self, mission: Mission) -> dict:
        # under the mission's lock: one consistent instant (the stepping thread builds the fleet
        # and its merged map while a request reads them)
        with mission.lock:
            return self._report(mission)

    def _report(self, mission: Mission) -> dict:
        loc = self._localization(mission)
        obs = self._obstacles(mission)
        fleet = mission.fleet
        # the exploration's figures at its end once it ended, so that its time stops there
        t_end = mission.exploration_end_t
        expl = None if fleet is None else self.exploration(fleet, mission.t if t_end is None else t_end)
        state = self.success_state(mission, loc, obs, expl)
        return {"scenario": mission.site.name, "seed": mission.seed, "phase": mission.phase,
                "config": mission.config.shown(), "localization": loc, "obstacles": obs,
                "exploration": expl, "timing": {**mission.timing(), **mission.timers(),
                                                "mission_time_s": mission.mission_time_s()},
                "survey": mission.survey_summary(),
                "success": {k: v == "pass" for k, v in state.items()}, "success_state": state,
                "ground_truth": self.truth is not None,
                "events": [e.as_dict() for e in mission.events() if e.level != "info"]}

    def success_state(self, mission: Mission, loc: dict, obs: dict, expl: dict | None) -> dict[str, str]:
        """DESIGN section 6's criteria as pending / pass / fail. A criterion is pending until the
        phase that decides it is over (the survey for localization and obstacles, the start of the
        exploration for the costmaps, its end for the traversal), and fails the moment it cannot
        pass any more: a contact or fall, an abort, a failure. `success` is `state == "pass"`."""
        phase = mission.phase
        # nothing pending can pass any more (an interrupted survey that can resume still may)
        over = phase == "aborted" or (phase == "failed" and mission.why_not_resume() is not None)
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
        started = mission.fleet is not None
        state["obstacles_in_costmaps"] = decide(self._obstacles_in_costmaps(mission), started)
        # contacts as the robots' own bumpers and cliff sensors said, and as the truth counted them
        touched = started and bool(mission.fleet.contacts)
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

    def _localization(self, mission: Mission) -> dict:
        rows, perr, yerr = [], [], []
        est = mission.ugv_estimates()
        for u in mission.site.ugvs:
            true = None if self.truth is None else list(self.truth.start_pose(u.name))
            readings, _, reason = mission.localization_status(u.marker_id)
            row = {"name": u.name, "marker_id": u.marker_id, "true_pose": true, "estimated_pose": None,
                   "position_error_m": None, "yaw_error_deg": None, "readings": readings}
            e = est.get(u.name)
            if e is None:
                row["reason"] = reason
            else:
                row["estimated_pose"] = [e[0], e[1], math.degrees(e[2])]
                if true is not None:
                    d, dy = pose_errors(true, row["estimated_pose"])
                    row.update(position_error_m=d, yaw_error_deg=dy)
                    perr.append(d)
                    yerr.append(dy)
            rows.append(row)
        return {"estimator": mission.config.localization.estimator, "ugvs": rows,
                "mean_position_error_m": float(np.mean(perr)) if perr else None,
                "max_position_error_m": float(np.max(perr)) if perr else None,
                "mean_yaw_error_deg": float(np.mean(yerr)) if yerr else None}

    def _obstacles(self, mission: Mission) -> dict:
        clusters = mission.obstacles.clusters()
        obstacles, walls = mission.obstacle_split()
        out = {"mode": mission.config.obstacles.mode, "truth": [], "detected_count": None,
               "false_detections": None, "mean_center_error_m": None,
               "clusters": len(obstacles), "wall_clusters": len(walls),
               "cloud_points": int(len(mission.obstacle_cloud())),
               "wall_points": int(len(mission.obstacle_cloud()) - len(mission.obstacle_cloud_without_walls()))}
        if self.truth is None:
            return out
        truth = [TruthObstacle(o.center, np.array(o.footprint()), o.height, o.kind) for o in self.truth.obstacles]
        walls = arena_walls(mission.site.area, self.truth.walls())
        ev = evaluate(clusters, truth, walls, self.truth.ugv_poses())
        out.update(truth=[{"index": r.index, "kind": r.kind, "height_m": r.height_m, "detected": r.detected,
                           "center_error_m": r.center_error_m} for r in ev.truth],
                   detected_count=ev.detected_count, false_detections=ev.false_detections,
                   mean_center_error_m=ev.mean_center_error_m)
        return out

    def exploration(self, fleet: Fleet, t: float) -> dict:
        """The report's `exploration` at mission time `t` [s]."""
        out = {"time_s": round(t - fleet.t0, 2), **fleet.summary()}
        if self.truth is None or fleet.merged is None:
            return {"coverage": None, "map_iou": None, "t90_s": None, "path_length_m": None, "overlap": None,
                    "collisions": None, "hole_falls": None, "map_wall_error_m": None, **out}
        self.observe_fleet(fleet, t)
        grid, occ, free = self.truth.free_space(fleet.map_grid.resolution)
        s = score_map(grid, occ, free, fleet.map_grid, fleet.merged.data)
        t90 = next((t for t, c in self.coverage_log if c >= 0.9), None)
        per_robot = 0.0
        for a in fleet.agents.values():
            own = resample(a.grid.to_msg(), a.T_map_odom, fleet.map_grid)
            per_robot += score_map(grid, occ, free, fleet.map_grid, own).coverage
        record = self.truth.ugv_record()  # empty while a robot side in another process has not reported

        def total(key: str):
            return sum(v[key] for v in record.values()) if record else None

        return {"coverage": round(s.coverage, 4), "map_iou": round(s.map_iou, 4),
                "t90_s": None if t90 is None else round(t90, 2),
                "path_length_m": None if not record else round(total("path_length_m"), 3),
                "overlap": round(per_robot - 1.0, 4) if len(fleet.agents) > 1 else 0.0,
                "collisions": total("collisions"), "hole_falls": total("hole_falls"),
                "map_wall_error_m": None if math.isnan(s.map_wall_error_m) else round(s.map_wall_error_m, 4),
                **out}

    def _obstacles_in_costmaps(self, mission: Mission) -> bool:
        """Every obstacle and hole the UAV found (the arena's wall bases apart) is in every UGV's
        costmap: IN_COSTMAP_SHARE of its points' cells marked by the UAV layer. With nothing found,
        right only where the truth says there is nothing to find."""
        fleet = mission.fleet
        if fleet is None:
            return False
        obstacles, _ = mission.obstacle_split()
        if not obstacles:
            return self.truth is not None and not self.truth.obstacles
        if not mission.config.mission.uav_obstacles:
            return False
        return all(agent.nav.costmap.uav_share(c.xy) >= IN_COSTMAP_SHARE
                   for agent in fleet.agents.values() for c in obstacles)
