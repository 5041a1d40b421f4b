"""Console memory over time: RSS of an idle console, and of a survey over the largest arena allowed
(100 m x 100 m with 400 obstacles), with the size of the recording on disk.

    .venv/bin/python bench/console_memory.py [--quick] [--idle-s S] [--survey-s S]

Starts `python -m app serve` in its own process and samples its VmRSS every `--every` seconds:
first idle (the console left alone: nothing may grow), then on a generated 100 x 100 m scenario
with the survey flying at the requested 20x. An idle console runs its mission at 1x whatever the
speed (nothing moves), so idle time is wall time. Last line: JSON.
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
from console_load import _free_port, _rss_mb  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
ARENA_M = 100.0  # arena.size's upper bound (app/sim/scenario.py)
N_OBSTACLES = 400


def big_arena(path: Path, seed: int = 7) -> Path:
    """A 100 x 100 m scenario: two UGVs near the UAV's start, boxes 5-30 cm spread on a jittered grid."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(N_OBSTACLES)))
    lines = ['[scenario]', 'name = "arena_100m"', f'seed = {seed}', '[arena]', f'size = [{ARENA_M}, {ARENA_M}]',
             '[[ugv]]', 'name = "robot_1"', 'marker_id = 3', 'pose = [1.5, 1.0, 90.0]',
             '[[ugv]]', 'name = "robot_2"', 'marker_id = 7', 'pose = [2.5, 1.0, 90.0]',
             '[uav]', 'start = [0.5, 0.5]', 'height = 1.25', 'speed = 0.3']
    for k in range(N_OBSTACLES):
        i, j = divmod(k, side)
        x = 5.0 + (ARENA_M - 10.0) * (i + 0.5) / side + rng.uniform(-0.5, 0.5)
        y = 5.0 + (ARENA_M - 10.0) * (j + 0.5) / side + rng.uniform(-0.5, 0.5)
        w, d, h = rng.uniform(0.05, 0.3), rng.uniform(0.05, 0.3), rng.uniform(0.03, 0.2)
        lines += ['[[obstacle]]', 'kind = "box"', f'center = [{x:.3f}, {y:.3f}]', f'size = [{w:.3f}, {d:.3f}, {h:.3f}]',
                  f'yaw_deg = {rng.uniform(0, 180):.1f}']
    path.write_text("\n".join(lines) + "\n")
    return path


class Console:
    """`python -m app serve` in a subprocess on free ports."""

    def __init__(self, scenario: str, record_dir: Path, *sets: str):
        self.port = _free_port()
        cmd = [sys.executable, "-m", "app", "serve", "--scenario", scenario, "--set", f"server.port={self.port}",
               "--set", f"server.viser_port={_free_port()}", "--set", f'recording.dir="{record_dir}"']
        for s in sets:
            cmd += ["--set", s]
        env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=60.0)
        t_end = time.monotonic() + 180
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the console exited with {self.proc.returncode}")
            try:
                if self.http.get("/api/health").status_code == 200:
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


def _sample(console: Console, seconds: float, every: float, record_dir: Path) -> list[dict]:
    rows, t0 = [], time.monotonic()
    while True:
        s = console.http.get("/api/status").json()
        disk = sum(p.stat().st_size for p in record_dir.glob("*.mcap")) / 1e6
        rows.append({"wall_s": round(time.monotonic() - t0, 1), "rss_mb": round(console.rss(), 1),
                     "sim_s": s["sim_time_s"], "phase": s["phase"], "obstacles": s["obstacle_count"],
                     "recording_mb": round(disk, 2), "last_error": s["last_error"]})
        if time.monotonic() - t0 >= seconds:
            return rows
        time.sleep(every)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="30 s idle, 30 s survey")
    p.add_argument("--idle-s", type=float, default=None, help="idle window [s] (default 600)")
    p.add_argument("--survey-s", type=float, default=None, help="survey window on the big arena [s] (default 300)")
    p.add_argument("--every", type=float, default=None, help="sample period [s] (default 30, quick 5)")
    args = p.parse_args()
    idle_s = args.idle_s or (30.0 if args.quick else 600.0)
    survey_s = args.survey_s or (30.0 if args.quick else 300.0)
    every = args.every or (5.0 if args.quick else 30.0)
    with tempfile.TemporaryDirectory(prefix="uavexp-bench-") as tmp:
        tmp = Path(tmp)
        rec = tmp / "rec"
        rec.mkdir()
        c = Console("full_two_ugvs", rec)
        try:
            idle = _sample(c, idle_s, every, rec)
        finally:
            c.close()
        c = Console(str(big_arena(tmp / "arena_100m.toml")), rec, "sim.speed=20.0")
        try:
            c.http.post("/api/survey", json={}).raise_for_status()
            survey = _sample(c, survey_s, every, rec)
        finally:
            c.close()
    print(f"{'window':<8} {'wall s':>7} {'RSS MB':>7} {'sim s':>8} {'phase':<16} {'obst.':>5} {'rec MB':>7}")
    for name, rows in (("idle", idle), ("100x100", survey)):
        for r in rows:
            print(f"{name:<8} {r['wall_s']:>7.0f} {r['rss_mb']:>7.0f} {r['sim_s']:>8.1f} {r['phase']:<16} "
                  f"{r['obstacles']:>5} {r['recording_mb']:>7.2f}")
    half = len(idle) // 2
    out = {"idle_s": idle_s, "idle_rss_start_mb": idle[0]["rss_mb"], "idle_rss_end_mb": idle[-1]["rss_mb"],
           "idle_rss_second_half_growth_mb": round(idle[-1]["rss_mb"] - idle[half]["rss_mb"], 1),
           "idle_recording_mb": idle[-1]["recording_mb"],
           "arena_survey_s": survey_s, "arena_sim_s": survey[-1]["sim_s"],
           "arena_rss_start_mb": survey[0]["rss_mb"], "arena_rss_max_mb": max(r["rss_mb"] for r in survey),
           "arena_rss_end_mb": survey[-1]["rss_mb"], "arena_recording_mb": survey[-1]["recording_mb"],
           "arena_phase": survey[-1]["phase"], "arena_last_error": survey[-1]["last_error"],
           "load_avg_1min": round(os.getloadavg()[0], 2)}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
