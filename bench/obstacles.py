"""Obstacle detection benchmark: thesis Fig. 6.2, Table 6.1, the plane-threshold sweep, Table 6.2.

    .venv/bin/python bench/obstacles.py [--quick] [--realism lab|ideal|field]

The simulator's depth camera (app/sim/camera.py) renders each frame once from the true UAV pose;
every pipeline under test gets the very same frame, in the same run. Frames are stamped at
capture and delivered ~0.25 s later (the camera's latency model); the UAV pose buffer holds the
PX4 estimate (truth 20 ms late plus 2 mm / 0.2 deg noise, app/sim/px4.py's model) at 50 Hz while
the UAV flies a lane at 0.10 m/s, 1.25 m, with a 1 deg attitude sway. `thesis` looks the pose up
at delivery ("latest"), `default` at the capture stamp. UGV estimates are the truth plus 1.5 cm.

- Fig. 6.2: scenario `twenty_boxes` (5 x 5 cm boxes, 1 to 20 cm): a box counts as detected when
  the store holds a cluster on it 1 s after the box came wholly into view; false detections in
  the final store (DESIGN section 6 definitions, `pipeline.obstacle_map.evaluate`). Also
  `thesis/early`: the thesis with Open3D's default RANSAC early stop instead of all 100
  iterations (which Open3D the thesis ran is not known; >= 0.16 stops early). The full run
  repeats the 2 cm flight over 5 noise and RANSAC seeds.
- Sweep: the same flight with plane thresholds 1, 1.5 and 2 cm, both modes.
- Table 6.1: 15 trials, one object each (boxes and cylinders, 5 to 20 cm wide, 3 to 15 cm tall,
  any yaw) under one pass of 10 frames; centre error of the store's cluster.
- Holes and uneven floor: scenarios `holes` and `uneven_floor` (default with floor = uneven too).
- Table 6.2: segmentation + fusion time per 848x480 frame on one core (threads pinned to 1).

The world's calibration errors are those of `sim.world.realism` (default "lab", as every bench;
"ideal" for the thesis-calibrated world): the camera's mount and intrinsics errors and the
estimate's bias, drawn from each flight's seed (app/sim/realism.py). Nothing here calibrates them
away (the mission's self-calibration needs a survey: bench/error_budget.py).

Frames are offered at 10 Hz (4 Hz with --quick; half that for holes and uneven floor) rather than
the camera's 30 Hz to keep the run short; that is conservative for `default`, whose store needs
three hits to mark a column (at 4 Hz a box half-seen per frame may need more than 1 s).
Last line: one JSON object with the figures.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"  # one core, set before numpy and Open3D load their thread pools

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.config import CameraConfig, Config, Px4Config, SimConfig  # noqa: E402
from app.sim.camera import DepthCamera  # noqa: E402
from app.sim.realism import CameraErrors, EstimateBias  # noqa: E402
from app.sim.scenario import Scenario, load_scenario, parse_scenario  # noqa: E402
from app.sim.world import World  # noqa: E402
from pipeline.frames import PoseBuffer, invert, transform  # noqa: E402
from app.site import UGV_RADIUS_M  # noqa: E402
from pipeline.evaluation import (TruthObstacle, arena_walls, distance_to_polygon, distance_to_segments,  # noqa: E402
                                 evaluate)
from pipeline.obstacle_map import ObstacleMapper  # noqa: E402
from pipeline.obstacles import DepthFrame, ObstacleParams, UgvFootprint  # noqa: E402

HEIGHT_M, SPEED_MPS, SWAY_DEG, SWAY_HZ = 1.25, 0.10, 1.0, 0.3
UGV_ERROR_M = 0.015


@dataclass(frozen=True)
class Lane:
    start: tuple[float, float]
    end: tuple[float, float]

    @property
    def duration_s(self) -> float:
        return math.dist(self.start, self.end) / SPEED_MPS

    def truth(self, t: float) -> np.ndarray:
        """True T_map_uav at t [s]: constant speed along the lane, yaw along it, a slow sway."""
        a = min(max(t / self.duration_s, 0.0), 1.0)
        x = self.start[0] + a * (self.end[0] - self.start[0])
        y = self.start[1] + a * (self.end[1] - self.start[1])
        yaw = math.atan2(self.end[1] - self.start[1], self.end[0] - self.start[0])
        sway = math.radians(SWAY_DEG)
        roll = sway * math.sin(2 * math.pi * SWAY_HZ * t)
        pitch = sway * math.sin(2 * math.pi * SWAY_HZ * 0.7 * t + 1.0)
        return transform(Rotation.from_euler("ZYX", (yaw, pitch, roll)), (x, y, HEIGHT_M))


def pose_estimates(lane: Lane, rng: np.random.Generator, cfg: Px4Config = Px4Config(),
                   bias: EstimateBias | None = None) -> PoseBuffer:
    """The PX4 estimate stream the ground station records: truth `est_lag_s` late plus noise and
    the run's `bias` (app/sim/px4.py's model)."""
    buf = PoseBuffer(max_age_s=1e9)
    dp, dR = (np.zeros(3), np.eye(3)) if bias is None else (bias.position_m, bias.R_body)
    for t in np.arange(0.0, lane.duration_s + 1.0, 1.0 / cfg.telemetry_rate_hz):
        T = lane.truth(t - cfg.est_lag_s)
        noise = Rotation.from_rotvec(rng.normal(0.0, math.radians(cfg.est_att_noise_deg), 3)).as_matrix()
        buf.insert(float(t), transform(T[:3, :3] @ dR @ noise, T[:3, 3] + dp + rng.normal(0.0, cfg.est_pos_noise_m, 3)))
    return buf


def world_errors(name: str) -> SimConfig:
    """The [sim.*] sections of `sim.world.realism = name`."""
    return Config().with_changes({"sim.world": {"realism": name}}).sim


SIM = world_errors("lab")  # the flights' world (main's --realism)


def truth_of(scenario: Scenario) -> list[TruthObstacle]:
    return [TruthObstacle(o.center, np.array(o.footprint()), o.height, o.kind) for o in scenario.obstacles]


def in_view(cam: DepthCamera, T_map_uav: np.ndarray, scenario: Scenario) -> np.ndarray:
    """(n_obstacles,) whether each obstacle's footprint, at floor and top height, is wholly in the image."""
    T_cam_map = invert(cam.T_map_camera(T_map_uav))
    out = []
    for o in scenario.obstacles:
        c = np.array(o.footprint())
        pts = np.concatenate([np.c_[c, np.zeros(4)], np.c_[c, np.full(4, max(o.height, 0.0))]])
        uv, z = cam.rays.project(T_cam_map, pts)
        out.append(bool((z > 0).all() and (uv >= 0).all() and (uv[:, 0] <= cam.width - 1).all()
                        and (uv[:, 1] <= cam.height - 1).all()))
    return np.array(out, dtype=bool)


