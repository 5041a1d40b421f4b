"""Console memory over time: RSS of an idle console, and of a complete survey over the largest arena
allowed (100 m x 100 m with 400 obstacles), with the size of the recording on disk.

    nice -n 10 .venv/bin/python bench/console_memory.py [--quick] [--idle-s S] [--survey-s S] [--no-idle]

Starts `python -m app serve` in its own process and samples its VmRSS every `--every` seconds:
first idle (the console left alone: nothing may grow), then on a generated 100 x 100 m scenario
with the survey flying at the requested 20x until it ends (or `--survey-s` of wall time). An idle
console runs its mission at 1x whatever the speed (nothing moves), so idle time is wall time.
Last line: JSON.

The whole survey, and a battery for it: 100 x 100 m of lanes at the built-in scenarios' 1.25 m and
0.3 m/s is 8 h of flight (84 lanes, 8.6 km), which no battery flies and this machine steps in hours.
So the arena is flown as an operator would plan a field that size: higher and faster
(`ARENA_HEIGHT_M` 2 m, `ARENA_SPEED_MPS` 1.5 m/s), 52 lanes, about 4500 s. The simulated PX4's battery (3000 mAh
at 10 A: 18 min, its low-battery failsafe at 15 % returns the vehicle) is sized for that flight
through the documented key `sim.px4.bat_capacity_mah` (BAT1_CAPACITY): what a bigger pack, or a battery
swap and Resume every 15 min, gives a real survey. Should PX4 still interrupt the survey, the bench
does what the operator would: it resumes it (POST /api/survey/resume), at most `MAX_RESUMES` times.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

# the load bench's process helpers (bench/ is on sys.path when a bench runs as a script)
from console_load import AUTH, _free_port, _rss_mb, console_env, ready  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's app/ (the venv's editable install may be another one)
ARENA_M = 100.0  # arena.size's upper bound (app/sim/scenario.py)
N_OBSTACLES = 400
ARENA_HEIGHT_M = 2.0  # the depth camera's footprint at 2 m (2.2 m along track) overlaps at 1 Hz and 1 m/s
ARENA_SPEED_MPS = 1.5  # 0.3 m between colour frames at 5 Hz, 1.5 m between depth frames at 1 Hz
BATTERY_MARGIN = 1.3  # flight time the battery is sized for, over the planned survey (take-off, turns, landing)
MAX_RESUMES = 3
# From 2 m a 0.1 m marker is ~46 px wide in the 1280 px colour frame: the half-scale marker search
# (`localization.detect_scale` 0.5) misses it (a first run at 2 Hz colour saw marker 3 in none of
# 8907 frames), so the search runs at full scale. Colour stays at its default 5 Hz; at 1.5 m/s the two
# passes over the UGVs (UGV_Y_M) gave 7 and 8 readings, under the default 10 that the slow built-in
# surveys gather, so a pose is published from 5 (`localization.min_readings`).
ARENA_SETS = ("sim.world.speed=20.0", "localization.detect_scale=1.0", "localization.min_readings=5")
UGV_Y_M = 1.9  # between the first two lanes flown at 2 m (y 0.96 and 2.89 m): both see the UGVs


def big_arena(path: Path, seed: int = 7, *, height_m: float = 1.25, speed_mps: float = 0.3) -> Path:
    """A 100 x 100 m scenario: two UGVs near the UAV's start, boxes 5-30 cm spread on a jittered grid."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(N_OBSTACLES)))
    lines = ['[scenario]', 'name = "arena_100m"', f'seed = {seed}', '[arena]', f'size = [{ARENA_M}, {ARENA_M}]',
             '[[ugv]]', 'name = "robot_1"', 'marker_id = 3', f'pose = [1.5, {UGV_Y_M}, 90.0]',
             '[[ugv]]', 'name = "robot_2"', 'marker_id = 7', f'pose = [2.5, {UGV_Y_M}, 90.0]',
             '[uav]', 'start = [0.5, 0.5]', f'height = {height_m}', f'speed = {speed_mps}']
    for k in range(N_OBSTACLES):
        i, j = divmod(k, side)
        x = 5.0 + (ARENA_M - 10.0) * (i + 0.5) / side + rng.uniform(-0.5, 0.5)
        y = 5.0 + (ARENA_M - 10.0) * (j + 0.5) / side + rng.uniform(-0.5, 0.5)
        w, d, h = rng.uniform(0.05, 0.3), rng.uniform(0.05, 0.3), rng.uniform(0.03, 0.2)
        lines += ['[[obstacle]]', 'kind = "box"', f'center = [{x:.3f}, {y:.3f}]', f'size = [{w:.3f}, {d:.3f}, {h:.3f}]',
                  f'yaw_deg = {rng.uniform(0, 180):.1f}']
    path.write_text("\n".join(lines) + "\n")
    return path


