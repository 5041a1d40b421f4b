"""The console's recordings, per sample: what the MCAP recording (app/export/mcap_sink.py) and the
rosbag2 (app/export/rosbag.py) cost the stepping thread, and what they hold, for one mission.

    nice -n 10 .venv/bin/python bench/recording.py [--scenario NAME] [--max-sim-s S] [--repeat N]
        [--root CHECKOUT ...]

Flies `--scenario` headless once (survey, then exploration), taking the sampler's readings
(app/export/sampler.py `read_mission`) at its fastest rate as the console would; then, for this
checkout and each `--root` (another checkout: the A/B in one run, on the same readings), feeds
them to both sinks as the console does (an MCAP recording and a rosbag2 side by side) `--repeat`
times in a child process of that checkout, and gives the best wall time per reading, and a digest
of what each recording decodes to: the MCAP file's messages (topic, log time, data) read back with
`mcap`, the rosbag2's (topic, time, CDR) with `rosbags` from the bag `zip_bytes` writes. Equal
digests: the checkouts record the same messages, byte for byte. Last line: JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import json
import math
import os
import pickle
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
EPOCH_NS = 1_700_000_000_000_000_000  # a fixed time base: the MCAP files of two runs compare byte for byte
# the snapshot's fields the sampler records (Sampler.add): the readings keep only these
SAMPLED = ("T_map_uav", "ugv_truth", "ugv_pose_estimate_live", "uav_fixes", "obstacle_cloud", "obstacle_version",
           "frontiers", "merged_map", "map_version", "uav_path", "paths")


def capture(scenario_name: str, max_sim_s: float) -> list:
    """The readings of one headless mission at the sampler's fastest rate, while it is recorded."""
    from app.backends.compose import SimProvider
    from app.backends.sim import load_scenario
    from app.config import load_config
    from app.export.sampler import read_mission
    from app.mission.events import RECORDED
    from app.mission.runner import run_to_end
    from app.session import open_session

    scenario = load_scenario(scenario_name)
    config = load_config(None, scenario.site().config_overrides())
    session = open_session(SimProvider(scenario), config, seed=1)
    period = 1.0 / config.recording.rates().get("pose_hz", 10.0)
    readings: list = []
    state = {"next_t": -math.inf, "since": 0}

    def observe(mission) -> None:
        view = mission.snapshot()
        if view.phase in RECORDED and view.t >= state["next_t"] - 1e-9:
            state["next_t"] = view.t + period
            r = read_mission(mission, view, since=state["since"])
            if r.events:
                state["since"] = r.events[-1].seq + 1
            readings.append(dataclasses.replace(r, snapshot={k: r.snapshot.get(k) for k in SAMPLED},
                                                sensors=images_when_due(r.t, r.sensors)))

    image_period = 1.0 / config.recording.image_hz
    last: dict[str, tuple[float, tuple]] = {}  # camera -> (time, version) of its last recorded image

    def images_when_due(t: float, sensors):
        """The sensors with each camera's pixels only where the sampler records an image (its rule:
        the image period passed and a new frame); a 1 x 1 frame elsewhere keeps the readings small."""
        kept = {}
        for name, frame, pixels in (("color", sensors.color, "image"), ("depth", sensors.depth, "depth")):
            if frame is None:
                continue
            version = (frame.stamp_s, frame.seq)
            before = last.get(name)
            if before is None or (t - before[0] >= image_period - 1e-9 and version != before[1]):
                last[name] = (t, version)
            else:
                array = getattr(frame, pixels)
                kept[name] = dataclasses.replace(frame, **{pixels: np.zeros((1, 1) + array.shape[2:], array.dtype)})
        return dataclasses.replace(sensors, **kept)

    try:
        session.mission.launch_survey()
        run_to_end(session.mission, max_sim_s=max_sim_s, observers=[observe])
    finally:
        session.close()
    return readings


def replay(readings_path: str, repeat: int) -> dict:
    """(In the checkout under test.) The readings through both sinks, timed; the recordings' digests."""
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    from app.config import load_config
    from app.export.mcap_sink import McapStream
    from app.export.rosbag import RosbagRecorder
    from app.export.sampler import Sampler

    with open(readings_path, "rb") as f:
        readings = pickle.load(f)
    config = load_config(None, []).recording
    best = math.inf
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeat):
            path = Path(tmp) / f"run{k}.mcap"
            stream = McapStream(path, max_bytes=1 << 40, max_duration_s=math.inf, epoch_ns=EPOCH_NS)
            mcap_sampler = Sampler.from_config(config, stream.add)
            rosbag = RosbagRecorder(config)
            t0 = time.perf_counter()
            for r in readings:
                mcap_sampler.add(r)
                rosbag.sampler.add(r)
            best = min(best, time.perf_counter() - t0)
            stream.finish()
        digest = hashlib.sha256()
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
                digest.update(channel.topic.encode() + message.log_time.to_bytes(8, "little") + message.data)
        mcap_digest, mcap_messages = digest.hexdigest()[:16], stream.messages
        bag_dir = Path(tmp) / "bag"
        with zipfile.ZipFile(io.BytesIO(rosbag.zip_bytes("bag"))) as z:
            z.extractall(tmp)
        rosbag.close()
        digest = hashlib.sha256()
        with AnyReader([bag_dir]) as reader:
            for connection, t_ns, raw in reader.messages():
                digest.update(connection.topic.encode() + t_ns.to_bytes(8, "little") + raw)
    return {"readings": len(readings), "best_s": best, "us_per_reading": 1e6 * best / len(readings),
            "mcap_messages": mcap_messages, "mcap_digest": mcap_digest, "rosbag_messages": rosbag.messages,
            "rosbag_digest": digest.hexdigest()[:16]}


def run_in(root: Path, readings_path: str, repeat: int) -> dict:
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "recording.py"), "--replay", readings_path,
                          "--repeat", str(repeat)], cwd=root, env={**os.environ, "PYTHONPATH": str(root)},
                         capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="rooms_three_ugvs")
    p.add_argument("--max-sim-s", type=float, default=600.0, help="the mission's cap [simulated s]")
    p.add_argument("--repeat", type=int, default=3, help="replays per checkout (the best is given)")
    p.add_argument("--root", action="append", default=[], help="another checkout to replay the same readings in")
    p.add_argument("--replay", default=None, help=argparse.SUPPRESS)  # the child's part
    args = p.parse_args()
    if args.replay:
        print(json.dumps(replay(args.replay, args.repeat)))
        return 0
    sys.path.insert(0, str(ROOT))
    load = [os.getloadavg()[0]]
    readings = capture(args.scenario, args.max_sim_s)
    with tempfile.NamedTemporaryFile(suffix=".pickle", delete=False) as f:
        pickle.dump(readings, f)
    try:
        results = {"this": run_in(ROOT, f.name, args.repeat)}
        for root in args.root:
            results[root] = run_in(Path(root).resolve(), f.name, args.repeat)
    finally:
        os.unlink(f.name)
    load.append(os.getloadavg()[0])
    for name, r in results.items():
        print(f"{name}: {r['readings']} readings, {r['us_per_reading']:.0f} us each (best of {args.repeat}); "
              f"MCAP {r['mcap_messages']} messages {r['mcap_digest']}, rosbag2 {r['rosbag_messages']} messages "
              f"{r['rosbag_digest']}")
    print(f"load average (1 min) start / end: {load[0]:.2f} / {load[1]:.2f}")
    print(json.dumps({"scenario": args.scenario, "results": results, "load_avg_1min": load}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