@dataclass
class RunResult:
    within_1s: dict[str, np.ndarray]  # per mapper: detected 1 s after entering view, per obstacle
    timed: np.ndarray  # per obstacle: whether its second in view ended before the flight did
    final: dict  # per mapper: ObstacleEvaluation of the final store
    spurious_m2: dict[str, float]  # per mapper: store area away from everything true
    seg_s: dict[str, list[float]]  # per mapper: segmentation time per frame [s]
    stages: dict[str, dict[str, list[float]]]  # per mapper: per stage [s]
    total_s: dict[str, list[float]]  # per mapper: segmentation + fusion per frame [s]
    frame_centres: dict[str, list[list]]  # per mapper, per obstacle: centres of its per-frame clusters
    frames: int


def fly(scenario: Scenario, lanes: list[Lane], mappers: dict[str, ObstacleMapper], *, rate_hz: float,
        seed: int, within_s: float | None = 1.0, per_frame: bool = False) -> RunResult:
    """Fly `lanes` over the scenario's world, every frame to every mapper; see the module docstring.

    per_frame: also record, per obstacle, the centre of the frame's cluster on it (thesis Table
    6.1's protocol averages those)."""
    rng = np.random.default_rng(seed)
    world = World(scenario)
    cam = DepthCamera(world, CameraConfig(), SIM.camera, noise_seed=seed, errors=CameraErrors.drawn(SIM.camera, seed, []))
    bias = EstimateBias.drawn(SIM.px4, seed)
    truth = truth_of(scenario)
    walls = arena_walls(scenario.arena.size, scenario.arena.walls)
    ugv_true = [u.pose[:2] for u in scenario.ugvs]
    ugvs = []
    for u in scenario.ugvs:
        a = rng.uniform(0, 2 * math.pi)
        ugvs.append(UgvFootprint(u.name, u.pose[0] + UGV_ERROR_M * math.cos(a), u.pose[1] + UGV_ERROR_M * math.sin(a)))
    n = len(truth)
    within = {name: np.zeros(n, dtype=bool) for name in mappers}
    pending = np.ones(n, dtype=bool)
    t_in = np.full(n, np.nan)
    seg = {name: [] for name in mappers}
    tot = {name: [] for name in mappers}
    stages: dict[str, dict[str, list[float]]] = {name: {} for name in mappers}
    centres: dict[str, list[list]] = {name: [[] for _ in truth] for name in mappers}
    frames = 0
    for lane in lanes:
        poses = pose_estimates(lane, rng, SIM.px4, bias)
        for t in np.arange(0.5, lane.duration_s, 1.0 / rate_hz):
            T_true = lane.truth(t)
            f = cam.frame(float(t), T_true, rng)
            frame = DepthFrame(f.depth, f.K, f.T_uav_camera, f.stamp_s)
            frames += 1
            for name, m in mappers.items():
                t0 = time.perf_counter()
                res = m.process(frame, poses, now_s=f.delivered_s, ugvs=ugvs)
                tot[name].append(time.perf_counter() - t0)
                seg[name].append(res.timings["total"])
                for k, v in res.timings.items():
                    stages[name].setdefault(k, []).append(v)
                if per_frame:
                    ev = evaluate(res.clusters, truth, walls, ugv_true)
                    for j, tr in enumerate(ev.truth):
                        if tr.detected:
                            centres[name][j].append(tr.center)
            if within_s is None:
                continue
            vis = in_view(cam, T_true, scenario)
            t_in[np.isnan(t_in) & vis] = t
            due = pending & ~np.isnan(t_in) & (t >= t_in + within_s)
            if due.any():
                for name, m in mappers.items():
                    ev = evaluate(m.clusters(), truth, walls, ugv_true)
                    within[name][due] = [ev.truth[j].detected for j in np.flatnonzero(due)]
                pending &= ~due
    final = {name: evaluate(m.clusters(), truth, walls, ugv_true) for name, m in mappers.items()}
    spurious = {name: spurious_area_m2(m.cloud(), scenario) for name, m in mappers.items()}
    return RunResult(within, ~pending, final, spurious, seg, stages, tot, centres, frames)


