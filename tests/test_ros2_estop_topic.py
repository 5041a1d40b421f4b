"""The emergency stop on ROS 2 (app/ros2/estop.py), across processes: `app robots` as the robot side,
the console (mission runner, status poller) on the ros2 backend in this process, and a "button" in a
third process that publishes std_msgs/Bool on /console/estop, as a joystick or hardware button node.

A true stops the driving UGV while the mission's stepping thread is stuck in a slow map merge (the
stop waits for no step), then shows in the console's status; /console/estop_state follows every
change and a late subscriber gets the current one; a false releases nothing.
Random ROS_DOMAIN_ID, discovery on this machine only.
"""

from __future__ import annotations

import logging
import subprocess
import sys
import textwrap
import threading

import pytest

rclpy = pytest.importorskip("rclpy")

from nav_msgs.msg import Odometry as OdometryMsg  # noqa: E402
from std_msgs.msg import Bool  # noqa: E402

import app.mission.fleet as fleet_module  # noqa: E402
from app.backends.compose import Ros2Provider  # noqa: E402
from app.ros2.backend import REST_MPS, REST_RAD_S  # noqa: E402
from app.ros2.estop import STATE_TOPIC  # noqa: E402
from app.ros2.node import LATCHED_QOS, SENSOR_QOS, RosNode  # noqa: E402
from app.sim.robots import RemoteTruth  # noqa: E402
from app.sim.scenario import load_scenario  # noqa: E402
from app.console import Console  # noqa: E402
from tests.console_server import wait_for  # noqa: E402
from tests.test_ros2 import ROOT, Listener, _ros_config, domain, free_udp_port, robots  # noqa: E402,F401
from tests.test_stop_now import SlowCall  # noqa: E402

pytestmark = pytest.mark.slow

SCENARIO = "localization_single"
UGV = "robot_1"

BUTTON = textwrap.dedent('''
    import sys, time
    import rclpy
    from rclpy.node import Node
    from std_msgs.msg import Bool
    from app.ros2.node import COMMAND_QOS

    rclpy.init()
    node = Node("test_estop_button")
    pub = node.create_publisher(Bool, "/console/estop", COMMAND_QOS)
    while pub.get_subscription_count() == 0:  # a reliable message sent before discovery is lost
        time.sleep(0.05)
    print("ready", flush=True)
    for line in sys.stdin:  # one Bool per line, "true" or "false"
        pub.publish(Bool(data=line.strip() == "true"))
''')


class Button:
    """The button node in its own process; `press(value)` publishes one Bool."""

    def __init__(self):
        self.proc = subprocess.Popen([sys.executable, "-c", BUTTON], cwd=ROOT, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.output: list[str] = []
        threading.Thread(target=lambda: self.output.extend(self.proc.stdout), daemon=True).start()
        wait_for(lambda: "ready\n" in self.output or self.proc.poll() is not None, timeout_s=60,
                 what="the button process to discover the console's /console/estop")
        assert "ready\n" in self.output, "".join(self.output)[-2000:]

    def press(self, value: bool) -> None:
        self.proc.stdin.write("true\n" if value else "false\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        self.proc.stdin.close()  # the button's loop ends
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


class StateListener:
    """Every /console/estop_state message, in order, on a node of its own (joining when created)."""

    def __init__(self, name: str):
        self.ros = RosNode(name)
        self.states: list[bool] = []
        self.ros.node.create_subscription(Bool, STATE_TOPIC, lambda m: self.states.append(m.data), LATCHED_QOS)

    def close(self) -> None:
        self.ros.close()


@pytest.mark.usefixtures("domain")
def test_a_button_node_engages_the_estop_past_a_stuck_step_and_its_false_releases_nothing(caplog, monkeypatch,
                                                                                           tmp_path):
    slow = SlowCall(fleet_module.merge_maps)
    monkeypatch.setattr(fleet_module, "merge_maps", slow)  # the fleet's map merge, every 1 s of mission time
    port = free_udp_port()
    s = load_scenario(SCENARIO)
    # the robot side at 2.5x, not 5x: a wall hiccup of the loaded CI machine is then half the simulated
    # offboard-loss time PX4 sees (at 5x a 0.2 s stall was 1 s, COM_OF_LOSS_T, and failed the survey once)
    with robots(SCENARIO, port, speed=2.5):
        console = Console(_ros_config(s, port, f'recording.dir="{tmp_path}"'), Ros2Provider(s.site(), truth=RemoteTruth(s)))
        states, odom = StateListener("test_estop_state"), Listener({f"/{UGV}/odom": (OdometryMsg, SENSOR_QOS)})
        button = None
        try:
            console.start()
            # joined after the console published its start state: transient local brings it
            wait_for(lambda: states.states == [False], timeout_s=60, what="the E-stop's start state (false)")
            button = Button()

            def twist() -> tuple[float, float]:
                m = odom.last.get(f"/{UGV}/odom")
                return (m.twist.twist.linear.x, m.twist.twist.angular.z) if m is not None else (0.0, 0.0)

            def driving() -> bool:
                v, w = twist()
                return abs(v) > REST_MPS or abs(w) > REST_RAD_S

            wait_for(lambda: all(c["ok"] for c in console.status()["preflight"] if c["name"] != "battery"),
                     timeout_s=120, what="the preflight checks (link, estimate, camera)")
            console.launch_survey()
            wait_for(lambda: console.status()["phase"] != "survey", timeout_s=900, what="the survey across processes")
            assert console.status()["phase"] == "map_initialised", console.status()["last_error"]
            console.start_exploration()
            wait_for(driving, timeout_s=300, what=f"{UGV} driving in the exploration")
            slow.arm()
            wait_for(slow.entered.is_set, timeout_s=120, what="the stepping thread to enter the slow merge")
            wait_for(driving, timeout_s=60, what=f"{UGV} driving on its last command while the step is stuck")
            button.press(True)
            try:
                wait_for(lambda: not driving(), timeout_s=60, what=f"{UGV}'s odometry at rest after the button's true")
                assert not slow.returned.is_set(), "the stop had to wait for the step"
            finally:
                slow.release.set()
            wait_for(lambda: console.status()["estop"], timeout_s=120, what="the console's status to show the E-stop")
            # the stop is shown at once; the mission's bookkeeping follows the stuck step
            wait_for(lambda: console.status()["phase"] == "aborted", timeout_s=120, what="the exploration aborted")
            wait_for(lambda: states.states == [False, True], timeout_s=30, what="/console/estop_state true")
            late = StateListener("test_estop_late")
            try:
                wait_for(lambda: late.states == [True], timeout_s=60, what="a late subscriber to get true")
            finally:
                late.close()

            def ignored() -> list[logging.LogRecord]:
                return [r for r in caplog.records if r.name == "app.ros2.estop" and "false ignored" in r.getMessage()]

            button.press(False)
            wait_for(ignored, timeout_s=60, what="the button's false to be ignored")
            assert console.refresh_status()["estop"] and states.states == [False, True]
            console.release_stop()  # the operator's, on the console
            wait_for(lambda: states.states == [False, True, False], timeout_s=30, what="/console/estop_state false")
            # the second false reaches the console before the true after it (one reliable publisher, in order)
            button.press(False)
            button.press(True)
            wait_for(lambda: states.states == [False, True, False, True], timeout_s=60,
                     what="the E-stop engaged again by the button")
            assert console.status()["estop"] and not driving()
            assert len(ignored()) == 1  # said once
        finally:
            slow.release.set()
            if button is not None:
                button.close()
            console.stop()
            states.close()
            odom.close()
