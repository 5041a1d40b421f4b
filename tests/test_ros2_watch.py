"""The watch's accepted fixes on ROS 2 (issue 24): `/<name>/uav_pose`, a
geometry_msgs/PoseWithCovarianceStamped in `map` stamped at the frame's capture, as a robot's own
robot_localization or AMCL takes it; heard by a plain rclpy subscriber in another process."""

from __future__ import annotations

import json
import math
import os
import queue
import subprocess
import sys
import textwrap
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from app.export.sampler import Reading, Sampler  # noqa: E402
from app.ros2.node import RosNode  # noqa: E402
from app.ros2.outputs import RosOutputs  # noqa: E402
from pipeline.pose_fusion import PoseFix  # noqa: E402
from app.mission.runner import safe_step  # noqa: E402
from tests.test_ros2 import _session, domain, free_udp_port, robots  # noqa: E402,F401  (domain: each test its own ROS_DOMAIN_ID)

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow

SUBSCRIBER = textwrap.dedent('''
    import json, math, rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    rclpy.init()
    node = rclpy.create_node("uav_pose_listener")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    def got(m):
        p, q = m.pose.pose.position, m.pose.pose.orientation
        print(json.dumps({"frame_id": m.header.frame_id, "stamp": m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec,
                          "x": p.x, "y": p.y, "yaw": 2 * math.atan2(q.z, q.w), "covariance": list(m.pose.covariance)}),
              flush=True)
    node.create_subscription(PoseWithCovarianceStamped, "/robot_1/uav_pose", got, qos)
    print(json.dumps({"subscribed": True}), flush=True)
    rclpy.spin(node)
''')


def _reading(t: float, fixes: dict) -> Reading:
    return Reading(t, {"T_map_uav": np.eye(4), "obstacle_cloud": np.zeros((0, 3)), "obstacle_version": 0,
                       "uav_fixes": fixes})


@pytest.mark.usefixtures("domain")
def test_each_accepted_fix_reaches_a_subscriber_in_another_process_stamped_at_capture():
    ros = RosNode("test_watch_outputs")
    outputs = RosOutputs(ros, ["robot_1"])
    sampler = Sampler(sink=outputs.add, images=None)
    try:
        with _subscriber() as lines:
            cov = np.diag([4e-4, 9e-4, 1e-3])
            first = PoseFix(41.25, 1.5, 0.75, 0.4, cov)
            sampler.add(_reading(42.0, {"robot_1": (1, first)}))
            got = json.loads(lines.get(timeout=120))
            assert got["frame_id"] == "map" and got["stamp"] == pytest.approx(41.25, abs=1e-6)
            assert (got["x"], got["y"]) == (pytest.approx(1.5), pytest.approx(0.75))
            assert got["yaw"] == pytest.approx(0.4, abs=1e-6)
            c = np.array(got["covariance"]).reshape(6, 6)
            assert (c[0, 0], c[1, 1], c[5, 5]) == (pytest.approx(4e-4), pytest.approx(9e-4), pytest.approx(1e-3))
            # the same fix sampled again is not published again; the next accepted one is
            sampler.add(_reading(43.0, {"robot_1": (1, first)}))
            sampler.add(_reading(44.0, {"robot_1": (2, PoseFix(43.5, 1.6, 0.8, 0.5, cov))}))
            again = json.loads(lines.get(timeout=120))
            assert again["stamp"] == pytest.approx(43.5, abs=1e-6) and again["x"] == pytest.approx(1.6)
            time.sleep(1.0)  # room for a wrong republication to arrive
            assert lines.empty()
    finally:
        ros.close()


