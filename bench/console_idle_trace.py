"""Hours of an idle console in minutes, with tracemalloc: what grows, and where it was allocated.

    nice -n 10 .venv/bin/python bench/console_idle_trace.py [--scenario full_two_ugvs] [--idle-s 120] [--rss-only]

The console's own parts in this process (Console, MissionRunner's step and observers, the status
sample, the 3D view's scene and panel on a real viser server, the event fan-out), with the mission
stepped as fast as the machine allows instead of at 1x: the status sampled every 50 ms and the 3D
view fed every 100 ms of mission time, as their threads do in wall time when `python -m app serve`
sits idle. tracemalloc starts after `--untraced-s` (at full speed: past the 600 s pose histories,
so every ring buffer is full); after `--warm-s` more a tracemalloc snapshot; after `--idle-s` more
another; the top allocation sites by traceback that grew between them are printed, with the lengths
of the console's own buffers and the camera frames rendered and delivered again in the window (at
rest, none rendered: app/sim/render.py FramePipeline.reuse_unchanged). A full ring buffer replaces untraced entries with traced ones, so its
site shows a "growth" that is none: its length stays the same (printed); a leak's does not.
Long traced windows (`--warm-s` past 600 s) hide the ring buffers but cost hours on a loaded machine.
`--survey`: the same over the survey of the largest arena (bench/console_memory.py's 100 x 100 m
scenario, its height, speed, colour rate and battery): `--untraced-s` of survey after the launch,
then the two snapshots. What grows there and is not bounded by the arena (the obstacle map, the
occupancy grids) is a leak; the buffers printed say which is which.
Last line: JSON.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import secrets
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

# the memory bench's arena and the load bench's helpers (bench/ is on sys.path when a bench runs as a script)
from console_load import _free_port, _rss_mb, ready  # noqa: E402
from console_memory import ARENA_HEIGHT_M, ARENA_SETS, ARENA_SPEED_MPS, battery_for, big_arena  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's app/ (the venv's editable install may be another one)

from app.backends.compose import SimProvider  # noqa: E402
from app.config import load_config  # noqa: E402
from app.mission.runner import safe_step  # noqa: E402
from app.sim.scenario import load_scenario  # noqa: E402
from app.viz.panel import LiveView  # noqa: E402
from app.console import Console  # noqa: E402
from app.web.guard import OriginPolicy  # noqa: E402
from app.web.server import Broadcaster  # noqa: E402

STATUS_PERIOD_S = 0.05  # Console's status poller (20 Hz)
VIEW_PERIOD_S = 0.1  # LiveView's thread (10 Hz)
BROADCAST_PERIOD_S = 0.25


def buffers(console: Console) -> dict[str, int]:
    """Lengths of the console's own growable buffers (what a leak would most likely be)."""
    m = console.mission
    snapshot = m.snapshot()
    link = m._uav.link  # a leak trace measures the ground link's own buffers
    out = {"events": len(m.events()), "uav_path": len(snapshot.uav_path), "link_events": len(link.events),
           "link_pose_buffer": len(link.pose_buffer), "obstacle_points": len(snapshot.obstacle_cloud)}
    onboard = console.runner.session.backend.cameras.onboard_poses()
    if onboard is not None:
        out["onboard_pose_buffer"] = len(onboard)
    rosbag = console.runner.session.rosbag
    if rosbag is not None:
        out["rosbag_messages"] = rosbag.messages
        out["rosbag_spool_kb"] = rosbag.spooled_bytes // 1000  # on disk, not in memory
    stream = console.recording()
    if stream is not None:
        out["recording_kb"] = stream.size() // 1000
    return out


