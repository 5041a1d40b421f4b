"""What a nav2 and RViz user meets: the obstacle cloud marked by a costmap-like consumer (nav2's
ObstacleLayer rules, tests/nav2_costmap.py) with the README's observation source, in process on
the serialized messages and across processes by a late volatile subscriber; the UGV names in the
MarkerArray; the topic watchdog counting from each subscription; the simulated LiDAR's dropped
beams as REP-117's "no measurement".

Every ROS test runs on its own random ROS_DOMAIN_ID with discovery kept on this machine.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from geometry_msgs.msg import PoseWithCovarianceStamped, Twist  # noqa: E402
from nav_msgs.msg import Odometry as OdometryMsg  # noqa: E402
from sensor_msgs.msg import LaserScan as LaserScanMsg  # noqa: E402
from visualization_msgs.msg import Marker  # noqa: E402

from app.backends.compose import SimProvider  # noqa: E402
from app.config import SimUgvConfig, load_config  # noqa: E402
from app.interfaces import Odometry  # noqa: E402
from app.export.sampler import Sampler  # noqa: E402
from app.ros2 import backend as ros_backend, convert  # noqa: E402
from app.ros2.cdr import TYPESTORE, ros_message  # noqa: E402
from app.ros2.node import RosNode  # noqa: E402
from app.ros2.outputs import MARKING_TOPIC, MARKING_Z_M, RosOutputs, marking_sample  # noqa: E402
from app.samples import OBSTACLES_TOPIC, CloudSample, LogSample, OdometrySample, PoseSample  # noqa: E402
from app.session import open_session, run_headless  # noqa: E402
from app.sim.lidar import Lidar  # noqa: E402
from app.sim.scenario import load_scenario  # noqa: E402
from pipeline.frames import invert, pose2d  # noqa: E402
from pipeline.occupancy import LogOddsGrid, scan_points  # noqa: E402
from tests.console_server import FAST, wait_for  # noqa: E402
from tests.nav2_costmap import (GLOBAL_SOURCE, LOCAL_SOURCE, Costmap, cloud_points, lethal,  # noqa: E402
                                readme_source)
from tests.test_ros2 import domain  # noqa: E402,F401  (each test its own ROS_DOMAIN_ID)
from tests.test_sim_geometry import world_with  # noqa: E402  (the closed 4 x 3 m arena of the geometry tests)

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def holes():
    """The `holes` survey flown in process: (the console's obstacle cloud sample, robot_1's
    estimate (x, y, yaw), the scenario)."""
    scenario = load_scenario("holes")
    overrides = [o for o in FAST if not o.startswith("sim.world.speed")]  # as fast as it goes
    session = open_session(SimProvider(scenario), load_config(None, scenario.site().config_overrides() + overrides
                                                              + ["mission.explore=false"]))
    try:
        report = run_headless(session, max_sim_s=600)
        assert report["phase"] == "map_initialised", report["events"]
        sampler = Sampler(images=None)
        sampler.observe(session.mission, final=True)
        cloud = [s for s in sampler.samples() if isinstance(s, CloudSample) and s.topic == OBSTACLES_TOPIC][-1]
        return cloud, session.mission.snapshot().ugv_estimate["robot_1"], scenario
    finally:
        session.close()


def _decoded(s: CloudSample):
    m = ros_message(s)
    assert m is not None
    msg = TYPESTORE.deserialize_cdr(m.cdr, m.msgtype)
    return m.topic, msg, cloud_points(msg.fields, msg.data, msg.point_step, msg.width, msg.height, msg.is_bigendian)


def _in_hole(points: np.ndarray, hole) -> np.ndarray:
    """Which points (N, 3) lie over the hole's footprint (its rotated rectangle)."""
    c, s = math.cos(math.radians(hole.yaw_deg)), math.sin(math.radians(hole.yaw_deg))
    d = points[:, :2] - np.asarray(hole.center)
    u, v = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    return (np.abs(u) <= hole.size[0] / 2) & (np.abs(v) <= hole.size[1] / 2)


