"""Hours of an idle console in minutes, with tracemalloc: what grows, and where it was allocated.

    nice -n 10 .venv/bin/python bench/console_idle_trace.py [--scenario full_two_ugvs] [--idle-s 120] [--rss-only]

The console's own parts in this process (Console, MissionRunner's step and observers, the status
sample, the 3D view's scene and panel on a real viser server, the event fan-out), with the mission
stepped as fast as the machine allows instead of at 1x: the status sampled every 50 ms and the 3D
view fed every 100 ms of mission time, as their threads do in wall time when `python -m app serve`
sits idle. tracemalloc starts after `--untraced-s` (at full speed: past the 600 s pose histories,
so every ring buffer is full); after `--warm-s` more a tracemalloc snapshot; after `--idle-s` more
another; the top allocation sites by traceback that grew between them are printed, with the lengths
of the console's own buffers. A full ring buffer replaces untraced entries with traced ones, so its
site shows a "growth" that is none: its length stays the same (printed); a leak's does not.
Long traced windows (`--warm-s` past 600 s) hide the ring buffers but cost hours on a loaded machine.
Last line: JSON.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import socket
import sys
import time
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's app/ (the venv's editable install may be another one)

from app.backends.sim import SimProvider  # noqa: E402
from app.config import load_config  # noqa: E402
from app.mission.runner import safe_step  # noqa: E402
from app.sim.scenario import load_scenario  # noqa: E402
from app.viz.panel import LiveView  # noqa: E402
from app.web.console import Console  # noqa: E402
from app.web.guard import OriginPolicy  # noqa: E402
from app.web.server import Broadcaster  # noqa: E402

STATUS_PERIOD_S = 0.05  # Console's status poller (20 Hz)
VIEW_PERIOD_S = 0.1  # LiveView's thread (10 Hz)
BROADCAST_PERIOD_S = 0.25


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def buffers(console: Console) -> dict[str, int]:
    """Lengths of the console's own growable buffers (what a leak would most likely be)."""
    m = console.mission
    link = m.link
    out = {"events": len(m._events), "uav_path": len(m._uav_path), "link_events": len(link.events),
           "link_pose_buffer": len(link.pose_buffer)}
    onboard = m.backend.cameras.onboard_poses()
    if onboard is not None:
        out["onboard_pose_buffer"] = len(onboard)
    rosbag = console.runner.session.rosbag
    if rosbag is not None:
        out["rosbag_messages"] = len(rosbag._messages)
    return out


class IdleConsole:
    def __init__(self, scenario: str, *, view: bool = True):
        config = load_config(None, [f"server.viser_port={_free_port()}"])
        self.console = Console(config, SimProvider(load_scenario(scenario)))
        self.live = None
        if view:
            self.live = LiveView(self.console, host="127.0.0.1", port=config.server.viser_port,
                                 policy=OriginPolicy.from_config(config.server))
            self.live._stop.set()  # its thread runs on wall time: this bench feeds it on mission time
            self.live._thread.join()
        self.broadcaster = Broadcaster(self.console)
        self._next = {"status": 0.0, "view": 0.0, "broadcast": 0.0}

    def run(self, sim_s: float) -> None:
        runner, session = self.console.runner, self.console.runner.session
        m = session.mission
        t_end = m.t + sim_s
        while m.t < t_end:
            safe_step(m)
            for observe in [session.observe, *runner.observers]:
                observe(m)
            t = m.t
            if t >= self._next["status"]:
                self._next["status"] = t + STATUS_PERIOD_S
                self.console.refresh_status()
            if self.live is not None and t >= self._next["view"]:
                self._next["view"] = t + VIEW_PERIOD_S
                self.live.step()
            if t >= self._next["broadcast"]:
                self._next["broadcast"] = t + BROADCAST_PERIOD_S
                self.broadcaster._poll()

    def close(self) -> None:
        if self.live is not None:
            self.live.server.stop()
        self.console.runner.session.close()