def spurious_area_m2(cloud: np.ndarray, scenario: Scenario, res: float = 0.01) -> float:
    """Area [m^2] of the store's cloud, on a `res` grid, farther than 0.05 m from every true
    obstacle, hole, wall and UGV: a cluster count cannot show a store flooded by one big
    cluster that also touches a true obstacle."""
    if len(cloud) == 0:
        return 0.0
    cells = np.unique(np.floor(cloud[:, :2] / res).astype(np.int64), axis=0)
    xy = (cells + 0.5) * res
    d = np.full(len(xy), np.inf)
    for o in scenario.obstacles:
        d = np.minimum(d, distance_to_polygon(xy, np.array(o.footprint())))
    walls = arena_walls(scenario.arena.size, scenario.arena.walls)
    d = np.minimum(d, distance_to_segments(xy, walls[:, 0], walls[:, 1]))
    for u in scenario.ugvs:
        d = np.minimum(d, np.hypot(xy[:, 0] - u.pose[0], xy[:, 1] - u.pose[1]) - UGV_RADIUS_M)
    return float(np.sum(d > 0.05) * res * res)


def mappers_for(thresholds: list[float], *, floors: tuple[str, ...] = ("auto",)) -> dict[str, ObstacleMapper]:
    """thesis and default mappers per plane threshold; `default` is floor = auto, others are tagged."""
    out = {}
    for thr in thresholds:
        out[f"thesis@{thr * 100:g}cm"] = ObstacleMapper(ObstacleParams(mode="thesis", plane_threshold_m=thr))
        for fl in floors:
            tag = "" if fl == "auto" else f"/{fl}"
            out[f"default{tag}@{thr * 100:g}cm"] = ObstacleMapper(
                ObstacleParams(mode="default", plane_threshold_m=thr, floor=fl))
    return out


