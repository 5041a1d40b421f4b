"""The pose fusion against the simulator's truth: its motion noise fitted, its consistency, and
what the final pose error of a watched UGV is made of.

    nice -n 19 python bench/fusion_fit.py [--arenas N] [--realism field,lab] [--watch off,on]
        [--size WxH] [--timeout S] [--window-s S] [--set key=value ...]

Runs bench/watch.py's missions (`random_arena(seed, size)`, seeds 0..N-1, its quick survey) for
each realism and watch setting, sampling every SAMPLE_S of the exploration: each UGV's true pose,
its scan-matched pose (the mission's live estimate) and its fused belief with covariance, and each
watch fix as it is accepted.

- **Fit** (watch off: no re-anchor moves the scan-matched pose): the scan-matched increments over
  windows of --window-s seconds against the true ones, in the body frame of the window's start.
  FusionParams' model is a variance growing with the path driven (d) and the angle turned (t):
  var(x) = var(y) = alpha3 d + alpha4 t, var(yaw) = alpha1 t + alpha2 d; the alphas are the
  non-negative least squares of the squared errors on (d, t) (scipy's nnls), per realism. The
  window matters where the error is a bias (a gyro's): its variance then grows faster than the
  path, and a longer window fits larger rates; a window near the time between two fixes is what
  the EKF must hold.
  A window's position error also holds what its heading error swung (the EKF's own lever), so
  alpha3 comes out on the large side.
- **Consistency**: the NEES of the belief (error^T P^-1 error over x, y, yaw) per sample, mean
  and median, watch off and on: about 3 when P is right, larger when it is too small. With the
  watch off the belief's mean is the scan-matched pose whatever the alphas, so the NEES of the
  alphas in force and of each window's fit are also replayed on the same runs (`nees_replayed`),
  with the share of samples where a fix of the truth itself, at the fix floors, would fail the gate.
- **Decomposition** (watch on): per fix its error against the truth at capture (the sighting's
  bias), the belief's error just before and just after it (the EKF's weighting); per UGV at the
  exploration's end its final error, the time since its last fix, its fixes, and whether the
  planner looked at it last.

Figures printed per realism; last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import statistics
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.optimize import nnls

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.backends.compose import SimProvider  # noqa: E402
from app.config import load_config  # noqa: E402
from app.mission.mission import Mission  # noqa: E402
from app.mission.runner import run_to_end  # noqa: E402
from app.session import open_session  # noqa: E402
from app.sim.arenas import random_arena  # noqa: E402
from bench.watch import QUICK  # noqa: E402
from pipeline.pose_fusion import FusionParams, between, moved, wrap  # noqa: E402
from pipeline.watch import fix_covariance  # noqa: E402

SAMPLE_S = 0.2  # [s of mission time] between two samples


def run(seed: int, size: tuple[float, float], realism: str, watch: bool, timeout_s: float, extra: list[str]) -> dict:
    scenario = random_arena(seed, size=size)
    config = load_config(None, scenario.site().config_overrides() + list(QUICK) + [
        f"sim.world.realism={realism}", f"uav.watch={'true' if watch else 'false'}",
        f"mission.exploration_timeout_s={timeout_s}"] + extra)
    session = open_session(SimProvider(scenario), config, seed=seed)
    samples: list[tuple] = []  # (t, name, truth xyt, live xyt, belief xyt, belief cov, watch target)
    fixes: list[tuple] = []  # (t seen, name, fix)
    seen: dict[str, int] = {}
    due = [0.0]

    def observe(m: Mission) -> None:
        session.observe(m)
        snap = m.snapshot()
        if snap.phase != "exploration" or session.display is None:
            return
        for name, (count, fix) in snap.uav_fixes.items():
            if seen.get(name) != count:
                seen[name] = count
                fixes.append((snap.t, name, fix))
        if snap.t < due[0]:
            return
        due[0] = snap.t + SAMPLE_S
        truth = session.display.ghosts().ugv_poses
        for name, b in snap.beliefs.items():
            live = snap.ugv_pose_estimate_live.get(name)
            if name in truth and live is not None:
                samples.append((snap.t, name, np.array(truth[name], float), np.array(live, float),
                                np.array(b[:3], float), np.asarray(b[3], float), snap.watch_target))

    try:
        mission = session.mission
        mission.launch_survey()
        run_to_end(mission, max_sim_s=3600.0, observers=[observe])
        phase = mission.snapshot().phase
        report = session.report()
    finally:
        session.close()
    w = (report.get("exploration") or {}).get("watch") or {}
    return {"seed": seed, "realism": realism, "watch": watch, "phase": phase, "samples": samples, "fixes": fixes,
            "legs": [(leg["ugv"], leg["fixes"], leg["accepted"]) for leg in w.get("legs", [])],
            "watch_why": w.get("why")}


def tracks(r: dict) -> dict[str, list[tuple]]:
    out: dict[str, list[tuple]] = {}
    for s in r["samples"]:
        out.setdefault(s[1], []).append(s)
    return out


def increments(runs: list[dict], window_s: float) -> np.ndarray:
    """Rows (path [m], turned [rad], ex, ey [m], eyaw [rad]): each window's scan-matched increment
    minus the true one, in the body frame of the window's start (watch-off runs only)."""
    rows = []
    for r in runs:
        for track in tracks(r).values():
            i = 0
            while i < len(track):
                j = i
                path = turn = 0.0
                while j + 1 < len(track) and track[j + 1][0] - track[i][0] <= window_s + 1e-6:
                    d = between(track[j][3], track[j + 1][3])
                    path += math.hypot(d[0], d[1])
                    turn += abs(d[2])
                    j += 1
                if j == i:
                    break
                if path > 0.02 or turn > math.radians(2.0):  # a standing robot says nothing of the rates
                    e = between(track[i][3], track[j][3]) - between(track[i][2], track[j][2])
                    rows.append((path, turn, e[0], e[1], wrap(e[2])))
                i = j
    return np.array(rows).reshape(-1, 5)


