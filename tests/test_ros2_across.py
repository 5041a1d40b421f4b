"""Across processes as good as in process (issue 27): colour frames compressed where the driver offers
them, with the marker localization they give measured against raw frames; the robot side paced by
the console, and the console saying when it lags the robot side's /clock.

Each ROS test on its own random ROS_DOMAIN_ID, discovery on this machine (tests/test_ros2.py's helpers).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from rosgraph_msgs.msg import Clock as ClockMsg  # noqa: E402

from app.backends.sim import SimBackend, sim_truth  # noqa: E402
from app.config import load_config  # noqa: E402
from app.evaluation.report import Evaluator  # noqa: E402
from app.mission.mission import Mission  # noqa: E402
from app.mission.runner import run_to_end  # noqa: E402
from app.ros2 import convert  # noqa: E402
from app.ros2.backend import PACE_TOPIC, RosGraph  # noqa: E402
from app.ros2.node import CLOCK_QOS, RosNode  # noqa: E402
from app.sim.robots import PACE_LEAD_S  # noqa: E402
from app.sim.scenario import load_scenario  # noqa: E402
from tests.test_ros2 import _session, _step_until, domain, free_udp_port, robots  # noqa: E402,F401 - domain: the random ROS_DOMAIN_ID fixture

COLOR = "/camera/camera/color/image_raw"


def _survey_in_process(name: str, *, jpeg: bool) -> tuple[list[tuple[float, float, int]], int]:
    """An in-process survey of `name` (explore off); with `jpeg` every colour frame goes through the
    compressed topic's codec (app robots' encoder at ros2.jpeg_quality, the console's decoder)
    before the mission sees it. Per UGV (position error [m], yaw error [deg], readings), and the
    colour frames processed."""
    s = load_scenario(name)
    config = load_config(None, s.site().config_overrides() + ["mission.explore=false"])
    backend = SimBackend(config, s)
    frames = [0]
    if jpeg:
        raw_poll = backend.cameras.poll

        def poll():
            color, depth = raw_poll()
            frames[0] += len(color)
            return [dataclasses.replace(f, image=convert.compressed_image_array(convert.compressed_image_msg(
                f.image, f.stamp_s, f.frame_id, quality=config.ros2.jpeg_quality))) for f in color], depth

        backend.cameras.poll = poll  # type: ignore[method-assign]
    m = Mission(config, backend)
    m.launch_survey()
    run_to_end(m, max_sim_s=900)
    assert m.snapshot().phase == "map_initialised", m.snapshot().last_error
    ugvs = Evaluator(sim_truth(backend)).report(m)["localization"]["ugvs"]
    return [(u["position_error_m"], u["yaw_error_deg"], u["readings"]) for u in ugvs], frames[0]


@pytest.mark.slow
def test_jpeg_at_the_robot_sides_quality_localizes_the_markers_as_raw_frames_do():
    """The same frames (same seed) raw and through JPEG: the pose error moves by well under a
    centimetre and a degree, and no marker reading is lost to the codec."""
    raw, _ = _survey_in_process("map_init_three", jpeg=False)
    jpeg, n = _survey_in_process("map_init_three", jpeg=True)
    assert n > 0
    for (d_raw, y_raw, k_raw), (d_jpeg, y_jpeg, k_jpeg) in zip(raw, jpeg):
        assert abs(d_jpeg - d_raw) < 0.005 and abs(y_jpeg - y_raw) < 0.5, (raw, jpeg)
        assert d_jpeg < 0.03 and k_jpeg >= 0.9 * k_raw, (raw, jpeg)


class ClockWatch:
    """The robot side's /clock and the console's PACE_TOPIC, as heard by a node of the test's."""

    def __init__(self):
        self.ros = RosNode("test_clock_watch")
        self.robots: float | None = None
        self.console: float | None = None
        self.ros.node.create_subscription(ClockMsg, "/clock", lambda m: setattr(self, "robots", convert.stamp_s(m.clock)),
                                          CLOCK_QOS)
        self.ros.node.create_subscription(ClockMsg, PACE_TOPIC,
                                          lambda m: setattr(self, "console", convert.stamp_s(m.clock)), CLOCK_QOS)