def trial_scenario(i: int, rng: np.random.Generator) -> tuple[Scenario, Lane]:
    kind = ("box", "cylinder")[i % 2]
    w = float(rng.uniform(0.05, 0.20))
    d = w if kind == "cylinder" else float(rng.uniform(0.05, 0.20))
    h = float(rng.uniform(0.03, 0.15))
    c = [float(rng.uniform(0.8, 1.6)), float(rng.uniform(0.8, 1.6))]
    sc = parse_scenario({
        "scenario": {"name": f"trial_{i}", "seed": i},
        "arena": {"size": [2.4, 2.4]},
        "ugv": [{"name": "robot_1", "marker_id": 1, "pose": [2.1, 0.3, 0.0]}],
        "obstacle": [{"kind": kind, "center": c, "size": [w, d, h], "yaw_deg": float(rng.uniform(0, 180))}],
    })
    off = float(rng.uniform(-0.3, 0.3))
    return sc, Lane((c[0] - 0.5, c[1] + off), (c[0] + 0.5, c[1] + off))


def table_6_1(n_trials: int, frames_per_trial: int) -> dict[str, list[float]]:
    """Centre errors [m] per trial: of the final store's cluster (DESIGN section 6), and of the
    mean of the per-frame cluster centres (the thesis's own protocol); NaN when not detected."""
    rng = np.random.default_rng(61)
    errors: dict[str, list[float]] = {}
    for i in range(n_trials):
        sc, lane = trial_scenario(i, rng)
        mappers = {"thesis": ObstacleMapper(ObstacleParams(mode="thesis")), "default": ObstacleMapper(ObstacleParams())}
        r = fly(sc, [lane], mappers, rate_hz=frames_per_trial / (lane.duration_s - 0.5), seed=100 + i,
                within_s=None, per_frame=True)
        true_c = np.asarray(sc.obstacles[0].center)
        for name in mappers:
            e = r.final[name].truth[0].center_error_m
            errors.setdefault(f"{name} (store)", []).append(float("nan") if e is None else e)
            c = r.frame_centres[name][0]
            errors.setdefault(f"{name} (frame mean)", []).append(
                float(np.hypot(*(np.mean(c, axis=0) - true_c))) if c else float("nan"))
    return errors


def stage_costs(repeat: int) -> dict[str, float]:
    """Median ms, on one frame, of Open3D's voxel filter against default's numpy column grid,
    and of Open3D's DBSCAN against scikit-learn's weighted one on the candidate columns."""
    from sklearn.cluster import DBSCAN

    from pipeline.obstacles import _cloud, deproject, depth_to_metres, segment_default

    sc = load_scenario("twenty_boxes")
    world = World(sc)
    cam = DepthCamera(world, CameraConfig(), noise_seed=1)
    lane = Lane((0.2, 1.4), (3.2, 1.4))
    rng = np.random.default_rng(5)
    poses = pose_estimates(lane, rng)
    f = cam.frame(15.0, lane.truth(15.0), rng)
    T = poses.at(15.0) @ f.T_uav_camera
    pts = deproject(depth_to_metres(f.depth), f.K) @ T[:3, :3].T + T[:3, 3]
    frame = DepthFrame(f.depth, f.K, f.T_uav_camera, 15.0)
    res = segment_default(frame, poses)
    cand = np.concatenate([res.points[:, :2], np.zeros((len(res.points), 1))], axis=1)

    def ms(fn) -> float:
        ts = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return 1e3 * float(np.median(ts))

    def default_grid() -> float:
        t = segment_default(frame, poses).timings
        return t["deproject"] + t["grid"]

    return {"o3d voxel_down_sample (all pixels)": ms(lambda: _cloud(pts).voxel_down_sample(0.01)),
            "default: block mean, deproject, column grid": 1e3 * float(np.median(
                [default_grid() for _ in range(repeat)])),
            "o3d cluster_dbscan (candidate columns)": ms(lambda: _cloud(cand).cluster_dbscan(0.03, 1)),
            "sklearn DBSCAN weighted (same)": ms(lambda: DBSCAN(eps=0.03, min_samples=10).fit(
                cand, sample_weight=res.weights))}


