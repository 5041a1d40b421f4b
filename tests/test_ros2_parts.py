"""Real parts mixed (app/backends/compose.py): the wall clock with the ROS 2 cameras and UGVs and the
vehicle on MAVLink, in one process with nobody answering (what the composed backend is made of,
how it steps and closes, not a mission)."""

from __future__ import annotations

import pytest

pytest.importorskip("rclpy")

from app.backends.compose import ComposedBackend, WallClock, provider, selected  # noqa: E402
from app.config import load_config  # noqa: E402
from app.ros2.backend import RosCameras, RosClock, RosUgv  # noqa: E402
from app.sim.scenario import load_scenario  # noqa: E402
from tests.console_server import free_port  # noqa: E402


def _open(*overrides: str) -> tuple[ComposedBackend, object]:
    config = load_config(None, ["mission.backend=ros2", f"mavlink.connection=udpin:127.0.0.1:{free_port()}",
                                "ros2.topic_timeout_s=0.5", *overrides])
    backends = provider(config, load_scenario("localization_single"))
    return backends.open(None, config), backends


def test_the_wall_clock_with_ros_cameras_and_ugvs_and_a_mavlink_vehicle():
    backend, backends = _open("backend.clock=wall")
    try:
        assert selected(load_config(None, ["mission.backend=ros2", "backend.clock=wall"])) == {
            "clock": "wall", "cameras": "ros2", "vehicle": "mavlink", "ugvs": "ros2"}
        assert isinstance(backend.clock, WallClock) and backend.realtime
        assert isinstance(backend.cameras, RosCameras)
        assert set(backend.ugvs) == {"robot_1"} and all(isinstance(u, RosUgv) for u in backend.ugvs.values())
        assert backend.ros is not None  # the parts' node, for the console's ROS outputs
        before = backend.clock.now()
        for _ in range(3):
            backend.step()  # waits for the wall clock to pass each tick
        assert backend.clock.now() > before
        assert backends.truth(backend) is None and backends.display(backend) is None  # nothing simulated
    finally:
        backend.close()


def test_the_ros2_preset_is_on_clock_and_without_sim_time_on_the_system_time():
    backend, _ = _open()
    try:
        assert isinstance(backend.clock, RosClock) and backend.realtime
    finally:
        backend.close()
    backend, _ = _open("ros2.use_sim_time=false")
    try:
        assert isinstance(backend.clock, WallClock)
    finally:
        backend.close()


def test_a_scan_reads_as_rep_117_says_zero_and_nan_measured_nothing_inf_saw_nothing_within_range():
    import numpy as np
    from sensor_msgs.msg import LaserScan as LaserScanMsg

    from app.ros2 import convert

    msg = LaserScanMsg(range_min=0.12, range_max=3.5, angle_increment=0.1,
                       ranges=[1.0, 0.0, float("nan"), float("inf"), 9.0, 0.05, float("-inf")])
    r = convert.scan_from_msg(msg, np.eye(4)).ranges
    assert r[0] == np.float32(1.0) and np.isposinf(r[3]) and np.isposinf(r[4])  # past range_max: nothing within it
    assert np.isnan(r[[1, 2, 5, 6]]).all()  # the LDS-01's 0.0, NaN, too short, -inf: no measurement, never free space