def fit(rows: np.ndarray) -> dict:
    """alpha1..4 (variance rates) from the squared increment errors, by non-negative least squares."""
    A = rows[:, :2]
    (a3, a4), _ = nnls(A, 0.5 * (rows[:, 2] ** 2 + rows[:, 3] ** 2))
    (a2, a1), _ = nnls(A, rows[:, 4] ** 2)
    return {"alpha1": float(a1), "alpha2": float(a2), "alpha3": float(a3), "alpha4": float(a4),
            "windows": len(rows), "median_path_m": float(np.median(rows[:, 0])) if len(rows) else None}


def nees(runs: list[dict]) -> dict:
    vals = []
    for r in runs:
        for _, _, truth, _, belief, cov, _ in r["samples"]:
            e = belief - truth
            e[2] = wrap(e[2])
            vals.append(float(e @ np.linalg.solve(cov, e)))
    return {"mean": statistics.fmean(vals), "median": statistics.median(vals), "samples": len(vals)} if vals else {}


def replayed_nees(runs: list[dict], params: FusionParams, fix_cov: np.ndarray) -> dict:
    """The NEES the belief would have had under `params` (watch off: the mean is the scan-matched
    pose whatever the alphas, the covariance is theirs: replayed from the first sample's along the
    increments), and the share of samples where a fix of the truth itself with covariance `fix_cov`
    would fail the gate (the tail the model does not hold)."""
    vals, gated = [], 0
    for r in runs:
        for track in tracks(r).values():
            cov = track[0][5]
            for k, s in enumerate(track):
                if k:
                    _, cov = moved(track[k - 1][3], cov, between(track[k - 1][3], s[3]), params)
                e = s[4] - s[2]
                e[2] = wrap(e[2])
                vals.append(float(e @ np.linalg.solve(cov, e)))
                gated += float(e @ np.linalg.solve(cov + fix_cov, e)) > params.gate_chi2
    return {"mean": round(statistics.fmean(vals), 3), "median": round(statistics.median(vals), 3),
            "true_fix_gated_share": round(gated / len(vals), 4)} if vals else {}