def test_every_obstacle_and_hole_the_survey_found_is_marked_by_nav2s_obstacle_layer(holes):
    cloud, (x, y, yaw), scenario = holes
    found = np.asarray(cloud.points, float)
    truth_holes = [o for o in scenario.obstacles if o.kind == "hole"]
    assert len(truth_holes) == 3 and all(_in_hole(found, h).sum() >= 10 for h in truth_holes)  # the survey found them
    assert (found[:, 2] < 0).sum() > 100  # the holes' points lie below the floor in the 3D cloud

    readme = readme_source()
    assert (readme["topic"], readme["data_type"], readme["marking"], readme["clearing"]) == \
        (MARKING_TOPIC, "PointCloud2", True, False)
    assert GLOBAL_SOURCE.max_obstacle_height == 2.0 and GLOBAL_SOURCE.min_obstacle_height == 0.0  # the default
    topic, msg, pts = _decoded(marking_sample(cloud))
    assert topic == MARKING_TOPIC and msg.header.frame_id == "map" and len(pts) == len(found)
    assert np.allclose(pts[:, :2], found[:, :2], atol=1e-6) and np.all(pts[:, 2] == np.float32(MARKING_Z_M))

    # the global costmap (frame map, over the site): every point the console found is LETHAL
    area = scenario.site().area
    site = Costmap((-0.5, -0.5), (round((area[0] + 1.0) / 0.05), round((area[1] + 1.0) / 0.05)))
    robot = pose2d(x, y, yaw)  # TF's map -> robot_1/base_footprint, the source's sensor_frame
    mask = lethal(pts, np.eye(4), robot, GLOBAL_SOURCE, site)
    cells, inside = site.cells(found[:, :2])
    assert inside.all() and mask[cells[:, 1], cells[:, 0]].all()
    # /uav/obstacles as it is, with the same settings: the holes' points never mark
    _, _, raw = _decoded(cloud)
    raw_mask = lethal(raw, np.eye(4), robot, GLOBAL_SOURCE, site)
    in_holes = np.any([_in_hole(found, h) for h in truth_holes], axis=0) & (found[:, 2] < 0)
    assert not raw_mask[cells[in_holes, 1], cells[in_holes, 0]].any()

    # the local costmap (frame odom, a 3 x 3 m rolling window on the robot, nav2_params.yaml's) with
    # the range at its default: wherever the robot is, every point found inside its window is LETHAL
    T_odom_map = invert(pose2d(x, y, yaw))  # odom starts where the robot was localized
    p_odom = found @ T_odom_map[:3, :3].T + T_odom_map[:3, 3]
    checked = 0
    for rx in np.arange(0.3, area[0], 0.6):
        for ry in np.arange(0.3, area[1], 0.6):
            T_odom_robot = T_odom_map @ pose2d(rx, ry, 0.7)
            window = Costmap.around(T_odom_robot[0, 3], T_odom_robot[1, 3], 3.0, 3.0)
            mask = lethal(pts, T_odom_map, T_odom_robot, LOCAL_SOURCE, window)
            cells, inside = window.cells(p_odom[:, :2])
            assert mask[cells[inside, 1], cells[inside, 0]].all(), (rx, ry)
            checked += int(inside.sum())
            if math.hypot(rx, ry) > 1.6 * math.sqrt(2):  # map's origin out of the window
                # without sensor_frame the origin is the cloud frame's (map's): jazzy and main skip it all
                assert not lethal(pts, T_odom_map, T_odom_map, LOCAL_SOURCE, window, release="jazzy").any()
    assert checked >= len(found)  # every point was in some window