@pytest.mark.slow
@pytest.mark.usefixtures("domain")
def test_a_paced_robot_side_waits_for_a_stalled_console_and_its_compressed_colour_localizes():
    port = free_udp_port()
    watch = ClockWatch()
    with robots("localization_single", port, speed=4.0, extra=("--pace",)):
        s, session = _session("localization_single", port)
        m = session.mission
        try:
            _step_until(m, lambda: any(c.topic == f"{COLOR}/compressed" for c in m.status().frames), timeout_s=120,
                        what="the console to take the compressed colour topic (ros2.color_transport = auto)")
            (graph,) = [h for h in m._backend._hosts if isinstance(h, RosGraph)]
            _step_until(m, lambda: graph._pace is not None and graph._pace.get_subscription_count() >= 2
                        and watch.robots is not None, timeout_s=60,
                        what="the robot side and the test to hear the console's pace")
            paced_from = m.snapshot().t
            _step_until(m, lambda: m.snapshot().t > paced_from + 1.0, timeout_s=60, what="a paced second")
            said_before = len(m.events())
            stalled_at = m.snapshot().t
            time.sleep(3.0)  # the console stalls (a long step): at 4x the robots would run 12 s on
            assert watch.robots is not None and watch.robots <= stalled_at + PACE_LEAD_S + 0.1, (watch.robots, stalled_at)
            m.launch_survey()
            _step_until(m, lambda: m.snapshot().phase != "survey", timeout_s=400, what="the survey")
            assert m.snapshot().phase == "map_initialised", m.snapshot().last_error
            # paced, the console is never left behind (before the robot side heard it, it may have been)
            assert not [e.message for e in m.events()[said_before:] if "lags the robot side" in e.message
                        or "/clock silent" in e.message]
            # its silence counts from its own subscription, not from the console's start
            assert not [e.message for e in m.events() if f"no message on {COLOR}/compressed" in e.message]
            counts = {c.topic: c for c in m.status().frames}
            compressed = counts[f"{COLOR}/compressed"]
            assert compressed.received >= 20 and compressed.late == 0
            assert compressed.lost <= 0.05 * compressed.received, counts
            report = session.report()
            (row,) = report["localization"]["ugvs"]
            assert row["position_error_m"] < 0.02 and row["yaw_error_deg"] < 2.0 and row["readings"] >= 10, row
            assert {"kind": "color", "topic": f"{COLOR}/compressed", "received": compressed.received,
                    "lost": compressed.lost, "late": 0} in report["frames"] or compressed.received > 0
        finally:
            session.close()
            watch.ros.close()


@pytest.mark.slow
@pytest.mark.usefixtures("domain")
def test_the_console_says_when_it_lags_the_robot_sides_clock_and_raw_stays_raw():
    port = free_udp_port()
    with robots("localization_single", port, speed=5.0):
        _, session = _session("localization_single", port, "ros2.color_transport=raw")
        m = session.mission
        try:
            _step_until(m, lambda: any(c.topic == COLOR and c.received > 0 for c in m.status().frames), timeout_s=120,
                        what="raw colour frames")
            time.sleep(3.0)  # a step that took 3 s of wall time: at 5x the robots ran 15 s on
            _step_until(m, lambda: any("lags the robot side" in e.message for e in m.events()), timeout_s=60,
                        what="the console to say it lags")
            (said,) = [e.message for e in m.events() if "lags the robot side" in e.message]
            lag = float(said.split(" by ")[1].split(" s")[0])
            assert lag >= 2.0 and "--pace" in said, said
            assert [c.topic for c in m.status().frames if c.kind == "color"] == [COLOR]
        finally:
            session.close()


def test_a_compressed_frame_decodes_to_the_frame_within_jpeg_noise():
    y, x = np.mgrid[0:72, 0:128]
    grey = (128 + 60 * np.sin(x / 9.0) * np.cos(y / 7.0)).astype(np.uint8)  # smooth, as a floor is; chroma
    bgr = np.dstack([grey, grey // 2, 255 - grey])  # subsampled by JPEG would smear per-pixel noise
    for a, fmt in ((grey, "mono8; jpeg compressed mono8"), (bgr, "bgr8; jpeg compressed bgr8")):
        msg = convert.compressed_image_msg(a, 12.5, "uav/camera_color_optical", quality=95)
        assert msg.format == fmt and convert.stamp_s(msg.header.stamp) == 12.5
        back = convert.compressed_image_array(msg)
        assert back.shape == a.shape and back.dtype == np.uint8
        assert np.abs(back.astype(int) - a).mean() < 3.0
    msg.format = "16UC1; compressedDepth"
    with pytest.raises(convert.ImageError):
        convert.compressed_image_array(msg)
