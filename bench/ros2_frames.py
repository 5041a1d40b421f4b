"""Camera frames delivered between two processes, with the project's Fast DDS profile
(app/ros2/fastdds.xml) and with Fast DDS's defaults.

    python bench/ros2_frames.py [--quick] [--frames N] [--hz HZ]

A publisher process sends N frames at HZ on a best-effort topic (as realsense-ros does), each
stamped with its sequence number; this process counts the frames that arrived and the gaps in the
sequence. Frames: mono8 1280x720 (the colour camera), 16UC1 848x480 (depth), mono8 640x480 (a VGA
frame, smaller than Fast DDS's default shared-memory segment). Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import numpy as np  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402

from app.ros2 import convert  # noqa: E402
from app.ros2.node import PROFILE_VARIABLES, SENSOR_QOS, RosNode  # noqa: E402

FRAMES = {"mono8 1280x720": (720, 1280, np.uint8), "16UC1 848x480": (480, 848, np.uint16),
          "mono8 640x480": (480, 640, np.uint8)}
TOPIC = "/bench/image"


def publish(kind: str, count: int, hz: float) -> None:
    """The publisher's side: wait for the subscriber, then `count` frames at `hz`."""
    h, w, dtype = FRAMES[kind]
    ros = RosNode("bench_frames_pub")
    pub = ros.node.create_publisher(Image, TOPIC, SENSOR_QOS)
    deadline = time.monotonic() + 30.0
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)  # the subscriber's side of the discovery too
    a = np.zeros((h, w), dtype)
    t0 = time.monotonic()
    for i in range(count):
        a.flat[0] = i % 250
        pub.publish(convert.image_msg(a, float(i + 1), "bench"))
        time.sleep(max(0.0, t0 + (i + 1) / hz - time.monotonic()))
    time.sleep(1.0)  # the last frames on their way before the participant goes
    ros.close()


def measure(kind: str, count: int, hz: float, profile: bool, defaults: Path) -> dict:
    env = os.environ.copy()
    for v in PROFILE_VARIABLES:
        env.pop(v, None)
    if not profile:  # a profile file that changes nothing: Fast DDS's own defaults (app/ros2/node.py keeps out)
        env["FASTDDS_DEFAULT_PROFILES_FILE"] = str(defaults)
    env["ROS_DOMAIN_ID"] = str(random.randint(1, 200))
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r}); from bench.ros2_frames import publish; "
            f"publish({kind!r}, {count}, {hz})")
    # the subscriber runs in a child of its own too: Fast DDS reads the profile once per process
    sub_code = (f"import sys, json; sys.path.insert(0, {str(ROOT)!r}); from bench.ros2_frames import receive; "
                f"print(json.dumps(receive({count})))")
    sub = subprocess.Popen([sys.executable, "-c", sub_code], cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
    pub = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env)
    pub.wait(timeout=120 + count / hz)
    out, _ = sub.communicate(timeout=60)
    seqs = json.loads(out.strip().splitlines()[-1])
    ends = [0, *sorted(set(seqs)), count + 1]
    gaps = sum(1 for a, b in zip(ends, ends[1:]) if b > a + 1)  # runs of frames missing
    return {"frames": kind, "profile": "project" if profile else "Fast DDS default", "sent": count,
            "received": len(seqs), "gaps": gaps}


def receive(count: int) -> list[int]:
    """The subscriber's side: the sequence numbers that arrived, until the publisher has gone quiet."""
    ros = RosNode("bench_frames_sub")
    seqs: list[int] = []
    heard = [time.monotonic() + 30.0]  # first: discovery and the publisher's wait

    def on_image(msg: Image) -> None:
        seqs.append(int(convert.stamp_s(msg.header.stamp)))
        heard[0] = time.monotonic()

    ros.node.create_subscription(Image, TOPIC, on_image, SENSOR_QOS)
    while time.monotonic() - heard[0] < 3.0 and len(seqs) < count:
        time.sleep(0.1)
    ros.close()
    return seqs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="100 frames of each")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--hz", type=float, default=30.0)
    args = ap.parse_args()
    count = args.frames or (100 if args.quick else 300)
    load = os.getloadavg()[0]
    print(f"{'frames':16s} {'profile':>17s} {'sent':>5s} {'received':>8s} {'gaps':>5s}   ({args.hz:g} Hz, "
          f"load {load:.2f} on {os.cpu_count()} cores)")
    rows = []
    defaults = Path(tempfile.mkdtemp()) / "fastdds_defaults.xml"
    defaults.write_text('<?xml version="1.0"?>\n<dds xmlns="http://www.eprosima.com"><profiles>'
                        '<participant profile_name="unused"><rtps/></participant></profiles></dds>\n')
    for kind in FRAMES:
        for profile in (True, False):
            r = measure(kind, count, args.hz, profile, defaults)
            rows.append(r)
            print(f"{r['frames']:16s} {r['profile']:>17s} {r['sent']:5d} {r['received']:8d} {r['gaps']:5d}", flush=True)
    print(json.dumps({"hz": args.hz, "load_1min": round(load, 2),
                      "all_delivered_with_profile": all(r["received"] == r["sent"] for r in rows
                                                        if r["profile"] == "project"), "runs": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