def rss_only(args) -> int:
    idle = IdleConsole(args.scenario, view=not args.no_view)
    try:
        idle.run(args.untraced_s)
        gc.collect()
        rss0, buf0, t0 = _rss_mb(), buffers(idle.console), time.perf_counter()
        idle.run(args.idle_s)
        gc.collect()
        rss1, buf1, t1 = _rss_mb(), buffers(idle.console), time.perf_counter()
    finally:
        idle.close()
    per_min = (rss1 - rss0) / (args.idle_s / 60)
    print(f"RSS {rss0:.1f} -> {rss1:.1f} MB over {args.idle_s:.0f} s of idle mission time ({per_min:+.3f} MB/min), "
          f"wall {t1 - t0:.0f} s; buffers {buf0} -> {buf1}")
    print(json.dumps({"scenario": args.scenario, "idle_s": args.idle_s, "rss_before_mb": round(rss0, 1),
                      "rss_after_mb": round(rss1, 1), "rss_mb_per_idle_min": round(per_min, 4),
                      "buffers_before": buf0, "buffers_after": buf1, "load_avg_1min": round(os.getloadavg()[0], 2)}))
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="full_two_ugvs")
    p.add_argument("--untraced-s", type=float, default=610.0,
                   help="mission time stepped before tracemalloc starts (at full speed) [s]")
    p.add_argument("--warm-s", type=float, default=5.0, help="mission time traced before the first snapshot [s]")
    p.add_argument("--idle-s", type=float, default=120.0, help="mission time between the snapshots [s]")
    p.add_argument("--top", type=int, default=12)
    p.add_argument("--frames", type=int, default=3, help="traceback depth kept by tracemalloc (deeper: slower)")
    p.add_argument("--no-view", action="store_true", help="without the viser server")
    p.add_argument("--rss-only", action="store_true",
                   help="no tracemalloc (its own tables swamp RSS): RSS and buffers after --untraced-s and after --idle-s more")
    args = p.parse_args()
    if args.rss_only:
        return rss_only(args)
    idle = IdleConsole(args.scenario, view=not args.no_view)
    try:
        idle.run(args.untraced_s)
        tracemalloc.start(args.frames)
        t0 = time.perf_counter()
        idle.run(args.warm_s)
        gc.collect()
        before, rss0, buf0 = tracemalloc.take_snapshot(), _rss_mb(), buffers(idle.console)
        t1 = time.perf_counter()
        idle.run(args.idle_s)
        gc.collect()
        after, rss1, buf1 = tracemalloc.take_snapshot(), _rss_mb(), buffers(idle.console)
        t2 = time.perf_counter()
    finally:
        idle.close()
    keep = [tracemalloc.Filter(False, tracemalloc.__file__)]
    stats = after.filter_traces(keep).compare_to(before.filter_traces(keep), "traceback")
    grown = [s for s in stats if s.size_diff > 0]
    print(f"mission time {args.warm_s:.0f} s -> +{args.idle_s:.0f} s idle, wall {t1 - t0:.0f} s + {t2 - t1:.0f} s")
    print(f"RSS {rss0:.1f} -> {rss1:.1f} MB; buffers {buf0} -> {buf1}")
    total = sum(s.size_diff for s in stats)
    print(f"traced memory change {total / 1e6:+.3f} MB ({total / 1e3 / (args.idle_s / 60):+.1f} kB per idle minute)")
    for s in grown[:args.top]:
        print(f"\n{s.size_diff / 1e3:+.1f} kB in {s.count_diff:+d} blocks (now {s.size / 1e3:.1f} kB):")
        for line in s.traceback.format(most_recent_first=True)[:2 * min(args.frames, 8)]:
            print("   ", line)
    top = [{"kb": round(s.size_diff / 1e3, 1), "blocks": s.count_diff,
            "at": f"{s.traceback[-1].filename}:{s.traceback[-1].lineno}"} for s in grown[:args.top]]
    print(json.dumps({"scenario": args.scenario, "idle_s": args.idle_s, "rss_before_mb": round(rss0, 1),
                      "rss_after_mb": round(rss1, 1), "traced_change_mb": round(total / 1e6, 3),
                      "buffers_before": buf0, "buffers_after": buf1, "top": top,
                      "load_avg_1min": round(os.getloadavg()[0], 2)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