@contextmanager
def _subscriber():
    """SUBSCRIBER in its own process, once subscribed: the queue of the lines it prints."""
    proc = subprocess.Popen([sys.executable, "-c", SUBSCRIBER], cwd=ROOT, env=os.environ.copy(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    try:
        assert json.loads(lines.get(timeout=120)) == {"subscribed": True}
        yield lines
    finally:
        proc.kill()
        proc.communicate(timeout=30)



# a quick survey and transit, the watch at once, the UGV at a third of its speed so that the
# exploration outlasts a few looks
WATCH = ("uav.watch=true", "uav.watch_min_sigma_m=0.0", "uav.watch_hover_s=2", "uav.speed_mps=0.3",
         "uav.transit_speed_mps=0.4", "planning.max_linear_mps=0.08", "mission.exploration_timeout_s=60")


def _position_variance(m) -> float:
    (u,) = m.status().ugvs
    return float(np.trace(np.asarray(u.belief_covariance)[:2, :2])) if u.belief_covariance is not None else math.nan


def _until(step, done, *, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not done():
        step()
        assert time.monotonic() < deadline, f"timed out after {timeout_s:.0f} s waiting for {what}"


@pytest.mark.usefixtures("domain")
def test_a_watched_mission_on_the_ros2_backend_fuses_its_fixes_and_publishes_each_on_uav_pose():
    """The robot side (`app robots`, its own process) and the console's mission on ROS 2: the watch
    flies on from the survey's hover, its fixes are fused into the UGV's belief, and each accepted
    one reaches a plain rclpy subscriber in a third process, stamped at its capture, with its
    covariance."""
    port = free_udp_port()
    with _subscriber() as lines:
        with robots("localization_single", port, extra=("--pace",)):
            _, session = _session("localization_single", port, *WATCH)
            m = session.mission
            fixes: dict[int, PoseFix] = {}  # robot_1's accepted fixes by their count, as the mission has them
            fused: list[tuple[float, float]] = []  # the belief's position variance just before and after each fix

            def step() -> None:
                before, var = m.status().watch.fixes_accepted, _position_variance(m)
                assert safe_step(m), m.snapshot().last_error
                session.observe(m)
                if m.status().watch.fixes_accepted > before:
                    fused.append((var, _position_variance(m)))
                fixes.update(dict(m.snapshot().uav_fixes.values()))

            def robot_side_up() -> bool:  # its process starts slowly on a loaded machine: launched once heard
                return all(c.ok for c in m.status().preflight if c.name not in ("battery", "endurance"))

            try:
                _until(step, robot_side_up, timeout_s=120, what="the preflight checks (link, estimate, camera, commands)")
                m.launch_survey()
                _until(step, lambda: m.snapshot().phase != "survey", timeout_s=400, what="the survey")
                assert m.snapshot().phase == "map_initialised", m.snapshot().last_error
                assert m._uav.link.phase == "hover" and m.status().watch.phase == "waiting"  # no landing
                m.start_exploration()
                _until(step, lambda: m.snapshot().phase != "exploration", timeout_s=400, what="the exploration's end")
                assert m.snapshot().phase == "done", m.snapshot().last_error
                w = session.report()["exploration"]["watch"]
                last = m.status().watch.last_fix
                assert not [e.message for e in m.events() if e.level == "error"]
            finally:
                session.close()
        assert w["legs_flown"] >= 1 and w["fixes_accepted"] >= 1 and w["fixes_rejected"] == 0, w
        assert w["phase"] == "landed" and "exploration ended" in w["why"], w
        assert sum(leg["accepted"] for leg in w["legs"]) == w["fixes_accepted"] == len(fixes) == len(fused)
        assert all(after < before for before, after in fused), fused  # each fix tightened the belief
        heard = [json.loads(lines.get(timeout=60)) for _ in fixes]
    # each accepted fix once, in order, as the mission fused it: stamped at its capture (the status's
    # newest fix the last), its pose, and its covariance over x, y, yaw in ROS's 6x6 (x y z roll pitch yaw)
    assert [h["stamp"] for h in heard] == pytest.approx([f.stamp_s for _, f in sorted(fixes.items())], abs=1e-6)
    assert heard[-1]["stamp"] == pytest.approx(last["stamp_s"], abs=1e-3) and last["accepted"]
    for h, (_, f) in zip(heard, sorted(fixes.items())):
        assert h["frame_id"] == "map" and (h["x"], h["y"]) == (pytest.approx(f.x), pytest.approx(f.y))
        assert math.remainder(h["yaw"] - f.yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
        c, fc = np.array(h["covariance"]).reshape(6, 6), np.asarray(f.covariance)
        ix = [0, 1, 5]
        assert np.allclose(c[np.ix_(ix, ix)], fc, rtol=0, atol=1e-12), (c, fc)
        assert np.allclose(np.delete(np.delete(c, ix, 0), ix, 1), 0.0) and fc[0, 0] > 0
