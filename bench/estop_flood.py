"""The stop path under a flood: POST /api/estop latency, quiet and while 60 clients without the token
loop on the slow reads (/api/record.bag.zip, /api/events, /api/report), during a survey, on loopback.

    nice -n 10 .venv/bin/python bench/estop_flood.py [--quick]

Starts `python -m app serve` in its own process, launches the survey of `rooms_three_ugvs` at 20x (so
the recordings and the report have something in them), times the first E-stop, which finds the
mission stepping flat out (each step holding the mission's lock), then `--stops` E-stop + release pairs
with nothing else running, then the same pairs while the 60 clients loop (closed loop, each as
fast as the console answers them). The operator's E-stop carries the token; the flood does not
(issue 21: it delayed the E-stop to 7 to 11 s when every route shared one worker pool). A second
flood round is made by clients that hold the token (the operator's own scripts), reported beside
it. Bounded: loopback only, a fixed count of clients and stops. Last line: JSON.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from console_load import AUTH, RECORDINGS, ROOT, _free_port, _wait_up, console_env, stop_console  # noqa: E402

FLOOD_CLIENTS = 60
SLOW_READS = ("/api/record.bag.zip", "/api/events", "/api/report")
SCENARIO = "rooms_three_ugvs"


async def _stops(http: httpx.AsyncClient, n: int) -> list[float]:
    """Latency [ms] of `n` E-stops, each released again before the next."""
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        (await http.post("/api/estop", json={})).raise_for_status()
        out.append(1000 * (time.perf_counter() - t0))
        (await http.post("/api/estop/release", json={})).raise_for_status()
        await asyncio.sleep(0.05)
    return out


async def _flooder(base: str, stop: asyncio.Event, headers: dict, counts: dict, i: int) -> None:
    async with httpx.AsyncClient(base_url=base, timeout=60.0, headers=headers) as http:
        k = i
        while not stop.is_set():
            try:
                r = await http.get(SLOW_READS[k % len(SLOW_READS)])
                counts[r.status_code] = counts.get(r.status_code, 0) + 1
            except httpx.HTTPError:
                counts["error"] = counts.get("error", 0) + 1
            k += 1


def _flood(base: str, headers: dict, stop, out) -> None:
    """The flood, in a process of its own (as another user's would be): its clients' work does not
    delay the E-stop's sender; the answers counted go to `out` at the end."""
    async def run() -> None:
        done, counts = asyncio.Event(), {}
        clients = [asyncio.create_task(_flooder(base, done, headers, counts, i)) for i in range(FLOOD_CLIENTS)]
        while not stop.is_set():
            await asyncio.sleep(0.1)
        done.set()
        await asyncio.gather(*clients, return_exceptions=True)
        out.put({str(k): v for k, v in counts.items()})
    asyncio.run(run())


async def _flooded(base: str, http: httpx.AsyncClient, n: int, headers: dict) -> tuple[list[float], dict]:
    ctx = multiprocessing.get_context("spawn")
    stop, out = ctx.Event(), ctx.Queue()
    flood = ctx.Process(target=_flood, args=(base, headers, stop, out), daemon=True)
    flood.start()
    await asyncio.sleep(5.0)  # the flood in full swing first
    try:
        latencies = await _stops(http, n)
    finally:
        stop.set()
    counts = await asyncio.to_thread(out.get, True, 120)
    flood.join(timeout=30)
    return latencies, counts


def _summary(ms: list[float]) -> dict:
    a = np.array(ms)
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


async def _run(args) -> dict:
    port = _free_port()
    cmd = [sys.executable, "-m", "app", "serve", "--scenario", SCENARIO, "--set", f"server.port={port}",
           "--set", f"server.viser_port={_free_port()}", "--set", "sim.world.speed=5.0",
           "--set", f'recording.dir="{RECORDINGS.name}"']
    load_start = os.getloadavg()[0]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=console_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        async with httpx.AsyncClient(base_url=base, timeout=120.0, headers=AUTH) as http:
            await _wait_up(http, proc)
            (await http.post("/api/survey", json={})).raise_for_status()
            (await http.put("/api/speed", json={"speed": 20.0})).raise_for_status()  # stepping flat out
            await asyncio.sleep(5.0)  # something recorded, then the stops (the first one aborts the survey)
            running = await _stops(http, 1)  # while the mission steps behind its speed, holding its lock per step
            quiet = await _stops(http, args.stops)
            strangers, strangers_counts = await _flooded(base, http, args.stops, {})
            operator, operator_counts = await _flooded(base, http, args.stops, AUTH)
        return {"running_ms": running[0], "quiet": _summary(quiet), "strangers": _summary(strangers), "operator": _summary(operator),
                "strangers_answers": {str(k): v for k, v in strangers_counts.items()},
                "operator_answers": {str(k): v for k, v in operator_counts.items()},
                "stops": args.stops, "load_avg_1min_start": load_start, "load_avg_1min": os.getloadavg()[0]}
    finally:
        stop_console(proc)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="20 stops per round (about a minute in all)")
    p.add_argument("--stops", type=int, default=None, help="E-stops per round (default 100, quick 20)")
    args = p.parse_args()
    args.stops = args.stops or (20 if args.quick else 100)
    r = asyncio.run(_run(args))
    rows = [("E-stop during the survey at 20x (the first)", f"{r['running_ms']:.1f} ms")]
    for name, label in (("quiet", "quiet"), ("strangers", f"{FLOOD_CLIENTS} clients without the token"),
                        ("operator", f"{FLOOD_CLIENTS} clients with the token")):
        s = r[name]
        rows.append((f"E-stop, {label}: p50 / p99 / max", f"{s['p50_ms']:.1f} / {s['p99_ms']:.1f} / {s['max_ms']:.1f} ms"))
    rows += [("flood answers without the token", str(r["strangers_answers"])),
             ("flood answers with the token", str(r["operator_answers"])),
             ("p99 ratio flooded / quiet (strangers, operator)",
              f"{r['strangers']['p99_ms'] / r['quiet']['p99_ms']:.2f}, {r['operator']['p99_ms'] / r['quiet']['p99_ms']:.2f}"),
             ("load average (1 min) start / end", f"{r['load_avg_1min_start']:.2f} / {r['load_avg_1min']:.2f}")]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    flat = {f"{n}_{k}": round(v, 2) for n in ("quiet", "strangers", "operator") for k, v in r[n].items()}
    flat.update(running_ms=round(r["running_ms"], 1), strangers_ratio_p99=round(r["strangers"]["p99_ms"] / r["quiet"]["p99_ms"], 2),
                operator_ratio_p99=round(r["operator"]["p99_ms"] / r["quiet"]["p99_ms"], 2),
                stops=r["stops"], load_avg_1min=round(r["load_avg_1min"], 2))
    print(json.dumps(flat))
    return 0


if __name__ == "__main__":
    sys.exit(main())