def at(track: list[tuple], t: float, what: int) -> np.ndarray | None:
    """Column `what` of the sample nearest `t` in `track`."""
    if not track:
        return None
    return min(track, key=lambda s: abs(s[0] - t))[what]


def decompose(runs: list[dict]) -> dict:
    fix_rows, ugv_rows = [], []
    for r in runs:
        if r["phase"] != "done":
            continue
        tr = tracks(r)
        for t_seen, name, fix in r["fixes"]:
            track = tr.get(name, [])
            truth = at(track, fix.stamp_s, 2)
            before = [s for s in track if s[0] < fix.stamp_s]
            after = [s for s in track if s[0] > t_seen]
            if truth is None or not before or not after:
                continue
            e_fix = fix.xyt - truth
            fix_rows.append({"seed": r["seed"], "ugv": name, "fix_m": math.hypot(e_fix[0], e_fix[1]),
                             "fix_deg": abs(math.degrees(wrap(e_fix[2]))),
                             "sigma_fix_m": math.sqrt(fix.covariance[0, 0]),
                             "prior_m": float(np.hypot(*(before[-1][4] - before[-1][2])[:2])),
                             "post_m": float(np.hypot(*(after[0][4] - after[0][2])[:2])),
                             "delay_s": t_seen - fix.stamp_s})
        last_target = next((s[6] for s in reversed(r["samples"]) if s[6]), None)
        for name, track in tr.items():
            t_end, truth, belief = track[-1][0], track[-1][2], track[-1][4]
            mine = [f for f in r["fixes"] if f[1] == name]
            e0 = (track[0][4] - track[0][2])[:2]  # the survey's estimate's error: what every sighting shares
            e_fixes = [f[2].xyt[:2] - at(track, f[2].stamp_s, 2)[:2] for f in mine]
            ugv_rows.append({"seed": r["seed"], "ugv": name, "final_m": float(np.hypot(*(belief - truth)[:2])),
                             "initial_m": float(np.hypot(*e0)),
                             # the sightings' mean error and how far it is from the survey's: a shared bias
                             # leaves the second small
                             "fix_mean_m": float(np.hypot(*np.mean(e_fixes, axis=0))) if mine else None,
                             "fix_mean_vs_initial_m": float(np.hypot(*(np.mean(e_fixes, axis=0) - e0))) if mine else None,
                             "fixes": len(mine), "since_fix_s": (t_end - mine[-1][2].stamp_s) if mine else None,
                             "sigma_end_m": math.sqrt(max(np.linalg.eigvalsh(track[-1][5][:2, :2]))),
                             "last_fix_m": fix_rows_error(tr, mine[-1]) if mine else None,
                             "looked_last": name == last_target})
    # the fixes' error against the truth some time off their stamp: a least error away from 0 is a
    # stamp that is off (the UGV drives ~0.1 m/s, 0.1 s moves it 1 cm)
    offsets = {}
    for dt in (-0.6, -0.4, -0.2, -0.1, 0.0, 0.1, 0.2, 0.4, 0.6):
        errs = [float(math.hypot(*(fix.xyt - at(tracks(r).get(name, []), fix.stamp_s + dt, 2))[:2]))
                for r in runs if r["phase"] == "done" for _, name, fix in r["fixes"] if tracks(r).get(name)]
        offsets[f"{dt:+.1f}"] = round(statistics.median(errs), 4) if errs else None
    return {"fixes": fix_rows, "ugvs": ugv_rows, "fix_error_by_offset_s": offsets}