def fig62_seeds(sc: Scenario, lane: Lane, rate: float, out: dict, n_seeds: int = 5) -> None:
    """Fig. 6.2 over `n_seeds` noise and RANSAC seeds, 2 cm plane: whether a box at the
    threshold shows up within 1 s is a matter of a few frames, so one flight is one draw."""
    heights = [round(o.height * 100) for o in sc.obstacles]
    rows: dict[str, list[tuple[int, int, list[int]]]] = {}
    print(f"\nFig. 6.2 over {n_seeds} seeds (noise and RANSAC), 2 cm plane")
    for seed in range(1, n_seeds + 1):
        o3d.utility.random.seed(seed)
        r = fly(sc, [lane], mappers_for([0.02]), rate_hz=rate, seed=seed)
        for name, found in r.within_1s.items():
            missed = [h for h, d in zip(heights, found) if not d]
            rows.setdefault(name, []).append((int(found.sum()), r.final[name].false_detections, missed))
            print(f"  seed {seed} {name:<12} found {int(found.sum()):>2} false {r.final[name].false_detections:>2}  "
                  f"missed {missed or '-'}")
    for name, rr in rows.items():
        key = name.split("@")[0]
        out[f"fig62_seeds_{key}_found_median"] = float(np.median([f for f, _, _ in rr]))
        out[f"fig62_seeds_{key}_false_max"] = max(x for _, x, _ in rr)
        out[f"fig62_seeds_{key}_missed_2cm"] = sum(2 in m for _, _, m in rr)
        print(f"  {name:<12} found median {out[f'fig62_seeds_{key}_found_median']:g}, false max "
              f"{out[f'fig62_seeds_{key}_false_max']}, 2 cm missed in {out[f'fig62_seeds_{key}_missed_2cm']} of {len(rr)}")


