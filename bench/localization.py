"""UGV localization benchmark: thesis Table 4.1, Fig. 4.4 and the per-frame rate.

    .venv/bin/python bench/localization.py [--quick] [--camera sim|interim] [--latency S] [--realism lab|ideal|field]

A UAV flies a straight lane along +y over one UGV at constant speed (thesis Fig. 4.1) with a
small attitude wobble. Every colour frame is stamped at capture and reaches the estimators after
the camera's delivery latency with jitter; the UAV pose history holds the UAV pose estimate
(the truth `sim.px4.est_lag_s` ago plus noise, 50 Hz). Both estimators get the very same
detections: `thesis` looks the UAV pose up at "latest" when the frame arrives, `default` at the
frame's capture stamp.

- Table 4.1: 10 runs (seeds 1..10) at 1.25 m and 0.10 m/s, random UGV pose and yaw.
- Yaw at 179, -179 and 180 deg.
- Fig. 4.4: heights 1.0, 1.5, 2.0, 2.5 m, six runs each (15 Hz frames to save time).
- Corner refinements compared against the projected truth.
- Rate: detection + pose + estimator update of one 1280x720 frame, one core.

`--camera sim` (default) renders with app/sim/camera.py over app/sim/world.py; `--camera
interim` with `pipeline.markers.render_markers` plus blur and noise (fast, no simulator).
Last line: one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.config import CameraConfig, Config, Px4Config, SimCameraConfig  # noqa: E402
from app.sim.realism import EstimateBias  # noqa: E402

from pipeline.frames import R_BODY_DOWNCAM, PoseBuffer, invert, pose2d, transform, wrap_angle  # noqa: E402
from pipeline.localization import LocalizationParams, NotLocalized, make_estimator  # noqa: E402
from pipeline.markers import (FrameDetections, MarkerDetector, camera_matrix, marker_object_points,  # noqa: E402
                              render_markers)

WIDTH, HEIGHT, HFOV_DEG, RATE_HZ = 1280, 720, 69.0, 30.0
UGV_TOP_M = 0.192
MARKER_ID = 3
# Colour optical centre in uav/base_link: the depth mount plus the D435i's 15 mm colour offset.
T_UAV_CAMERA = transform(R_BODY_DOWNCAM, np.array([0.05, 0.0, -0.06]) + R_BODY_DOWNCAM @ [-0.015, 0.0, 0.0])


CAMERA, PX4 = SimCameraConfig(), Px4Config()


@dataclass(frozen=True)
class Flight:
    """One lane over one UGV and the error sources the thesis names, from config.toml's
    defaults (sim.camera.color_*, sim.px4.est_*) so that this bench follows the simulator's calibration."""

    height_m: float = 1.25  # UAV above the floor
    speed_mps: float = 0.10
    latency_s: float = CAMERA.color_latency_s  # capture -> ground station, mean
    latency_jitter_s: float = CAMERA.color_latency_jitter_s
    pose_noise_m: float = PX4.est_pos_noise_m  # UAV pose estimate noise (mocap + EKF)
    pose_noise_deg: float = PX4.est_att_noise_deg
    pose_lag_s: float = PX4.est_lag_s  # EKF output lag behind the truth
    sway_deg: float = 1.0  # roll/pitch wobble of the flying UAV at 0.5 Hz (known to its estimate)
    yaw_wobble_deg: float = 2.0  # heading wobble of the yaw hold at `yaw_wobble_hz`
    yaw_wobble_hz: float = 0.2
    blur_px: float = CAMERA.color_blur_px
    read_noise: float = CAMERA.color_read_noise
    lateral_m: float = 0.15  # lane offset from the UGV, drawn in [-lateral, lateral]
    rate_hz: float = RATE_HZ  # colour frames
    realism: str = "lab"  # sim.world.realism: the estimate's drawn bias, and with --camera sim the camera's errors