@pytest.mark.usefixtures("domain")
def test_a_late_volatile_subscriber_in_another_process_marks_the_republished_cloud(holes):
    cloud, (x, y, yaw), scenario = holes
    area = scenario.site().area
    ros = RosNode("test_outputs")
    outputs = RosOutputs(ros, ["robot_1"])
    proc = None
    try:
        t = 100.0
        outputs.add(dataclasses.replace(cloud, t=t))  # the cloud of the survey, published once
        args = {"topic": MARKING_TOPIC, "origin": [-0.5, -0.5], "resolution": 0.05,
                "size": [round((area[0] + 1.0) / 0.05), round((area[1] + 1.0) / 0.05)], "robot": [x, y, yaw],
                "source": dataclasses.asdict(GLOBAL_SOURCE)}
        proc = subprocess.Popen([sys.executable, "-m", "tests.nav2_costmap", json.dumps(args)], cwd=ROOT,
                                env=os.environ.copy(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
        assert json.loads(lines.get(timeout=120)) == {"subscribed": True}
        joined = t
        deadline = time.monotonic() + 120
        while lines.empty():  # mission time goes on; the cloud is published again every 2 s of it
            assert time.monotonic() < deadline and proc.poll() is None, proc.stderr.read() if proc.poll() else ""
            t += 0.5
            outputs.add(LogSample(t, "info", "test", "tick"))
            time.sleep(0.05)
        got = json.loads(lines.get())
        assert got["frame_id"] == "map" and got["points"] == len(cloud.points)
        assert got["inside"] == got["points"] and got["marked"] == got["points"]
        assert joined < got["stamp"] <= t  # stamped when published again: TF has that time
    finally:
        if proc is not None:
            proc.kill()
            proc.communicate(timeout=30)
        ros.close()


@pytest.mark.usefixtures("domain")
def test_a_late_volatile_amcl_gets_the_initial_pose_again_until_the_robot_drives():
    ros, amcl = RosNode("test_outputs"), RosNode("test_amcl")
    outputs = RosOutputs(ros, ["robot_1"])
    got: list = []
    try:
        t = 100.0
        outputs.add(PoseSample(t, "/robot_1/initial_pose", "map", pose2d(1.0, 2.0, 0.5), np.eye(6) * 1e-4, t - 1.0))
        # AMCL's initialpose subscription is volatile: it joins after that publication
        amcl.node.create_subscription(PoseWithCovarianceStamped, "/robot_1/initialpose", got.append, 10)
        deadline = time.monotonic() + 120
        while not got:  # mission time goes on; the pose is published again every 2 s of it
            assert time.monotonic() < deadline, "the initial pose never reached the late subscriber"
            t += 0.5
            outputs.add(LogSample(t, "info", "test", "tick"))
            time.sleep(0.05)
        msg = got[-1]
        assert msg.header.frame_id == "map" and (msg.pose.pose.position.x, msg.pose.pose.position.y) == (1.0, 2.0)
        assert 100.0 < msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9 <= t  # stamped when published again
        # the exploration drives the robot (the mission reads its odometry): never again, or AMCL would reset
        driven = t
        outputs.add(OdometrySample(t, "/robot_1/odom", "robot_1/odom", "robot_1/base_footprint", np.eye(4), 0.1, 0.0, t))
        for _ in range(20):
            t += 0.5
            outputs.add(LogSample(t, "info", "test", "tick"))
        time.sleep(1.0)  # room for a wrong one to arrive (one late from before carries its older stamp)
        assert all(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 <= driven for m in got)
    finally:
        amcl.close()
        ros.close()


def test_the_markers_name_each_ugv_in_rviz_and_replace_themselves():
    ids = {"robot_1": 0, "robot_2": 1}
    paths = {"robot_1": np.array([[0.0, 0.0], [1.0, 0.5]])}
    first = convert.markers_msg(1.0, ids=ids, ugvs={"robot_1": (1.0, 2.0, 0.3), "robot_2": (2.0, 1.0, 0.0)},
                                frontiers=np.array([[0.5, 0.5]]), paths=paths)
    later = convert.markers_msg(2.0, ids=ids, ugvs={"robot_1": (1.2, 2.1, 0.4), "robot_2": (2.0, 1.0, 0.0)},
                                frontiers=np.zeros((0, 2)), paths={})
    for msg in (first, later):
        assert msg.markers[0].action == Marker.DELETEALL  # what is no longer drawn vanishes
        added = msg.markers[1:]
        keys = [(m.ns, m.id) for m in added]
        assert len(set(keys)) == len(keys) and all(m.action == Marker.ADD and m.header.frame_id == "map" for m in added)
        names = {m.text: m for m in added if m.type == Marker.TEXT_VIEW_FACING}
        assert set(names) == {"robot_1", "robot_2"}
        assert all(m.ns == "ugv_names" and m.scale.z > 0 and m.color.a == 1.0 for m in names.values())
    label = {m.text: m for m in later.markers if m.type == Marker.TEXT_VIEW_FACING}["robot_1"]
    assert (label.pose.position.x, label.pose.position.y) == pytest.approx((1.2, 2.1))
    assert label.pose.position.z > 0.192  # above the robot
    # the same ns and id for the same UGV in each message: RViz replaces, never piles up
    assert {(m.ns, m.id) for m in first.markers[1:] if m.ns in ("ugv_names", "ugv_estimates")} == \
        {(m.ns, m.id) for m in later.markers[1:] if m.ns in ("ugv_names", "ugv_estimates")}
    assert {m.ns for m in first.markers[1:]} == {"ugv_names", "ugv_estimates", "frontiers", "plans"}
    assert {m.ns for m in later.markers[1:]} == {"ugv_names", "ugv_estimates"}  # plan and frontiers gone


class _WallClock:
    """app.ros2.backend's wall time, moved on by the test."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now

    sleep = staticmethod(time.sleep)


@pytest.mark.usefixtures("domain")
def test_a_topic_is_said_silent_counted_from_its_subscription_or_its_publisher_not_the_console_start(monkeypatch):
    clock = _WallClock()
    monkeypatch.setattr(ros_backend, "time", clock)
    graph = ros_backend.RosGraph(load_config(None, ["ros2.topic_timeout_s=5.0"]), lambda: 0.0)
    robot = RosNode("test_robot")
    try:
        graph.cameras()  # subscribed at 1000 s, and nothing publishes them
        for name in ("robot_1", "robot_2"):
            robot.node.create_subscription(Twist, f"/{name}/cmd_vel", lambda m: None, 10)
        odom = robot.node.create_publisher(OdometryMsg, "/robot_1/odom", 10)
        ugv = graph.ugv("robot_1")
        graph.ugv("robot_2")

        def warned() -> set[str]:
            return {e.source for e in graph.events.take() if e.message.startswith("no message on")}

        # start() waits for the robot's cmd_vel subscription until a deadline on the frozen clock: seen first
        for name in ("robot_1", "robot_2"):
            wait_for(lambda n=name: graph.ros.node.get_subscriptions_info_by_topic(f"/{n}/cmd_vel"), timeout_s=60,
                     what=f"{name}'s cmd_vel subscription")
        clock.now = 1100.0  # the survey flew: the UGVs are subscribed to only now
        ugv.start()

        def heard() -> bool:
            odom.publish(convert.odom_msg(Odometry(0.0, np.eye(4), 0.0, 0.0, "robot_1/odom",
                                                             "robot_1/base_footprint")))
            return "/robot_1/odom" in graph.watched.heard

        wait_for(heard, timeout_s=60, what="the console to hear robot_1's odometry")
        clock.now = 1101.0
        graph.step()
        said = warned()
        assert "/camera/camera/color/image_raw" in said  # silent for 100 s since its subscription
        assert not {"/robot_1/scan", "/robot_1/odom"} & said  # 1 s after theirs
        clock.now = 1105.5
        graph.step()
        assert warned() == {"/robot_1/scan"}  # 5.5 s, no publisher: said; the odometry came

        graph.ugvs["robot_2"].start()  # at 1105.5 s
        robot.node.create_publisher(LaserScanMsg, "/robot_2/scan", 10)
        wait_for(lambda: graph.ros.node.count_publishers("/robot_2/scan"), timeout_s=60, what="robot_2's scan publisher")
        clock.now = 1109.0
        graph.step()  # its publisher discovered at 1109 s: silent from then on
        clock.now = 1112.0
        graph.step()
        assert warned() == {"/robot_2/odom"}  # 6.5 s since its subscription, no publisher
        clock.now = 1114.5
        graph.step()
        events = [e for e in graph.events.take() if e.source == "/robot_2/scan"]
        assert len(events) == 1 and not events[0].message.endswith("no publisher")
    finally:
        robot.close()
        graph.close()


def test_the_simulated_lidars_dropped_beams_are_no_measurement_and_clear_nothing():
    arena = world_with(ugvs=(("robot_1", 3, (1.0, 1.5, 0.0)),))
    cfg = dataclasses.replace(SimUgvConfig(), lidar_noise_m=0.0, lidar_dropout=0.3)
    scan = Lidar(arena, cfg).scan(0.0, arena.T_map_base("robot_1"), np.random.default_rng(0))
    r = scan.ranges
    assert not np.isposinf(r).any()  # every wall is within range: nothing says "nothing within range"
    assert 0.2 < np.isnan(r).mean() < 0.4  # the dropped beams: NaN, no measurement (REP-117)
    again = convert.scan_from_msg(convert.scan_msg(scan, "robot_1/base_scan"), scan.T_base_scan).ranges
    assert np.array_equal(np.isnan(again), np.isnan(r))  # the same across ROS 2
    angles = scan.angle_min + scan.angle_increment * np.arange(len(r))
    hits, misses = scan_points(r, angles, range_min=scan.range_min, range_max=scan.range_max)
    assert len(hits) == np.isfinite(r).sum() and len(misses) == 0
    dropped = dataclasses.replace(cfg, lidar_dropout=1.0)
    blank = Lidar(arena, dropped).scan(0.0, arena.T_map_base("robot_1"), np.random.default_rng(0))
    grid = LogOddsGrid()
    grid.update(blank.ranges, angles, np.eye(4), T_base_laser=blank.T_base_scan)
    assert not grid.log_odds.any() and not grid.observed.any()  # a scan of dropped beams clears nothing
