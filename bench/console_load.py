"""The console under load: /api/status latency with 50 WebSocket clients and 100 requests/s during a
survey of `rooms_three_ugvs` at 5x and at 20x (where the mission cannot keep up and steps flat
out), and the speed the mission achieves, on loopback; first, the idle console's CPU.

    nice -n 10 .venv/bin/python bench/console_load.py [--quick] [--idle-s S] [--idle-only]
        [--switch-interval S] [--asyncio-log FILE] [--root CHECKOUT] [--headless] [--set KEY=VALUE ...]

Idle CPU: the console's process CPU time (user + system, /proc/PID/stat, every thread) over
`--idle-s` of wall time once its preflight passes, no client but the bench's one status read a
second (as an operator's open page polls), in % of one core. `--idle-only` stops there.

Starts `python -m app serve` in its own process (the console as an operator runs it: the mission
thread, the status poller, viser and uvicorn's event loop in one interpreter), launches the survey,
then for `--seconds` holds 50 WebSocket clients on WS /api/events and sends GET /api/status at a
fixed 100 requests/s (open loop: a slow answer does not slow the sender down, so queueing shows up
in the latency); then the same at 20x. The achieved speed is simulated seconds per wall second in
each window while the mission flies or explores (the 20x window starts the exploration as soon as
the survey ends, as the operator would). Bounded: loopback only, a fixed count of clients and
requests. Between the two windows, the 20x speed with no client but the bench's two reads.
`--headless` then runs bench/mission.py on the same scenario and gives the 20x figures' ratio to
its RTF; `--root` runs another checkout's console (the A/B: the same bench, before and after);
`--set` configures the console further (e.g. `sim.camera.render_workers=1`; the headless run keeps
its defaults).
Last line: JSON.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import secrets
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import websockets

ROOT = Path(__file__).resolve().parent.parent
WS_CLIENTS = 50
RATE_HZ = 100.0
SCENARIO = "rooms_three_ugvs"  # 8 x 6 m: a survey and an exploration long enough to fill both windows
RUNNING = ("survey", "exploration")  # the phases whose speed is measured
# the console's token, handed over as a user's script would: in the environment
TOKEN = secrets.token_urlsafe(24)
AUTH = {"Authorization": f"Bearer {TOKEN}"}
# the benchmarked console's recordings: a directory of the bench's own, gone with it (never the user's)
RECORDINGS = tempfile.TemporaryDirectory(prefix="uavexp-bench-rec-")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def console_env() -> dict[str, str]:
    """The environment a benchmarked console runs in: DDS on this machine, the bench's token."""
    return {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "UAVEXP_TOKEN": TOKEN}


