"""An external robot (`app robots --external-ugv`) against the console across processes: a
TurtleBot3-style node written with plain rclpy alone (tests/ugv_node.py, TwistStamped, its own
process) is scored from what it reports, never from a ghost at its start pose; one that takes
commands and never moves is "not following commands" and fails safe traversal; a robot nothing
subscribes for refuses the launch, with the reason, headless and at the console.
Random ROS_DOMAIN_ID, discovery on this machine only (tests/test_ros2.py's fixture and helpers).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from contextlib import contextmanager

import pytest

rclpy = pytest.importorskip("rclpy")

from std_msgs.msg import String  # noqa: E402

from app.mission.mission import MissionConflict  # noqa: E402
from app.ros2.node import LATCHED_QOS  # noqa: E402
from app.sim.scenario import load_scenario  # noqa: E402
from tests.test_ros2 import ROOT, Listener, _session, _step_until, domain, free_udp_port, robots  # noqa: E402,F401

pytestmark = pytest.mark.slow

SCENARIO = "localization_single"


@contextmanager
def robot_node(*flags: str):
    """tests/ugv_node.py as SCENARIO's robot_1, in its own process; its /test/robot_state heard here."""
    s = load_scenario(SCENARIO)
    u = s.ugvs[0]
    args = [u.name, *(str(v) for v in (*u.pose, *s.arena.size)), *flags]
    proc = subprocess.Popen([sys.executable, str(ROOT / "tests" / "ugv_node.py"), *args], cwd=ROOT,
                            env=os.environ.copy(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    listener = Listener({"/test/robot_state": (String, LATCHED_QOS)})
    try:
        yield lambda: json.loads(listener.last["/test/robot_state"].data) if listener.last else {}
    finally:  # never hiding the test's own failure behind a slow exit
        listener.close()
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
        out, _ = proc.communicate(timeout=10)
        assert proc.returncode in (0, -15, -9, 1), out[-2000:]


def _explore(port: int):
    """A session on the robot side at `port`, surveyed and exploring; (session, mission)."""
    s, session = _session(SCENARIO, port)
    m = session.mission
    m.launch_survey()
    _step_until(m, lambda: m.snapshot().phase != "survey", timeout_s=300, what="the survey")
    assert m.snapshot().phase == "map_initialised", m.snapshot().last_error  # its marker seen where it reported
    m.start_exploration()
    return session, m


@pytest.mark.parametrize("truth_topic", [False, True], ids=["odometry", "truth_topic"])
@pytest.mark.usefixtures("domain")
def test_an_external_robot_that_drives_is_scored_from_its_reported_motion_not_a_ghost(truth_topic):
    port = free_udp_port()
    u = load_scenario(SCENARIO).ugvs[0]
    # its wheels measure 10 % more than it drives: the score follows whichever pose it reports
    extra = ("--external-ugv", u.name) + (("--external-truth", f"{u.name}=/{u.name}/ground_truth") if truth_topic else ())
    with robot_node("--odom-scale", "1.1") as robot, robots(SCENARIO, port, extra=extra):
        session, m = _explore(port)
        try:
            truth = session.evaluator.truth
            _step_until(m, lambda: m._fleet.merged is not None, timeout_s=60, what="the first merged map")
            m._fleet.send(u.name, (u.pose[0], u.pose[1] - 0.6))  # an operator goal 0.6 m away
            _step_until(m, lambda: robot().get("path_m", 0) > 0.3, timeout_s=120, what="the robot to drive")
            m.abort()
            _step_until(m, lambda: robot()["v"] == 0.0, timeout_s=30, what="the robot to stop")
            key, source = ("", f"truth topic /{u.name}/ground_truth") if truth_topic else ("odom_", "reported odometry")
            driven, ox, oy = (robot()[key + k] for k in ("path_m", "x", "y"))

            # the robot side places it where that pose says (odom = its start pose), not at its start
            c, s = math.cos(math.radians(u.pose[2])), math.sin(math.radians(u.pose[2]))
            placed = (u.pose[0] + c * ox - s * oy, u.pose[1] + s * ox + c * oy)

            def scored() -> bool:  # /sim/truth comes once a second of the robot side's clock, the last odometry after it
                rec = truth.ugv_record().get(u.name, {})
                return abs(rec.get("path_length_m", 0.0) - driven) < 0.02 and \
                    math.dist(rec.get("pose", (math.inf, math.inf))[:2], placed) < 0.01

            _step_until(m, scored, timeout_s=60, what=f"/sim/truth to report the {driven:.2f} m driven, placed at {placed}")
            expl = session.report()["exploration"]
            assert abs(expl["path_length_m"] - driven) < 0.02 and expl["scored_from"] == {u.name: source}
            assert expl["collisions"] == 0 and expl["hole_falls"] == 0
            x, y, _ = truth.ugv_record()[u.name]["pose"]
            assert math.hypot(x - u.pose[0], y - u.pose[1]) > 0.2
        finally:
            session.close()


@pytest.mark.usefixtures("domain")
def test_a_robot_that_hears_commands_and_never_moves_is_not_following_them_and_fails_safe_traversal():
    port = free_udp_port()
    with robot_node("--ignore-commands") as robot, robots(SCENARIO, port, extra=("--external-ugv", "robot_1")):
        session, m = _explore(port)
        try:
            _step_until(m, lambda: m.snapshot().phase == "done", timeout_s=300, what="the exploration to end")
            said = [e.message for e in m.events() if "robot_1: out of the exploration" in e.message]
            assert len(said) == 1 and "not following commands: its odometry never moved" in said[0], said
            assert "odometry moved 0.000 m" in said[0] and "sent up to" in said[0]
            assert not any("wheels stalled" in e.message for e in m.events())
            assert robot()["moving_commands"] > 0 and robot()["path_m"] == 0.0  # it heard them, it did not move
            def alarm():  # raised on the step after the one that took it out
                return next((a for a in m.status().alarms if a.id == "ugv_not_following:robot_1"), None)

            _step_until(m, lambda: alarm() is not None, timeout_s=30, what="the alarm")
            assert alarm().severity == "critical" and "robot_1 not following commands" in alarm().text
            r = session.report()
            assert r["success_state"]["safe_traversal"] == "fail" and not r["success"]["all"]
            assert r["exploration"]["not_following_commands"] == ["robot_1"]
        finally:
            session.close()


@pytest.mark.usefixtures("domain")
def test_a_robot_nothing_subscribes_for_refuses_the_launch_headless_and_at_the_console(tmp_path):
    out = tmp_path / "report.json"
    done = subprocess.run([sys.executable, "-m", "app", "mission", "--scenario", SCENARIO,
                           "--set", "mission.backend=ros2", "--set", f"mavlink.connection=udpin:127.0.0.1:{free_udp_port()}",
                           "--set", "ros2.topic_timeout_s=1", "--report", str(out)],
                          cwd=ROOT, env=os.environ.copy(), capture_output=True, text=True, timeout=300)
    assert done.returncode == 1, done.stderr[-3000:]  # a failed mission: the exit status says it too
    r = json.loads(out.read_text())
    errors = [e["message"] for e in r["events"] if e["level"] == "error"]
    assert r["phase"] == "failed" and errors == [
        "the survey was refused: robot_1: nothing subscribes to /robot_1/cmd_vel after 1 s (ros2.topic_timeout_s): is the "
        "robot's driver running, on this ROS_DOMAIN_ID?"], r["events"]
    assert r["survey"] is None and r["success_state"]["all"] == "fail"  # nothing flew
    _, session = _session(SCENARIO, free_udp_port())
    try:
        m = session.mission
        check = {c.name: c for c in m.status().preflight}["commands"]
        assert not check.ok and check.detail.startswith("robot_1: nothing subscribes to /robot_1/cmd_vel")
        with pytest.raises(MissionConflict, match=r"preflight failed: .*commands: robot_1: nothing subscribes"):
            m.launch_survey(preflight=True)
        assert m.snapshot().phase == "idle"
    finally:
        session.close()