class SteppedConsole:
    """The console's parts stepped on mission time in this process (see the module's docstring)."""

    def __init__(self, scenario: str, *sets: str, view: bool = True):
        self.tmp = tempfile.TemporaryDirectory(prefix="uavexp-trace-")
        config = load_config(None, [f"server.viser_port={_free_port()}", f'recording.dir="{self.tmp.name}"', *sets])
        self.provider = SimProvider(load_scenario(scenario))
        self.console = Console(config, self.provider)
        self.live = None
        if view:
            self.live = LiveView(self.console, host="127.0.0.1", port=config.server.viser_port,
                                 refusal=OriginPolicy.from_config(config.server).refusal,
                                 proxy_secret=secrets.token_urlsafe(24))
            self.live._stop.set()  # its thread runs on wall time: this bench feeds it on mission time
            self.live._thread.join()
        self.broadcaster = Broadcaster(self.console)
        self._next = {"status": 0.0, "view": 0.0, "broadcast": 0.0}

    def frames(self) -> dict[str, int]:
        """The simulator's camera frames so far: rendered (in process, in workers) and delivered again."""
        world = self.provider.world(self.console.runner.session.backend)
        assert world is not None  # the bench's console is on the simulator
        return dict(world.sim.frames.rendered)

    def shorten_histories(self, max_age_s: float) -> None:
        """The ground link's and the simulated PX4's 600 s pose histories cut to `max_age_s`, so
        that they are full before tracing starts without stepping 600 s first (a survey steps
        slowly): the ring buffers then show as what they are, and what still grows is the rest."""
        m = self.console.mission
        m._uav.link.pose_buffer.max_age_s = max_age_s
        onboard = self.console.runner.session.backend.cameras.onboard_poses()
        if onboard is not None:
            onboard.max_age_s = max_age_s

    def run(self, sim_s: float, *, until=None) -> None:
        """`sim_s` of mission time, or until `until(console)` holds."""
        runner, session = self.console.runner, self.console.runner.session
        m, clock = session.mission, session.backend.clock
        t_end = clock.now() + sim_s
        while clock.now() < t_end and not (until is not None and until(self.console)):
            safe_step(m)
            for observe in [session.observe, *runner.observers]:
                observe(m)
            t = clock.now()
            if t >= self._next["status"]:
                self._next["status"] = t + STATUS_PERIOD_S
                self.console.refresh_status()
            if self.live is not None and t >= self._next["view"]:
                self._next["view"] = t + VIEW_PERIOD_S
                self.live.step()
            if t >= self._next["broadcast"]:
                self._next["broadcast"] = t + BROADCAST_PERIOD_S
                self.broadcaster._poll()

    def launch_survey(self, timeout_s: float = 60.0) -> None:
        """As the operator does: once the preflight passes (the camera's frames arrive, the vehicle is heard)."""
        self.run(timeout_s, until=lambda c: ready(c.refresh_status()))
        self.console.launch_survey()

    def close(self) -> None:
        if self.live is not None:
            self.live.server.stop()
        self.console.runner.session.close()
        self.console.records.close()
        self.tmp.cleanup()


def open_console(args) -> SteppedConsole:
    """The console on `--scenario`, or with `--survey` on the big arena with its survey launched."""
    sets: list[str] = []
    scenario = args.scenario
    if args.survey:
        arena = big_arena(Path(tempfile.mkdtemp(prefix="uavexp-arena-")) / "arena_100m.toml",
                          height_m=ARENA_HEIGHT_M, speed_mps=ARENA_SPEED_MPS)
        capacity_mah, _ = battery_for(arena)
        # the scenario's height and speed, as `app serve --scenario` takes them
        sets = [*ARENA_SETS, f"uav.height_m={ARENA_HEIGHT_M}", f"uav.speed_mps={ARENA_SPEED_MPS}",
                f"sim.px4.bat_capacity_mah={capacity_mah}"]
        scenario = str(arena)
    stepped = SteppedConsole(scenario, *sets, view=not args.no_view)
    if args.history_s is not None:
        stepped.shorten_histories(args.history_s)
    if args.survey:
        stepped.launch_survey()
    return stepped


def _window(args) -> str:
    return "survey" if args.survey else "idle"


def rss_only(args) -> int:
    stepped = open_console(args)
    try:
        stepped.run(args.untraced_s)
        gc.collect()
        rss0, buf0, t0, sim0 = _rss_mb(os.getpid()), buffers(stepped.console), time.perf_counter(), stepped.console.mission.snapshot().t
        frames0 = stepped.frames()
        stepped.run(args.idle_s)
        gc.collect()
        rss1, buf1, t1 = _rss_mb(os.getpid()), buffers(stepped.console), time.perf_counter()
        frames = _frames_since(frames0, stepped.frames())
        sim_s, phase = stepped.console.mission.snapshot().t - sim0, stepped.console.mission.snapshot().phase
    finally:
        stepped.close()
    per_min = (rss1 - rss0) / (sim_s / 60)
    print(f"RSS {rss0:.1f} -> {rss1:.1f} MB over {sim_s:.0f} s of {_window(args)} mission time ({per_min:+.3f} MB/min), "
          f"wall {t1 - t0:.0f} s, phase {phase}; buffers {buf0} -> {buf1}; camera frames {frames}")
    print(json.dumps({"scenario": "arena_100m" if args.survey else args.scenario, "window": _window(args),
                      "sim_s": round(sim_s, 1), "phase_after": phase, "rss_before_mb": round(rss0, 1),
                      "rss_after_mb": round(rss1, 1), "rss_mb_per_sim_min": round(per_min, 4),
                      "buffers_before": buf0, "buffers_after": buf1, "frames": frames,
                      "load_avg_1min": round(os.getloadavg()[0], 2)}))
    return 0