class InterimCamera:
    """Markers rendered by homography over a textured floor, then blur, exposure and noise.

    The marker is mounted as the estimators assume: +x along the UGV's, centre
    `marker_offset_m` behind base_link."""

    name = "interim"

    def __init__(self, flight: Flight, params: LocalizationParams, ugv: np.ndarray, rng: np.random.Generator):
        self.K = camera_matrix(WIDTH, HEIGHT, HFOV_DEG)
        self.T_uav_camera = T_UAV_CAMERA
        self.flight, self.params, self.rng = flight, params, rng
        self.T_map_base = pose2d(*ugv)
        self.T_map_marker = self.T_map_base @ pose2d(-params.marker_offset_m, 0.0, 0.0, z=UGV_TOP_M + 0.003)
        floor = rng.normal(120, 12, (HEIGHT // 8, WIDTH // 8)).astype(np.float32)
        self.floor = cv2.resize(cv2.GaussianBlur(floor, (0, 0), 1.5), (WIDTH, HEIGHT)).astype(np.uint8)
        self._noise = rng.normal(0, 1, (HEIGHT + 64, WIDTH + 64)).astype(np.float32)

    def frame(self, stamp_s: float, T_map_uav: np.ndarray) -> tuple[np.ndarray, float]:
        """(image, delivery time) of a frame captured at `stamp_s` from the true UAV pose."""
        f = self.flight
        T_camera_marker = invert(T_map_uav @ self.T_uav_camera) @ self.T_map_marker
        img = render_markers(self.K, (WIDTH, HEIGHT), [(MARKER_ID, T_camera_marker)],
                             dictionary_name=self.params.dictionary, marker_size_m=self.params.marker_size_m,
                             background=self.floor)
        img = cv2.GaussianBlur(img, (0, 0), f.blur_px).astype(np.float32)
        img *= 0.9 * (1 + 0.04 * self.rng.normal())
        dy, dx = self.rng.integers(0, 64, 2)
        img += f.read_noise * self._noise[dy:dy + HEIGHT, dx:dx + WIDTH]
        delay = max(0.0, f.latency_s + f.latency_jitter_s * self.rng.normal())
        return np.clip(img, 0, 255).astype(np.uint8), stamp_s + delay


class SimCamera:
    """The simulator's colour camera (app/sim/camera.py) over its World with one UGV."""

    name = "sim"

    def __init__(self, flight: Flight, params: LocalizationParams, ugv: np.ndarray, rng: np.random.Generator):
        from app.sim.camera import ColorCamera
        from app.sim.realism import CameraErrors
        from app.sim.scenario import parse_scenario
        from app.sim.world import World

        scenario = parse_scenario({
            "scenario": {"name": "bench_localization", "seed": 1},
            "arena": {"size": [1.6, 3.0]},
            "ugv": [{"name": "robot_1", "marker_id": MARKER_ID,
                     "pose": [float(ugv[0]), float(ugv[1]), float(np.degrees(ugv[2]))]}],
        })
        sim = realism(flight.realism)
        noise_seed = int(rng.integers(1 << 30))
        errors = CameraErrors.drawn(sim.camera, noise_seed, ["robot_1"])  # its own streams of that seed
        self.world = World(scenario, marker_size_m=errors.marker_size_m)
        camera = replace(sim.camera, color_latency_s=flight.latency_s, color_latency_jitter_s=flight.latency_jitter_s)
        self.cam = ColorCamera(self.world, CameraConfig(), camera, dictionary=params.dictionary,
                               noise_seed=noise_seed, errors=errors)
        self.K, self.T_uav_camera, self.rng = self.cam.K, self.cam.T_uav_camera, rng
        self.T_map_base = self.world.T_map_base("robot_1")
        self.T_map_marker = self.world.T_map_marker("robot_1")

    def frame(self, stamp_s: float, T_map_uav: np.ndarray) -> tuple[np.ndarray | None, float]:
        try:
            f = self.cam.frame(stamp_s, T_map_uav, self.rng)
        except cv2.error:
            # ColorCamera._texture_markers remaps an empty pixel list when the robot is in view
            # but none of its board is (reported to the lead): count it as a frame without it.
            return None, stamp_s + self.cam.config.color_latency_s
        return f.image, f.delivered_s


def realism(name: str):
    """The [sim.*] sections of preset `name` (sim.world.realism)."""
    return Config().with_changes({"sim.world": {"realism": name}}).sim


def mount_offset(cam) -> float:
    """The marker_offset_m that matches the camera's world: UGV centre = marker + this along x."""
    T_base_marker = invert(cam.T_map_base) @ cam.T_map_marker
    return float(-T_base_marker[0, 3])


def run_pass(seed: int, flight: Flight, params: LocalizationParams, *, ugv_yaw_deg: float | None = None,
             camera: str = "interim", timing: list | None = None) -> dict:
    """One lane over one UGV; both estimators on the same detections. Errors per estimator."""
    rng = np.random.default_rng(seed)
    ugv = np.array([0.8 + rng.uniform(-0.05, 0.05), 1.5 + rng.uniform(-0.05, 0.05),
                    np.radians(rng.uniform(-180, 180) if ugv_yaw_deg is None else ugv_yaw_deg)])
    cam = (InterimCamera if camera == "interim" else SimCamera)(flight, params, ugv, rng)
    params = replace(params, marker_offset_m=mount_offset(cam))
    detector = MarkerDetector(params, cam.K, expected_ids=[MARKER_ID])
    ests = {name: make_estimator(replace(params, estimator=name), cam.T_uav_camera, [MARKER_ID])
            for name in ("thesis", "default")}

    x_lane = ugv[0] + rng.uniform(-flight.lateral_m, flight.lateral_m)
    half_view = (flight.height_m - UGV_TOP_M) * np.tan(np.radians(HFOV_DEG) / 2) + 0.15
    y0, y1 = ugv[1] - half_view, ugv[1] + half_view
    duration = (y1 - y0) / flight.speed_mps
    sway_phase = rng.uniform(0, 2 * np.pi, 3)

    def true_uav(t: float) -> np.ndarray:
        # Attitude wobble as a position controller and a yaw hold give: with the pose of the
        # frame's arrival instead of its capture, a turning camera swings the marker.
        rp = np.radians(flight.sway_deg) * np.sin(2 * np.pi * 0.5 * t + sway_phase[:2])
        yaw = np.radians(flight.yaw_wobble_deg) * np.sin(2 * np.pi * flight.yaw_wobble_hz * t + sway_phase[2])
        return transform(Rotation.from_euler("xyz", [rp[0], rp[1], yaw]),
                         (x_lane, y0 + flight.speed_mps * t, flight.height_m))

    frames = []
    marker = cam.T_map_marker[:3, 3]
    for k in range(int(duration * flight.rate_hz) + 1):
        stamp = k / flight.rate_hz
        T = true_uav(stamp)
        p = invert(T @ cam.T_uav_camera)[:3] @ np.append(marker, 1.0)
        u, v = (cam.K @ p)[:2] / p[2]
        if -100 < u < WIDTH + 100 and -100 < v < HEIGHT + 100:
            img, delivered = cam.frame(stamp, T)
        else:  # the marker is far outside the image: skip rendering a frame without it
            img, delivered = None, stamp + flight.latency_s
        frames.append((delivered, stamp, img))
    frames.sort(key=lambda f: f[0])  # handled in arrival order
    # The UAV pose estimate at 50 Hz: the truth `pose_lag_s` ago plus noise, stamped now.
    poses = PoseBuffer(max_age_s=1e9)
    # the estimate's constant bias of the preset, as app/sim/px4.py adds it (zero under "ideal")
    bias = EstimateBias.drawn(realism(flight.realism).px4, seed)
    for k in range(int((frames[-1][0] + 0.1) * 50) + 1):
        t = k * 0.02
        T = true_uav(t - flight.pose_lag_s)
        dR = Rotation.from_rotvec(rng.normal(0, np.radians(flight.pose_noise_deg), 3))
        poses.insert(t, transform(Rotation.from_matrix(T[:3, :3] @ bias.R_body) * dR,
                                  T[:3, 3] + bias.position_m + rng.normal(0, flight.pose_noise_m, 3)))
    for delivered, stamp, img in frames:
        t0 = time.perf_counter()
        dets = detector.detect(img) if img is not None else FrameDetections()
        for e in ests.values():
            e.add(dets, stamp_s=stamp, now_s=delivered, poses=poses)
        if timing is not None:
            timing.append(time.perf_counter() - t0)
    Tb = cam.T_map_base
    truth = np.array([Tb[0, 3], Tb[1, 3], np.arctan2(Tb[1, 0], Tb[0, 0])])
    out = {"ugv": truth.tolist()}
    for name, e in ests.items():
        try:
            r = e.result(MARKER_ID)
        except NotLocalized as exc:
            out[name] = {"pos_m": float("nan"), "yaw_deg": float("nan"), "readings": 0, "why": exc.reason}
            continue
        out[name] = {"pos_m": float(np.hypot(r.x - truth[0], r.y - truth[1])),
                     "yaw_deg": float(abs(np.degrees(wrap_angle(r.yaw - truth[2])))),
                     "readings": r.readings}
    return out


def _stats(v) -> dict:
    v = np.asarray(v, dtype=float)
    return {"mean": float(np.nanmean(v)), "max": float(np.nanmax(v)), "min": float(np.nanmin(v)),
            "sd": float(np.nanstd(v)), "failed": int(np.isnan(v).sum())}


def _camera(camera: str, params: LocalizationParams, seed: int, ugv=(0.8, 1.5, 0.4)):
    cls = InterimCamera if camera == "interim" else SimCamera
    return cls(Flight(), params, np.array(ugv), np.random.default_rng(seed))


def rate(params: LocalizationParams, n: int, camera: str) -> dict:
    """Frames/s of detection + pose + default update of 1280x720 frames, with and without a marker."""
    cam = _camera(camera, params, 0)
    detector = MarkerDetector(params, cam.K, expected_ids=[MARKER_ID])
    est = make_estimator(params, cam.T_uav_camera, [MARKER_ID])
    poses = PoseBuffer(max_age_s=1e9)
    for k in range(2000):
        poses.insert(k * 0.02, pose2d(0.8, 1.0 + 0.002 * k, 0.0, z=1.25))
    imgs = [cam.frame(0.0, pose2d(0.8 + 0.01 * k, 1.2 + 0.02 * k, 0.0, z=1.25))[0] for k in range(30)]
    empty = cam.frame(0.0, pose2d(0.8, 2.9, 0.0, z=1.25))[0]
    out = {}
    for label, frames in (("one_marker", imgs), ("no_marker", [empty])):
        dts, cpu = [], []
        for k in range(n):
            t0, c0 = time.perf_counter(), time.process_time()
            d = detector.detect(frames[k % len(frames)])
            est.add(d, stamp_s=1.0 + 0.01 * k, now_s=1.2 + 0.01 * k, poses=poses)
            dts.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        # CPU time of this single-threaded process: the machine is shared, wall time is not ours.
        out[label + "_hz"] = n / float(np.sum(cpu))
        out[label + "_wall_hz"] = 1.0 / float(np.median(dts))
        out[label + "_wall_p95_ms"] = 1000 * float(np.percentile(dts, 95))
    return out


def refinement(params: LocalizationParams, camera: str, n: int) -> dict:
    """Corner error [px] against the projected truth and time per frame [ms], per refinement."""
    out = {}
    for method, scale in (("edges", 0.5), ("subpix", 0.5), ("contour", 1.0), ("none", 1.0), ("apriltag", 1.0)):
        p = replace(params, corner_refinement=method, detect_scale=scale, min_ambiguity_ratio=1.0)
        rng = np.random.default_rng(5)
        cam = _camera(camera, p, 5)
        det = MarkerDetector(p, cam.K)
        errs, dts = [], []
        for k in range(n if method != "apriltag" else max(3, n // 5)):
            T_uav = pose2d(0.8 + rng.uniform(-0.3, 0.3), 1.5 + rng.uniform(-0.5, 0.5), 0.0, z=1.25)
            img, _ = cam.frame(0.0, T_uav)
            T_cm = invert(T_uav @ cam.T_uav_camera) @ cam.T_map_marker
            uv = (marker_object_points(p.marker_size_m) @ T_cm[:3, :3].T + T_cm[:3, 3]) @ cam.K.T
            uv = uv[:, :2] / uv[:, 2:]
            t0 = time.perf_counter()
            fd = det.detect(img)
            dts.append(time.perf_counter() - t0)
            errs += [float(np.linalg.norm(d.corners - uv, axis=1).mean()) for d in fd.detections]
        out[method] = {"corner_px": float(np.mean(errs)) if errs else float("nan"),
                       "ms": 1000 * float(np.median(dts)), "detected": len(errs)}
    return out


def _row(r: dict) -> str:
    th, de = r["thesis"], r["default"]
    return (f"{np.degrees(r['ugv'][2]):>8.1f} | {100 * th['pos_m']:>9.2f} {th['yaw_deg']:>5.2f} {th['readings']:>4} | "
            f"{100 * de['pos_m']:>10.2f} {de['yaw_deg']:>5.2f} {de['readings']:>4}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer runs and frames (under a minute)")
    ap.add_argument("--camera", choices=("interim", "sim"), default="sim",
                    help="sim: app/sim/camera.py (default); interim: pipeline.markers.render_markers")
    ap.add_argument("--latency", type=float, default=None,
                    help=f"colour frame delivery latency [s] (default: sim.camera.color_latency_s, {CAMERA.color_latency_s})")
    ap.add_argument("--realism", choices=("ideal", "lab", "field"), default="lab",
                    help="sim.world.realism of the simulated camera and UAV estimate (--camera sim; default lab, "
                         "ideal for the thesis-calibrated world)")
    args = ap.parse_args()
    cv2.setNumThreads(1)  # "on one core"
    params = LocalizationParams()
    base = replace(Flight() if args.latency is None else Flight(latency_s=args.latency), realism=args.realism)
    quick = args.quick
    n_runs = 2 if quick else 10
    table_flight = replace(base, rate_hz=10.0) if quick else base
    side_flight = replace(base, rate_hz=10.0 if quick else 15.0)

    probe = _camera(args.camera, params, 0)
    print(f"camera {args.camera}; latency {base.latency_s:.2f} +- {base.latency_jitter_s:.2f} s; "
          f"marker mounted at base_link x = {-mount_offset(probe):+.3f} m, +x along the UGV's "
          f"(estimators use marker_offset_m = {mount_offset(probe):+.3f})")

    table = {"thesis": {"pos": [], "yaw": []}, "default": {"pos": [], "yaw": []}}
    timing: list[float] = []
    print(f"\nTable 4.1: {n_runs} runs (seeds 1..{n_runs}), 1.25 m, 0.10 m/s, {table_flight.rate_hz:.0f} Hz")
    print(f"{'seed':>4} {'yaw_true':>8} | {'thesis cm':>9} {'deg':>5} {'n':>4} | "
          f"{'default cm':>10} {'deg':>5} {'n':>4}")
    for seed in range(1, n_runs + 1):
        r = run_pass(seed, table_flight, params, camera=args.camera, timing=timing)
        for name in table:
            table[name]["pos"].append(r[name]["pos_m"])
            table[name]["yaw"].append(r[name]["yaw_deg"])
        print(f"{seed:>4} {_row(r)}")
    summary = {}
    for name, v in table.items():
        p, y = _stats(v["pos"]), _stats(v["yaw"])
        summary[name] = {"pos": p, "yaw": y}
        print(f"{name:>8}: position mean {100 * p['mean']:.2f} cm, max {100 * p['max']:.2f}, min {100 * p['min']:.2f}, "
              f"sd {100 * p['sd']:.2f}; yaw mean {y['mean']:.2f} deg, max {y['max']:.2f}, sd {y['sd']:.2f}"
              f"{'; FAILED ' + str(p['failed']) if p['failed'] else ''}")
    print("  thesis (real robots): position mean 4.01 cm, max 5.45, min 1.37, sd 1.96; yaw mean 1.72 deg, max 3.07")

    yaw_cases = {}
    print("\nYaw near +-180 deg (seed 1):")
    for yaw in ((180.0,) if quick else (179.0, -179.0, 180.0)):
        r = run_pass(1, side_flight, params, ugv_yaw_deg=yaw, camera=args.camera)
        yaw_cases[str(yaw)] = {n: r[n]["yaw_deg"] for n in ("thesis", "default")}
        print(f"  true yaw {yaw:7.1f}: thesis yaw error {r['thesis']['yaw_deg']:7.2f} deg, "
              f"default {r['default']['yaw_deg']:5.2f} deg")

    heights = (2.5,) if quick else (1.0, 1.5, 2.0, 2.5)
    per_height = 1 if quick else 6
    fig = {}
    print(f"\nFig. 4.4: position error [cm] vs height, {per_height} runs each (seeds 100..), "
          f"{side_flight.rate_hz:.0f} Hz")
    for h in heights:
        errs = {"thesis": [], "default": []}
        for seed in range(100, 100 + per_height):
            r = run_pass(seed, replace(side_flight, height_m=h), params, camera=args.camera)
            for name in errs:
                errs[name].append(r[name]["pos_m"])
        fig[f"{h:.1f}"] = {name: _stats(v) | {"median": float(np.nanmedian(v))} for name, v in errs.items()}
        th, de = (100 * np.asarray(errs[n]) for n in ("thesis", "default"))
        print(f"  {h:.1f} m: thesis median {np.nanmedian(th):5.2f} max {np.nanmax(th):5.2f} | "
              f"default median {np.nanmedian(de):5.2f} max {np.nanmax(de):5.2f}")

    refine = refinement(params, args.camera, 4 if quick else 25)
    print("\nCorner refinement at 1.25 m (mean corner error against the truth, median time per frame):")
    for m, v in refine.items():
        print(f"  {m:9s} {v['corner_px']:6.3f} px  {v['ms']:7.2f} ms  ({v['detected']} detections)")

    speed = rate(params, 100 if quick else 600, args.camera)
    print(f"\nRate (one core, 1280x720, detection + pose + update; CPU time): one marker "
          f"{speed['one_marker_hz']:.0f} Hz, no marker {speed['no_marker_hz']:.0f} Hz; wall clock on this shared "
          f"machine: median {speed['one_marker_wall_hz']:.0f} Hz (p95 {speed['one_marker_wall_p95_ms']:.2f} ms), "
          f"in the flights {1.0 / np.median(timing):.0f} Hz")

    th, de = summary["thesis"], summary["default"]
    top = f"{max(heights):.1f}"
    figures = {
        "thesis_mean_cm": 100 * th["pos"]["mean"], "thesis_max_cm": 100 * th["pos"]["max"],
        "thesis_min_cm": 100 * th["pos"]["min"], "thesis_sd_cm": 100 * th["pos"]["sd"],
        "thesis_yaw_mean_deg": th["yaw"]["mean"], "thesis_yaw_max_deg": th["yaw"]["max"],
        "default_mean_cm": 100 * de["pos"]["mean"], "default_max_cm": 100 * de["pos"]["max"],
        "default_min_cm": 100 * de["pos"]["min"], "default_sd_cm": 100 * de["pos"]["sd"],
        "default_yaw_mean_deg": de["yaw"]["mean"], "default_yaw_max_deg": de["yaw"]["max"],
        "ratio_default_over_thesis": de["pos"]["mean"] / th["pos"]["mean"],
        "failed_runs": th["pos"]["failed"] + de["pos"]["failed"],
        "default_max_cm_at_2_5m": 100 * fig[top]["default"]["max"],
        "thesis_median_cm_by_height": {h: 100 * fig[h]["thesis"]["median"] for h in fig},
        "default_median_cm_by_height": {h: 100 * fig[h]["default"]["median"] for h in fig},
        "yaw_error_deg_near_180": yaw_cases,
        "corner_px": {m: v["corner_px"] for m, v in refine.items()},
        "rate_hz": speed["one_marker_hz"], "rate_no_marker_hz": speed["no_marker_hz"],
        "rate_wall_hz": speed["one_marker_wall_hz"],
        "camera": args.camera, "realism": args.realism, "latency_s": base.latency_s, "runs": n_runs, "quick": quick,
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