def stats_cm(v: list[float]) -> str:
    a = np.asarray(v, float) * 100
    ok = a[np.isfinite(a)]
    miss = int(np.sum(~np.isfinite(a)))
    if not len(ok):
        return "no detection"
    return f"mean {ok.mean():.2f}  min {ok.min():.2f}  max {ok.max():.2f}  sd {ok.std():.2f}" + \
        (f"  ({miss} missed)" if miss else "")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames and trials (under a minute)")
    ap.add_argument("--realism", choices=("ideal", "lab", "field"), default="lab",
                    help="sim.world.realism of the camera and the UAV estimate (default lab)")
    args = ap.parse_args()
    global SIM
    SIM = world_errors(args.realism)
    cv2.setNumThreads(1)
    o3d.utility.random.seed(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    rate = 4.0 if args.quick else 10.0
    thresholds = [0.02] if args.quick else [0.01, 0.015, 0.02]
    out: dict = {}

    # Fig. 6.2 and the sweep: one lane along x between the two rows of boxes, until the last
    # box has been wholly in view (the image spans +-0.7 m along the lane) for over 1 s
    sc = load_scenario("twenty_boxes")
    lane = Lane((0.2, 1.4), (3.2, 1.4))
    mappers = mappers_for(thresholds)
    # the thesis with Open3D's default RANSAC early stop (pipeline.obstacles.segment_thesis)
    mappers["thesis/early@2cm"] = ObstacleMapper(ObstacleParams(mode="thesis", ransac_probability=0.99999999))
    r = fly(sc, [lane], mappers, rate_hz=rate, seed=sc.seed)
    heights = [o.height for o in sc.obstacles]
    print(f"Fig. 6.2: twenty_boxes, {r.frames} frames at {rate:g} Hz, detected within 1 s in view")
    print(f"{'pipeline':<18} {'found':>5} {'false':>5} {'spurious m2':>11}  missed heights [cm]")
    for name in r.within_1s:
        found = r.within_1s[name]
        missed = [f"{h * 100:g}" + ("" if ok else "(not 1 s in view)")
                  for h, d, ok in zip(heights, found, r.timed) if not d]
        print(f"{name:<18} {int(found.sum()):>5} {r.final[name].false_detections:>5} {r.spurious_m2[name]:>11.4f}  "
              f"{' '.join(missed) or '-'}")
        out[f"fig62_{name}_found"] = int(found.sum())
        out[f"fig62_{name}_false"] = r.final[name].false_detections
        out[f"fig62_{name}_spurious_m2"] = round(r.spurious_m2[name], 4)
    th, de = "thesis@2cm", "default@2cm"
    out["thesis_found"], out["default_found"] = int(r.within_1s[th].sum()), int(r.within_1s[de].sum())
    out["thesis_false"], out["default_false"] = r.final[th].false_detections, r.final[de].false_detections
    if not args.quick:
        fig62_seeds(sc, lane, rate, out)

    # Table 6.2 from the same frames
    print("\nTable 6.2: processing per 848x480 frame, one core (segmentation + fusion)")
    print(f"{'pipeline':<18} {'Hz':>7} {'median s':>9} {'max s':>7} {'segment Hz':>10}")
    for name in (th, "thesis/early@2cm", de):
        tot, seg = np.asarray(r.total_s[name]), np.asarray(r.seg_s[name])
        print(f"{name:<18} {1 / np.median(tot):7.1f} {np.median(tot):9.4f} {tot.max():7.3f} {1 / np.median(seg):10.1f}")
    thesis_hz, default_hz = 1 / np.median(r.total_s[th]), 1 / np.median(r.total_s[de])
    out.update(thesis_hz=round(thesis_hz, 1), default_hz=round(default_hz, 1), ratio=round(default_hz / thesis_hz, 1),
               thesis_early_stop_hz=round(1 / np.median(r.total_s["thesis/early@2cm"]), 1),
               thesis_segment_hz=round(1 / np.median(r.seg_s[th]), 1),
               default_segment_hz=round(1 / np.median(r.seg_s[de]), 1))

    print("\nStage costs on one frame [ms, median]")
    for k, v in stage_costs(5 if args.quick else 20).items():
        print(f"  {k:<42} {v:8.2f}")
    for name in (th, de):
        stages = {k: 1e3 * float(np.median(v)) for k, v in r.stages[name].items()}
        print(f"  {name} stages: " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()))

    # Table 6.1
    n_trials, per = (4, 5) if args.quick else (15, 10)
    errs = table_6_1(n_trials, per)
    print(f"\nTable 6.1: centre error [cm], {n_trials} trials, {per} frames each")
    for name, v in errs.items():
        print(f"{name:<22} {stats_cm(v)}")
        a = np.asarray(v) * 100
        key = name.replace(" (store)", "").replace(" (frame mean)", "_frame_mean")
        out[f"{key}_center_error_cm"] = round(float(np.nanmean(a)), 2) if np.isfinite(a).any() else None

    # holes and uneven floor
    for scen in ("uneven_floor",) if args.quick else ("holes", "uneven_floor"):
        s = load_scenario(scen)
        ms = mappers_for([0.02], floors=("auto", "flat", "uneven") if s.arena.terrain == "uneven" else ("auto",))
        y = s.arena.size[1] / 2
        rr = fly(s, [Lane((0.3, y), (s.arena.size[0] - 0.3, y))], ms, rate_hz=rate / 2, seed=s.seed, within_s=None)
        print(f"\n{scen}: {rr.frames} frames, final store")
        print(f"{'pipeline':<18} {'found':>5}/{len(s.obstacles):<3} {'false':>5} {'spurious m2':>11} "
              f"{'centre err cm':>14}  missed")
        for name, ev in rr.final.items():
            missed = [f"{t.kind}{abs(t.height_m) * 100:g}" for t in ev.truth if not t.detected]
            err = "-" if ev.mean_center_error_m is None else f"{ev.mean_center_error_m * 100:.2f}"
            print(f"{name:<18} {ev.detected_count:>5}/{len(s.obstacles):<3} {ev.false_detections:>5} "
                  f"{rr.spurious_m2[name]:>11.4f} {err:>14}  {' '.join(missed) or '-'}")
            key = f"{scen}_{name.split('@')[0].replace('/', '_')}"
            out[f"{key}_found"], out[f"{key}_false"] = ev.detected_count, ev.false_detections
            out[f"{key}_spurious_m2"] = round(rr.spurious_m2[name], 4)
    out["realism"] = args.realism
    print(json.dumps(out))


if __name__ == "__main__":
    main()