def battery_for(scenario: Path) -> tuple[float, float]:
    """(sim.px4.bat_capacity_mah that flies the scenario's planned survey with BATTERY_MARGIN before the
    low-battery failsafe, the planned survey duration [s]), from the same planner the mission uses."""
    from app.config import Config
    from app.sim.scenario import load_scenario
    from pipeline.survey import CameraFov, plan_survey

    site = load_scenario(scenario).site()
    cfg = Config()
    cfg = cfg.with_changes({"uav": {"height_m": site.survey_height_m, "speed_mps": site.survey_speed_mps}})
    cam = cfg.camera
    plan = plan_survey(site.area, cfg.uav, cameras=[CameraFov(cam.color_hfov_deg, cam.color_width, cam.color_height),
                                                    CameraFov(cam.depth_hfov_deg, cam.depth_width, cam.depth_height)],
                       start_xy=site.uav_start)
    px4 = cfg.sim.px4
    # drain: hover current over the capacity (app/sim/px4.py _battery); usable down to BAT_LOW_THR
    amp_hours = px4.bat_hover_current_a * BATTERY_MARGIN * plan.duration_s / 3600.0 / (1.0 - px4.bat_low_thr)
    return round(amp_hours * 1000.0, -2) + 100.0, plan.duration_s


class Console:
    """`python -m app serve` in a subprocess on free ports."""

    def __init__(self, scenario: str, record_dir: Path, *sets: str):
        self.port = _free_port()
        cmd = [sys.executable, "-m", "app", "serve", "--scenario", scenario, "--set", f"server.port={self.port}",
               "--set", f"server.viser_port={_free_port()}", "--set", f'recording.dir="{record_dir}"']
        for s in sets:
            cmd += ["--set", s]
        env = console_env()
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=60.0, headers=AUTH)
        t_end = time.monotonic() + 180
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the console exited with {self.proc.returncode}")
            try:
                r = self.http.get("/api/status")
                if r.status_code == 200 and ready(r.json()):  # up, and its preflight passes
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.5)
        raise TimeoutError("the console did not start")

    def rss(self) -> float:
        return _rss_mb(self.proc.pid)

    def close(self) -> None:
        self.http.close()
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def _sample(console: Console, seconds: float, every: float, record_dir: Path, *, until_end: bool = False) -> list[dict]:
    """Rows every `every` s for `seconds` of wall time; `until_end`: also stop when the survey ends,
    resuming it (as the operator would) when PX4 interrupted it."""
    rows, t0, resumes = [], time.monotonic(), 0
    while True:
        s = console.http.get("/api/status").json()
        disk = sum(p.stat().st_size for p in record_dir.glob("*.mcap")) / 1e6
        rows.append({"wall_s": round(time.monotonic() - t0, 1), "rss_mb": round(console.rss(), 1),
                     "sim_s": s["sim_time_s"], "phase": s["phase"], "obstacles": s["obstacle_count"],
                     "recording_mb": round(disk, 2), "last_error": s["last_error"],
                     "battery_pct": s["uav"]["battery_pct"], "achieved_speed": s.get("achieved_speed"),
                     "resumes": resumes})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)  # progress: a long run's rows survive its interruption
        if time.monotonic() - t0 >= seconds:
            return rows
        if until_end and s["phase"] not in ("survey",):
            if s.get("resume_available", s["uav"].get("survey_interrupted")) and resumes < MAX_RESUMES:
                console.http.post("/api/survey/resume", json={}).raise_for_status()
                resumes += 1
            elif s["phase"] != "survey":
                return rows
        time.sleep(every)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="30 s idle, 30 s survey")
    p.add_argument("--idle-s", type=float, default=None, help="idle window [s] (default 600)")
    p.add_argument("--survey-s", type=float, default=None,
                   help="at most this long [s of wall time] on the big arena (default 2400: the survey's end comes first)")
    p.add_argument("--every", type=float, default=None, help="sample period [s] (default 30, quick 5)")
    p.add_argument("--no-idle", action="store_true", help="only the big arena")
    args = p.parse_args()
    idle_s = args.idle_s or (30.0 if args.quick else 600.0)
    survey_s = args.survey_s or (30.0 if args.quick else 2400.0)
    every = args.every or (5.0 if args.quick else 30.0)
    idle: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="uavexp-bench-") as tmp:
        tmp = Path(tmp)
        rec = tmp / "rec"
        rec.mkdir()
        if not args.no_idle:
            c = Console("full_two_ugvs", rec)
            try:
                idle = _sample(c, idle_s, every, rec)
            finally:
                c.close()
        arena = big_arena(tmp / "arena_100m.toml", height_m=ARENA_HEIGHT_M, speed_mps=ARENA_SPEED_MPS)
        capacity_mah, planned_s = battery_for(arena)
        t0 = time.monotonic()
        c = Console(str(arena), rec, *ARENA_SETS, f"sim.px4.bat_capacity_mah={capacity_mah}")
        try:
            c.http.post("/api/survey", json={}).raise_for_status()
            survey = _sample(c, survey_s, every, rec, until_end=True)
            final = c.http.get("/api/status").json()
        finally:
            c.close()
        survey_wall_s = time.monotonic() - t0
    print(f"{'window':<8} {'wall s':>7} {'RSS MB':>7} {'sim s':>8} {'phase':<16} {'obst.':>5} {'rec MB':>7} {'bat %':>5}")
    for name, rows in (("idle", idle), ("100x100", survey)):
        for r in rows:
            print(f"{name:<8} {r['wall_s']:>7.0f} {r['rss_mb']:>7.0f} {r['sim_s']:>8.1f} {r['phase']:<16} "
                  f"{r['obstacles']:>5} {r['recording_mb']:>7.2f} {r['battery_pct'] or 0:>5.0f}")
    out = {}
    if idle:
        half = len(idle) // 2
        out.update({"idle_s": idle_s, "idle_rss_start_mb": idle[0]["rss_mb"], "idle_rss_end_mb": idle[-1]["rss_mb"],
                    "idle_rss_second_half_growth_mb": round(idle[-1]["rss_mb"] - idle[half]["rss_mb"], 1),
                    "idle_recording_mb": idle[-1]["recording_mb"]})
    out.update({"arena_planned_survey_s": round(planned_s), "arena_bat_capacity_mah": capacity_mah,
                "arena_wall_s": round(survey_wall_s), "arena_sim_s": final["sim_time_s"],
                "arena_rss_start_mb": survey[0]["rss_mb"], "arena_rss_max_mb": max(r["rss_mb"] for r in survey),
                "arena_rss_end_mb": survey[-1]["rss_mb"], "arena_recording_mb": survey[-1]["recording_mb"],
                "arena_phase": final["phase"], "arena_last_error": final["last_error"],
                "arena_obstacles": final["obstacle_count"], "arena_resumes": survey[-1]["resumes"],
                "arena_battery_end_pct": final["uav"]["battery_pct"],
                "load_avg_1min": round(os.getloadavg()[0], 2)})
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