def fix_rows_error(tr: dict, f: tuple) -> float | None:
    truth = at(tr.get(f[1], []), f[2].stamp_s, 2)
    return None if truth is None else float(math.hypot(*(f[2].xyt - truth)[:2]))


def med(rows: list[dict], key: str, where=lambda r: True) -> float | None:
    v = [r[key] for r in rows if r.get(key) is not None and where(r)]
    return round(statistics.median(v), 4) if v else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--arenas", type=int, default=4)
    ap.add_argument("--first", type=int, default=0, help="the first seed")
    ap.add_argument("--realism", default="field,lab")
    ap.add_argument("--watch", default="off,on")
    ap.add_argument("--size", default="5x4")
    ap.add_argument("--timeout", type=float, default=90.0)
    ap.add_argument("--window-s", type=float, action="append", default=None,
                    help="fit window [s] (repeatable; the first sets the fitted values)")
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    windows = args.window_s or [10.0, 2.0, 30.0]
    size = tuple(float(v) for v in args.size.split("x"))
    summary: dict = {"arenas": args.arenas, "size_m": list(size), "windows_s": windows}
    for realism in args.realism.split(","):
        runs: dict[bool, list[dict]] = {False: [], True: []}
        for seed in range(args.first, args.first + args.arenas):
            for watch in (w == "on" for w in args.watch.split(",")):
                r = run(seed, size, realism, watch, args.timeout, args.set)  # type: ignore[arg-type]
                runs[watch].append(r)
                print(f"{realism} seed {seed} watch {watch}: {r['phase']}, {len(r['samples'])} samples, "
                      f"{len(r['fixes'])} fixes, legs (ugv, fixes, accepted) {r['legs']}, watch ended: "
                      f"{r['watch_why']}", flush=True)
        out: dict = {}
        if runs[False]:
            out["fit"] = {f"{w:g}s": fit(increments(runs[False], w)) for w in windows}
            out["nees_off"] = nees(runs[False])
            base = load_config(None, list(args.set))
            fix_cov = fix_covariance(np.diag([1e-8, 1e-8, 1e-8]), 1, base.uav)  # the floors: the least a fix claims
            candidates = {"in force": base.fusion} | {
                f"fit {k}": replace(base.fusion, **{a: max(v[a], 1e-7) for a in ("alpha1", "alpha2", "alpha3", "alpha4")})
                for k, v in out["fit"].items()}
            out["nees_replayed"] = {k: replayed_nees(runs[False], p, fix_cov) for k, p in candidates.items()}
        if runs[True]:
            out["nees_on"] = nees(runs[True])
            d = decompose(runs[True])
            f, u = d["fixes"], d["ugvs"]
            out["decomposition"] = {
                "fix_error_m": med(f, "fix_m"), "fix_error_deg": med(f, "fix_deg"), "fix_sigma_m": med(f, "sigma_fix_m"),
                "prior_error_m": med(f, "prior_m"), "post_error_m": med(f, "post_m"), "fix_delay_s": med(f, "delay_s"),
                "final_m": med(u, "final_m"), "initial_m": med(u, "initial_m"), "fix_mean_m": med(u, "fix_mean_m"),
                "fix_mean_vs_initial_m": med(u, "fix_mean_vs_initial_m"), "final_m_looked_last": med(u, "final_m", lambda r: r["looked_last"]),
                "final_m_not_last": med(u, "final_m", lambda r: not r["looked_last"]),
                "since_fix_s": med(u, "since_fix_s"), "last_fix_error_m": med(u, "last_fix_m"),
                "fix_error_by_offset_s": d["fix_error_by_offset_s"], "fixes_per_ugv": med(u, "fixes"), "ugvs_unfixed": sum(r["fixes"] == 0 for r in u), "ugvs": len(u)}
            for row in u:
                print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}))
        for key, val in out.items():
            print(f"{realism} {key}: {json.dumps(val)}")
        summary[realism] = out
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
