"""How long a replay takes to open and to scrub, and what its index holds, on a long recording.

Writes a synthetic recording at the console's default rates (app/config.py [recording]) through
the real McapStream, `--hours` of mission time: /tf for the UAV and `--ugvs` UGVs (truth and own
pose) at 10 Hz, their initial poses, the obstacle cloud (`--points`) every 5 s, the merged map
every 2 s, /console/status at 1 Hz and /console/report every 5 s; then opens it with
RecordingIndex and asks for the state at evenly spread times, and at times close together (a drag
of the seek bar).

    .venv/bin/python -m bench.replay_index --hours 1
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from app.export.console_topics import REPORT_SCHEMA, REPORT_TOPIC, STATUS_SCHEMA, STATUS_TOPIC
from app.export.mcap_sink import McapStream
from app.samples import CloudSample, GridSample, JsonSample, PoseSample, TransformSample
from app.replay.reader import RecordingIndex
from pipeline.frames import GridMap, pose2d


def write(path: Path, *, hours: float, ugvs: int, points: int) -> int:
    stream = McapStream(path, max_bytes=int(100e9), max_duration_s=hours * 3600 + 1)
    rng = np.random.default_rng(0)
    grid = GridMap((-0.5, -0.5), 0.05, 100, 80)
    cloud = rng.uniform(0, 4, (points, 3)).astype(np.float32)
    report = {"phase": "exploration", "config": {f"k{i}": i for i in range(200)},
              "localization": {"ugvs": [{"name": f"robot_{k}", "position_error_m": 0.01} for k in range(ugvs)]},
              "exploration": {"coverage": 0.5}, "obstacles": {"detected_count": 3}}
    steps = int(hours * 3600 * 10)
    for i in range(steps):
        t = i / 10
        stream.add(TransformSample(t, "map", "uav/base_link", pose2d(np.sin(t), np.cos(t), t)))
        for k in range(ugvs):
            stream.add(TransformSample(t, "map", f"robot_{k}/ground_truth", pose2d(k, t % 4, 0.0)))
            stream.add(TransformSample(t, "map", f"robot_{k}/base_link", pose2d(k, t % 4, 0.0)))
        if i % 10 == 0:
            stream.add(JsonSample(t, STATUS_TOPIC, STATUS_SCHEMA, {"phase": "exploration", "sim_time_s": t,
                                                                  "ugvs": [{"name": f"robot_{k}"} for k in range(ugvs)]}))
            for k in range(ugvs):
                stream.add(PoseSample(t, f"/robot_{k}/initial_pose", "map", pose2d(k, 0.0, 0.0)))
        if i % 20 == 0:
            stream.add(GridSample(t, "/map", "map", grid, rng.integers(-1, 101, grid.shape).astype(np.int8)))
        if i % 50 == 0:
            report["exploration"]["coverage"] = i / steps
            stream.add(JsonSample(t, REPORT_TOPIC, REPORT_SCHEMA, json.loads(json.dumps(report))))
            stream.add(CloudSample(t, "/obstacles", "map", cloud, (30, 200, 60, 255)))
    stream.finish()
    return stream.messages


def rss_mb() -> float:
    """This process's resident memory now [MB] (Linux)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--ugvs", type=int, default=3)
    ap.add_argument("--points", type=int, default=20000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "long.mcap"
        t0 = time.perf_counter()
        n = write(path, hours=args.hours, ugvs=args.ugvs, points=args.points)
        wrote = time.perf_counter() - t0
        rss0 = rss_mb()
        t0 = time.perf_counter()
        index = RecordingIndex(path)
        opened = time.perf_counter() - t0
        rss1 = rss_mb()
        spread, drag = [], []
        for t in np.linspace(0, index.duration_s, 50):
            t0 = time.perf_counter()
            index.state(t)
            spread.append(time.perf_counter() - t0)
        for t in np.linspace(600, 610, 50):
            t0 = time.perf_counter()
            index.state(t)
            drag.append(time.perf_counter() - t0)
        print(json.dumps({
            "hours": args.hours, "messages": n, "file_mb": round(path.stat().st_size / 1e6, 1),
            "write_s": round(wrote, 1), "open_s": round(opened, 2),
            "rss_growth_mb_open": round(rss1 - rss0, 1),
            "state_ms_spread": {"median": round(1e3 * float(np.median(spread)), 1), "max": round(1e3 * max(spread), 1)},
            "state_ms_drag": {"median": round(1e3 * float(np.median(drag)), 1), "max": round(1e3 * max(drag), 1)},
            "index_topics": len(index.topics), "series": len(index.series)}, indent=1))
        index.close()


if __name__ == "__main__":
    main()