def stop_console(proc: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL if it has not ended after 20 s."""
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()


def _cpu_s(pid: int) -> float:
    """CPU time [s] the process used so far, every thread, user + system."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def idle_cpu(http: httpx.AsyncClient, pid: int, seconds: float) -> dict:
    """% of one core the idle console uses over `seconds`, and whether its preflight still passes."""
    await asyncio.sleep(5.0)  # past the start's own work (imports done, the first scene sent)
    c0, w0 = _cpu_s(pid), time.monotonic()
    passed = True
    while time.monotonic() - w0 < seconds:
        await asyncio.sleep(1.0)
        passed &= ready((await http.get("/api/status")).json())
    return {"idle_cpu_pct": 100 * (_cpu_s(pid) - c0) / (time.monotonic() - w0), "idle_s": seconds,
            "idle_preflight_passed": passed}


def ready(status: dict) -> bool:
    """The idle console's preflight passes (a launch before it is refused with 409)."""
    return all(check["ok"] for check in status.get("preflight", []))


async def _wait_up(http: httpx.AsyncClient, proc: subprocess.Popen, timeout_s: float = 120.0) -> None:
    """Until the console answers and its preflight passes."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise RuntimeError(f"the console exited with {proc.returncode}")
        try:
            r = await http.get("/api/status")
            if r.status_code == 200 and ready(r.json()):
                return
        except httpx.TransportError:
            pass
        await asyncio.sleep(0.5)
    raise TimeoutError("the console did not start")


async def _ws_client(url: str, stop: asyncio.Event, counts: list[int], i: int) -> None:
    async with websockets.connect(url, open_timeout=60, max_size=None, additional_headers=AUTH) as ws:
        while not stop.is_set():
            try:
                await asyncio.wait_for(ws.recv(), timeout=1.0)
                counts[i] += 1
            except asyncio.TimeoutError:
                pass


async def _speed(http: httpx.AsyncClient, seconds: float, pid: int) -> tuple[float, str, float]:
    """Simulated seconds per wall second over `seconds`, the phase at the end, and the console's
    CPU seconds per simulated second (what a loaded machine changes least)."""
    s0, w0, c0 = (await http.get("/api/status")).json()["sim_time_s"], time.monotonic(), _cpu_s(pid)
    await asyncio.sleep(seconds)
    s = (await http.get("/api/status")).json()
    sim = s["sim_time_s"] - s0
    return sim / (time.monotonic() - w0), s["phase"], (_cpu_s(pid) - c0) / sim if sim > 0 else float("nan")


async def _load(base: str, seconds: float, *, explore: bool = False) -> dict:
    """`explore`: start the exploration as soon as the survey has ended (the window stays a mission)."""
    async with httpx.AsyncClient(base_url=base, timeout=30.0, headers=AUTH, limits=httpx.Limits(max_connections=200)) as http:
        stop = asyncio.Event()
        counts = [0] * WS_CLIENTS
        url = base.replace("http", "ws") + "/api/events"
        clients = [asyncio.create_task(_ws_client(url, stop, counts, i)) for i in range(WS_CLIENTS)]
        latencies: list[float] = []
        sent: list[float] = []  # when each answered request was sent [s into the window]
        samples: list[tuple[float, float, str]] = []  # (wall s, simulated s, phase) of each answer
        errors = 0

        async def one() -> None:
            nonlocal errors
            t0 = time.perf_counter()
            try:
                r = await http.get("/api/status")
                r.raise_for_status()
                latencies.append(time.perf_counter() - t0)
                sent.append(t0 - t_start)
                s = r.json()
                samples.append((time.perf_counter(), s["sim_time_s"], s["phase"]))
                if explore and s["phase"] == "map_initialised" and not explore_sent:  # as the operator would
                    explore_sent.append(asyncio.create_task(http.post("/api/explore", json={})))
            except httpx.HTTPError:
                errors += 1

        explore_sent: list[asyncio.Task] = []
        pending = []
        t_start = time.perf_counter()
        for k in range(int(seconds * RATE_HZ)):
            delay = t_start + k / RATE_HZ - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            pending.append(asyncio.create_task(one()))
        await asyncio.gather(*pending, *explore_sent)
        status = (await http.get("/api/status")).json()
        stop.set()
        await asyncio.gather(*clients, return_exceptions=True)
        lat = np.array(latencies) * 1000
        at = np.array(sent)
        # p99 per tenth of the window: a backlog grows, a stall is a spike
        timeline = [round(float(np.percentile(lat[m], 99)), 1) if (m := (at >= k * seconds / 10) &
                    (at < (k + 1) * seconds / 10)).any() else None for k in range(10)]
        return {"p99_timeline_ms": timeline, "requests": len(latencies), "errors": errors, "p50_ms": float(np.percentile(lat, 50)),
                "p99_ms": float(np.percentile(lat, 99)), "max_ms": float(lat.max()),
                "ws_messages_per_client": float(np.mean(counts)), "achieved": _achieved(samples),
                "phase_after": status["phase"], "reported_achieved": status.get("achieved_speed")}


def _achieved(samples: list[tuple[float, float, str]]) -> float:
    """Simulated seconds per wall second while the mission flies or explores: the waits between
    phases (map_initialised runs at 1x, nothing moves) are left out."""
    samples = sorted(samples)
    sim = wall = 0.0
    for (w0, s0, p0), (w1, s1, p1) in zip(samples, samples[1:]):
        if p0 == p1 and p0 in RUNNING:
            sim, wall = sim + s1 - s0, wall + w1 - w0
    return sim / wall if wall > 0 else float("nan")


async def _run(args) -> dict:
    port, viser_port = _free_port(), _free_port()
    env = console_env()
    # the console as `python -m app serve` runs it, with the GIL's switch interval set first
    # (--switch-interval: how long the mission thread may keep the GIL from the event loop)
    launcher = ["-c", f"import sys; sys.setswitchinterval({args.switch_interval}); from app.__main__ import main; "
                      "sys.exit(main(sys.argv[1:]))"] if args.switch_interval else ["-m", "app"]
    cmd = [sys.executable, *launcher, "serve", "--scenario", SCENARIO, "--set", f"server.port={port}",
           "--set", f"server.viser_port={viser_port}", "--set", "sim.world.speed=5.0",
           "--set", f'recording.dir="{RECORDINGS.name}"', *(a for kv in args.overrides for a in ("--set", kv))]
    log_file = None
    if args.asyncio_log:  # asyncio's debug mode logs every event-loop callback slower than 100 ms
        env["PYTHONASYNCIODEBUG"] = "1"
        log_file = open(args.asyncio_log, "w")
    load_start = os.getloadavg()[0]
    root = Path(args.root).resolve() if args.root else ROOT
    env["PYTHONPATH"] = str(root)  # that checkout's app/, whatever the venv's editable install points at
    proc = subprocess.Popen(cmd, cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=log_file or subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        async with httpx.AsyncClient(base_url=base, timeout=30.0, headers=AUTH) as http:
            await _wait_up(http, proc)
            idle = await idle_cpu(http, proc.pid, args.idle_s)
            rss_idle = _rss_mb(proc.pid)
            if args.idle_only:
                return idle | {"rss_idle_mb": rss_idle, "load_avg_1min_start": load_start,
                               "load_avg_1min": os.getloadavg()[0]}
            (await http.post("/api/survey", json={})).raise_for_status()
            await asyncio.sleep(3.0)
            quiet_5x, _, _ = await _speed(http, 3.0 if args.quick else 10.0, proc.pid)
        at5 = await _load(base, args.seconds)
        async with httpx.AsyncClient(base_url=base, timeout=30.0, headers=AUTH) as http:
            (await http.put("/api/speed", json={"speed": 20.0})).raise_for_status()
            await asyncio.sleep(2.0)  # past the speed change's own window
            quiet_20x, quiet_20x_phase, cpu_20x = await _speed(http, 5.0 if args.quick else 10.0, proc.pid)
        at20 = await _load(base, args.seconds, explore=True)  # the mission behind its speed: stepping flat out
        async with httpx.AsyncClient(base_url=base, timeout=30.0, headers=AUTH) as http:
            await http.post("/api/abort", json={})
        out = {f"{k}_5x": v for k, v in at5.items()} | {f"{k}_20x": v for k, v in at20.items()}
        out.update(idle, achieved_5x_no_load=quiet_5x, achieved_20x_no_load=quiet_20x,
                   achieved_20x_no_load_phase=quiet_20x_phase, cpu_per_sim_s_20x_no_load=cpu_20x, rss_idle_mb=rss_idle, rss_end_mb=_rss_mb(proc.pid),
                   load_avg_1min_start=load_start, load_avg_1min=os.getloadavg()[0], seconds=args.seconds,
                   switch_interval_s=args.switch_interval or sys.getswitchinterval(), overrides=args.overrides)
        return out
    finally:
        stop_console(proc)
        if log_file is not None:
            log_file.close()


def headless_rtf(root: Path) -> tuple[float, float]:
    """bench/mission.py's real-time factor of SCENARIO, a whole headless mission (cameras in
    process), and its CPU seconds per simulated second (the process's CPU over its whole run,
    the survey-only flight and the imports too, scaled by the mission's share of its wall time)."""
    c0, w0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.monotonic()
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "mission.py"), "--scenario", SCENARIO, "--workers", "0"],
                         cwd=root, env={**console_env(), "PYTHONPATH": str(root)}, capture_output=True, text=True,
                         check=True).stdout
    c1, wall = resource.getrusage(resource.RUSAGE_CHILDREN), time.monotonic() - w0
    run = json.loads(out.strip().splitlines()[-1])["runs"][0]
    cpu = (c1.ru_utime - c0.ru_utime + c1.ru_stime - c0.ru_stime) * run["mission_wall_s"] / wall
    return float(run["mission_rtf"]), cpu / run["mission_sim_s"]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="two 12 s load windows (about a minute in all)")
    p.add_argument("--seconds", type=float, default=None, help="load window [s] (default 60, quick 12)")
    p.add_argument("--switch-interval", type=float, default=None,
                   help="sys.setswitchinterval in the console [s] (default: Python's 0.005)")
    p.add_argument("--asyncio-log", default=None,
                   help="run the console with PYTHONASYNCIODEBUG=1 and its stderr to this file (slow callbacks)")
    p.add_argument("--idle-s", type=float, default=None, help="idle CPU window [s] (default 60, quick 10)")
    p.add_argument("--idle-only", action="store_true", help="measure the idle console's CPU alone")
    p.add_argument("--root", default=None, help="the checkout whose console runs (default: this bench's; "
                                                "another one's for an A/B in one run)")
    p.add_argument("--headless", action="store_true",
                   help="then the headless RTF of the same scenario (bench/mission.py), and the 20x ratios to it")
    p.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                   help="a config override for the console (as `app serve --set`), repeatable")
    args = p.parse_args()
    args.seconds = args.seconds or (12.0 if args.quick else 60.0)
    args.idle_s = args.idle_s or (10.0 if args.quick else 60.0)
    r = asyncio.run(_run(args))
    rows = [("idle console CPU", f"{r['idle_cpu_pct']:.1f} % of one core over {r['idle_s']:.0f} s "
                                 f"(preflight {'passed' if r['idle_preflight_passed'] else 'FAILED'} throughout)")]
    if args.idle_only:
        rows += [("load average (1 min) start / end", f"{r['load_avg_1min_start']:.2f} / {r['load_avg_1min']:.2f}")]
        for k, v in rows:
            print(f"{k}  {v}")
        print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}))
        return 0
    if args.headless:
        r["headless_rtf"], r["headless_cpu_per_sim_s"] = headless_rtf(Path(args.root).resolve() if args.root else ROOT)
        r["ratio_20x_no_load"] = r["achieved_20x_no_load"] / r["headless_rtf"]
        r["ratio_20x_load"] = r["achieved_20x"] / r["headless_rtf"]
        r["load_avg_1min_headless"] = os.getloadavg()[0]
        r["cpu_ratio_20x"] = r["headless_cpu_per_sim_s"] / r["cpu_per_sim_s_20x_no_load"]
    rows += [("achieved at 5x, no load", f"{r['achieved_5x_no_load']:.2f}x"),
             ("achieved at 20x, no load", f"{r['achieved_20x_no_load']:.2f}x (phase {r['achieved_20x_no_load_phase']}, "
                                          f"{r['cpu_per_sim_s_20x_no_load']:.3f} CPU s per simulated s)")]
    if args.headless:
        rows += [("headless RTF, same scenario", f"{r['headless_rtf']:.2f}x ({r['headless_cpu_per_sim_s']:.3f} CPU s per "
                                                 f"simulated s; load {r['load_avg_1min_headless']:.2f} after)"),
                 ("20x / headless", f"{100 * r['ratio_20x_no_load']:.0f} % no load, {100 * r['ratio_20x_load']:.0f} % under load; "
                                    f"CPU per simulated s: headless = {100 * r['cpu_ratio_20x']:.0f} % of the console's")]
    for x in ("5x", "20x"):
        rows += [(f"{x}: /api/status requests", f"{r['requests_' + x]} ({r['errors_' + x]} errors) at {RATE_HZ:.0f}/s"),
                 (f"{x}: WebSocket clients", f"{WS_CLIENTS}, {r['ws_messages_per_client_' + x]:.0f} messages each"),
                 (f"{x}: status latency p50 / p99 / max",
                  f"{r['p50_ms_' + x]:.1f} / {r['p99_ms_' + x]:.1f} / {r['max_ms_' + x]:.1f} ms"),
                 (f"{x}: p99 per tenth of the window", " ".join(str(v) for v in r["p99_timeline_ms_" + x]) + " ms"),
                 (f"{x}: achieved under load", f"{r['achieved_' + x]:.2f}x (status says {r['reported_achieved_' + x]}, "
                                               f"phase after: {r['phase_after_' + x]})")]
    rows += [("console RSS idle / end", f"{r['rss_idle_mb']:.0f} / {r['rss_end_mb']:.0f} MB"),
             ("load average (1 min) start / end", f"{r['load_avg_1min_start']:.2f} / {r['load_avg_1min']:.2f}"),
             ("GIL switch interval", f"{1000 * r['switch_interval_s']:g} ms")]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