def _frames_since(before: dict[str, int], after: dict[str, int]) -> dict[str, int]:
    return {k: after[k] - before[k] for k in after}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="full_two_ugvs")
    p.add_argument("--survey", action="store_true", help="the big arena's survey instead of an idle console")
    p.add_argument("--untraced-s", type=float, default=610.0,
                   help="mission time stepped before tracemalloc starts (at full speed) [s]")
    p.add_argument("--warm-s", type=float, default=5.0, help="mission time traced before the first snapshot [s]")
    p.add_argument("--idle-s", type=float, default=120.0, help="mission time between the snapshots [s]")
    p.add_argument("--top", type=int, default=12)
    p.add_argument("--frames", type=int, default=3, help="traceback depth kept by tracemalloc (deeper: slower)")
    p.add_argument("--no-view", action="store_true", help="without the viser server")
    p.add_argument("--history-s", type=float, default=None,
                   help="cut the 600 s pose histories to this [s] (then a short --untraced-s fills them)")
    p.add_argument("--rss-only", action="store_true",
                   help="no tracemalloc (its own tables swamp RSS): RSS and buffers after --untraced-s and after --idle-s more")
    args = p.parse_args()
    if args.rss_only:
        return rss_only(args)
    stepped = open_console(args)
    try:
        stepped.run(args.untraced_s)
        tracemalloc.start(args.frames)
        t0 = time.perf_counter()
        stepped.run(args.warm_s)
        gc.collect()
        before, rss0, buf0 = tracemalloc.take_snapshot(), _rss_mb(os.getpid()), buffers(stepped.console)
        t1, sim0, frames0 = time.perf_counter(), stepped.console.mission.snapshot().t, stepped.frames()
        stepped.run(args.idle_s)
        gc.collect()
        after, rss1, buf1 = tracemalloc.take_snapshot(), _rss_mb(os.getpid()), buffers(stepped.console)
        frames = _frames_since(frames0, stepped.frames())
        t2, sim_s, phase = time.perf_counter(), stepped.console.mission.snapshot().t - sim0, stepped.console.mission.snapshot().phase
    finally:
        stepped.close()
    keep = [tracemalloc.Filter(False, tracemalloc.__file__)]
    stats = after.filter_traces(keep).compare_to(before.filter_traces(keep), "traceback")
    grown = [s for s in stats if s.size_diff > 0]
    print(f"mission time {args.warm_s:.0f} s -> +{sim_s:.0f} s {_window(args)} (phase {phase} after), "
          f"wall {t1 - t0:.0f} s + {t2 - t1:.0f} s")
    print(f"RSS {rss0:.1f} -> {rss1:.1f} MB; buffers {buf0} -> {buf1}; camera frames {frames}")
    total = sum(s.size_diff for s in stats)
    print(f"traced memory change {total / 1e6:+.3f} MB ({total / 1e3 / (sim_s / 60):+.1f} kB per mission minute)")
    for s in grown[:args.top]:
        print(f"\n{s.size_diff / 1e3:+.1f} kB in {s.count_diff:+d} blocks (now {s.size / 1e3:.1f} kB):")
        for line in s.traceback.format(most_recent_first=True)[:2 * min(args.frames, 8)]:
            print("   ", line)
    top = [{"kb": round(s.size_diff / 1e3, 1), "blocks": s.count_diff,
            "at": f"{s.traceback[-1].filename}:{s.traceback[-1].lineno}"} for s in grown[:args.top]]
    print(json.dumps({"scenario": "arena_100m" if args.survey else args.scenario, "window": _window(args),
                      "sim_s": round(sim_s, 1), "phase_after": phase, "rss_before_mb": round(rss0, 1),
                      "rss_after_mb": round(rss1, 1), "traced_change_mb": round(total / 1e6, 3),
                      "traced_kb_per_sim_min": round(total / 1e3 / (sim_s / 60), 1),
                      "buffers_before": buf0, "buffers_after": buf1, "frames": frames, "top": top,
                      "load_avg_1min": round(os.getloadavg()[0], 2)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
