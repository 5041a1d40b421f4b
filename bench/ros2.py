"""The mission in process against across processes (`app robots` + the ROS 2 backend), and what
crosses the wire.

    python bench/ros2.py [--quick] [--scenario NAME ...] [--speeds 2,4,8]

Per scenario: the embedded simulator in this process, then `python -m app robots` in another
process at each speed with the console's mission here on the ros2 backend (DDS on this machine,
MAVLink on loopback UDP): success, localization error, obstacles found, collisions. Across
processes also: latency from a depth frame's capture to its obstacles on /uav/obstacles (mission
time: camera latency + queueing + processing), and bytes per second of mission time per UGV
(scan + odom) and for the cameras (images + camera_info), counted from the serialized messages.
Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ["ROS_DOMAIN_ID"] = str(random.randint(1, 200))

from nav_msgs.msg import Odometry  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, LaserScan, PointCloud2  # noqa: E402

from app.sweep.task import run_scenario  # noqa: E402
from app.config import load_config  # noqa: E402
from app.ros2 import convert  # noqa: E402
from app.backends.compose import Ros2Provider  # noqa: E402
from app.ros2.node import CLOCK_QOS, LATCHED_QOS, SENSOR_QOS, RosNode  # noqa: E402
from app.session import open_session, run_headless  # noqa: E402
from app.sim.robots import RemoteTruth  # noqa: E402
from app.sim.scenario import load_scenario  # noqa: E402


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Wire:
    """Serialized bytes per topic, and /uav/obstacles stamps against the /clock at arrival."""

    def __init__(self, ugvs: list[str]):
        self.ros = RosNode("bench_wire")
        self.bytes: dict[str, int] = defaultdict(int)
        self.latency: list[float] = []
        self.clock = 0.0
        self._last_cloud = b""
        n = self.ros.node
        # the colour topic the console takes (ros2.color_transport auto: the robot side's compressed one);
        # a subscriber of the raw one here would have the robot side send both
        topics = {"/camera/camera/color/image_raw/compressed": CompressedImage,
                  "/camera/camera/color/camera_info": CameraInfo,
                  "/camera/camera/depth/image_rect_raw": Image, "/camera/camera/depth/camera_info": CameraInfo}
        for u in ugvs:
            topics[f"/{u}/scan"], topics[f"/{u}/odom"] = LaserScan, Odometry
        for topic, msg_type in topics.items():
            n.create_subscription(msg_type, topic, lambda raw, t=topic: self._count(t, raw), SENSOR_QOS, raw=True)
        n.create_subscription(Clock, "/clock", lambda m: setattr(self, "clock", convert.stamp_s(m.clock)), CLOCK_QOS)
        n.create_subscription(PointCloud2, "/uav/obstacles", self._cloud, LATCHED_QOS)

    def _count(self, topic: str, raw: bytes) -> None:
        self.bytes[topic] += len(raw)

    def _cloud(self, msg: PointCloud2) -> None:
        # a new cloud only: the same one published again is stamped at its republication
        if msg.width and bytes(msg.data) != self._last_cloud:
            self._last_cloud = bytes(msg.data)
            self.latency.append(self.clock - convert.stamp_s(msg.header.stamp))


def across(name: str, speed: float, explore: bool, *, robot_args: tuple[str, ...] = ()) -> dict:
    """One mission across processes; `robot_args`: more for `app robots` (e.g. --pace)."""
    s = load_scenario(name)
    port = _port()
    overrides = s.site().config_overrides() + ["mission.backend=ros2", f"mavlink.connection=udpin:127.0.0.1:{port}",
                                               f"mission.explore={str(explore).lower()}"]
    log_path = Path(tempfile.gettempdir()) / f"bench_robots_{name}_{speed:g}.log"
    with open(log_path, "w") as log_file:
        proc = subprocess.Popen([sys.executable, "-m", "app", "robots", "--scenario", name, "--speed", str(speed),
                                 "--set", f"sim.px4.connection=udpout:127.0.0.1:{port}", *robot_args], cwd=ROOT,
                                stdout=log_file, stderr=subprocess.STDOUT)
    wire = Wire([u.name for u in s.ugvs])
    session = open_session(Ros2Provider(s.site(), truth=RemoteTruth(s)), load_config(None, overrides))

    def watch() -> None:  # a robot side that exits ends the run instead of leaving it to time out
        proc.wait()
        if session.mission.snapshot().phase in ("idle", "survey", "exploration"):
            session.mission.crash(RuntimeError(f"the robot side exited ({proc.returncode}); see {log_path}"))

    threading.Thread(target=watch, daemon=True).start()
    try:
        r = run_headless(session, max_sim_s=3600)
    finally:
        session.close()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        wire.ros.close()
    sim_s = max(r["sim_time_s"], 1e-9)
    per_ugv = [sum(v for k, v in wire.bytes.items() if k.startswith(f"/{u.name}/")) / sim_s for u in s.ugvs]
    cameras = sum(v for k, v in wire.bytes.items() if k.startswith("/camera/")) / sim_s
    return {**_row(r), "speed": speed, "latency_median_s": _q(wire.latency, 0.5), "latency_p99_s": _q(wire.latency, 0.99),
            "ugv_bytes_per_s": round(statistics.mean(per_ugv)) if per_ugv else 0, "camera_bytes_per_s": round(cameras)}


def _q(values: list[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    return round(v[min(len(v) - 1, int(q * len(v)))], 3)


def _row(r: dict) -> dict:
    ex = r["exploration"] or {}
    loc = r["localization"]["mean_position_error_m"]
    return {"success": r["success"]["all"] if r["exploration"] else r["success"]["ugvs_localized"],
            "phase": r["phase"], "loc_cm": None if loc is None else round(100 * loc, 2),
            "obstacles": r["obstacles"]["detected_count"], "collisions": ex.get("collisions"),
            "coverage": ex.get("coverage"), "iou": ex.get("map_iou"), "wall_s": r["wall_time_s"],
            "rtf": r["real_time_factor"], "last_error": r["last_error"],
            "readings": {u["name"]: u["readings"] for u in r["localization"]["ugvs"]},
            "frames_received": sum(f["received"] for f in r["frames"]),
            "frames_dropped": sum(f["lost"] + f["late"] for f in r["frames"])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="localization_single, survey only, one speed")
    ap.add_argument("--scenario", action="append", default=None)
    ap.add_argument("--speeds", default=None, help="comma-separated robot-side speeds")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    names = args.scenario or (["localization_single"] if args.quick else ["localization_single", "full_two_ugvs"])
    speeds = [float(v) for v in (args.speeds or ("4" if args.quick else "2,4,8,12")).split(",")]
    explore = not args.quick
    rows = []
    print(f"{'scenario':22s} {'where':>9s} {'speed':>5s} {'ok':>3s} {'loc cm':>6s} {'obst':>4s} {'coll':>4s} "
          f"{'wall s':>6s} {'lat med':>7s} {'lat p99':>7s} {'UGV B/s':>8s} {'cam B/s':>9s}")
    for name in names:
        s = load_scenario(name)
        config = load_config(None, s.site().config_overrides() + [f"mission.explore={str(explore).lower()}"])
        runs = [{"scenario": name, "where": "in-proc", "speed": None, **_row(run_scenario(config, s))}]
        for speed in speeds:
            runs.append({"scenario": name, "where": "across", **across(name, speed, explore)})
        for r in runs:
            print(f"{name:22s} {r['where']:>9s} {r['speed'] or '':>5} {'yes' if r['success'] else 'no':>3s} "
                  f"{r['loc_cm'] if r['loc_cm'] is not None else float('nan'):6.2f} {r['obstacles'] or 0:4d} "
                  f"{r['collisions'] if r['collisions'] is not None else -1:4d} {r['wall_s']:6.1f} "
                  f"{r.get('latency_median_s') or float('nan'):7.3f} {r.get('latency_p99_s') or float('nan'):7.3f} "
                  f"{r.get('ugv_bytes_per_s', 0):8d} {r.get('camera_bytes_per_s', 0):9d}", flush=True)
        rows += runs
    ok_speeds = [r["speed"] for r in rows if r["where"] == "across" and r["success"]]
    lat = [r["latency_median_s"] for r in rows if r.get("latency_median_s") is not None]
    print(json.dumps({"quick": args.quick, "max_speed_succeeding": max(ok_speeds) if ok_speeds else None,
                      "all_in_process_success": all(r["success"] for r in rows if r["where"] == "in-proc"),
                      "latency_median_s": statistics.median(lat) if lat else None, "runs": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
