"""Whole missions headless: the survey over real MAVLink bytes, live localization and obstacle
mapping, exploration, and the report of DESIGN section 6."""

import json
import math
import subprocess
import sys

import pytest

from app.config import load_config
from app.backends.sim import SimBackend
from app.sweep.task import run_scenario
from app.mission.mission import Mission, MissionConflict
from app.mission.runner import run_to_end
from app.sim.scenario import load_scenario

REPORT_KEYS = {"scenario", "seed", "config", "localization", "obstacles", "exploration", "timing", "success"}
EXPLORATION_KEYS = {"coverage", "map_iou", "t90_s", "time_s", "path_length_m", "overlap", "collisions",
                    "hole_falls", "map_wall_error_m"}
SUCCESS_KEYS = {"ugvs_localized", "poses_support_merging", "obstacles_detected", "obstacles_in_costmaps",
                "safe_traversal", "all"}


def _config(scenario, *extra):
    return load_config(None, scenario.site().config_overrides() + list(extra))


def _position_error(mission, scenario) -> float:
    """The first UGV's initial-pose error against the scenario's truth [m]."""
    u = scenario.ugvs[0]
    x, y, _ = mission.snapshot().ugv_estimate[u.name]
    return math.hypot(x - u.pose[0], y - u.pose[1])


def _mission(scenario, *extra, seed=None):
    config = _config(scenario, *extra)
    return Mission(config, SimBackend(config, scenario, seed=seed))


@pytest.mark.slow
def test_cli_mission_full_two_ugvs_succeeds_with_a_complete_report(tmp_path):
    out = tmp_path / "report.json"
    subprocess.run([sys.executable, "-m", "app", "mission", "--scenario", "full_two_ugvs", "--report", str(out)],
                   check=True, capture_output=True, timeout=600)
    r = json.loads(out.read_text())
    assert REPORT_KEYS <= set(r) and EXPLORATION_KEYS <= set(r["exploration"]) and SUCCESS_KEYS == set(r["success"])
    assert r["success"]["all"], r["success"]
    assert r["exploration"]["collisions"] == 0 and r["exploration"]["hole_falls"] == 0
    assert r["exploration"]["coverage"] >= 0.95 and r["exploration"]["map_iou"] >= 0.90
    for u in r["localization"]["ugvs"]:
        assert u["position_error_m"] < 0.10 and u["yaw_error_deg"] < 5.0 and u["readings"] >= 10
    assert r["obstacles"]["detected_count"] == 3
    assert r["timing"]["aruco_hz"] > 0 and r["timing"]["pointcloud_hz"] > 0


@pytest.mark.slow
def test_survey_only_thesis_against_default_on_the_same_flight():
    s = load_scenario("localization_single")
    reports = {est: run_scenario(_config(s, "mission.explore=false", f"localization.estimator={est}"), s, seed=3)
               for est in ("thesis", "default")}
    for r in reports.values():
        assert r["phase"] == "map_initialised" and r["exploration"] is None
        assert r["survey"]["link_phase"] == "done" and r["survey"]["lanes"] == 1
    thesis = reports["thesis"]["localization"]["mean_position_error_m"]
    default = reports["default"]["localization"]["mean_position_error_m"]
    # the thesis looks the UAV pose up when the frame arrives, ~0.4 s late at 0.10 m/s
    assert 0.015 < thesis < 0.08 and default < 0.015 and default < thesis / 2


@pytest.mark.slow
def test_a_ugv_that_cannot_be_localized_is_named_with_the_reason_and_the_command_exits_1(tmp_path):
    out = tmp_path / "report.json"
    done = subprocess.run([sys.executable, "-m", "app", "mission", "--scenario", "localization_single",
                           "--set", "mission.explore=false", "--set", "localization.min_readings=5000",
                           "--set", "relook.max_flights=0", "--report", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 1, done.stderr[-3000:]  # a script sees the failure, not only the report
    r = json.loads(out.read_text())
    assert r["phase"] == "failed" and not r["success"]["ugvs_localized"]
    row = r["localization"]["ugvs"][0]
    assert row["estimated_pose"] is None and "5000" in row["reason"]
    assert any("robot_1" in e["message"] and "5000" in e["message"] for e in r["events"])


def test_commands_respect_the_phase():
    s = load_scenario("localization_single")
    m = _mission(s)
    with pytest.raises(MissionConflict):
        m.start_exploration()
    m.launch_survey()
    with pytest.raises(MissionConflict):
        m.launch_survey()
    for _ in range(1500):
        m.step()
    st = m.status()
    assert st.phase == "survey" and st.uav.link_up and 0 < st.progress < 0.5
    assert math.isclose(st.sim_time_s, 15.0, abs_tol=0.02)
    m.abort()
    assert m.snapshot().phase == "aborted"


@pytest.mark.slow
def test_link_cut_mid_survey_loses_no_recorded_frame():
    s = load_scenario("localization_single")
    m = _mission(s, "mission.explore=false")
    m.launch_survey()
    while m.snapshot().t < 20.0:
        m.step()
    lane = m._uav.link.lane
    m._uav.link.end.impairment.cut_until(25.0)  # both directions dropped for 5 s
    while m.snapshot().phase == "survey" and m.snapshot().t < 300:
        m.step()
    kinds = [e.get("type") for e in m._uav.link.events]
    assert "link_lost" in kinds and "link_restored" in kinds
    assert lane >= 0 and m.snapshot().phase == "map_initialised", m.snapshot().last_error
    r = m.findings().survey
    assert r["frames_placed_onboard"] > 0 and r["frames_unplaced"] == 0
    assert _position_error(m, s) < 0.015


@pytest.mark.slow
def test_a_survey_returned_home_by_the_pilot_is_resumed_and_localizes_every_ugv():
    s = load_scenario("localization_single")
    m = _mission(s, "mission.explore=false")
    with pytest.raises(MissionConflict, match="no interrupted survey"):
        m.resume_survey()
    m.launch_survey()
    while m.snapshot().t < 20.0:
        m.step()
    readings = m.status().ugvs[0].readings
    m._backend.vehicle._request_mode("AUTO.RTL")  # the pilot's return switch
    while m.snapshot().phase == "survey" and m.snapshot().t < 300:
        m.step()
    st = m.status()
    assert m.snapshot().phase == "failed" and st.uav.survey_interrupted and "resume it" in m.snapshot().last_error
    m.resume_survey()  # what POST /api/survey/resume calls: the readings so far are kept
    assert m.snapshot().phase == "survey" and m.status().ugvs[0].readings >= readings
    while m.snapshot().phase == "survey" and m.snapshot().t < 600:
        m.step()
    assert m.snapshot().phase == "map_initialised", m.snapshot().last_error
    assert _position_error(m, s) < 0.015


@pytest.mark.slow
def test_a_lower_plane_threshold_mid_survey_segments_more_of_the_next_frames():
    s = load_scenario("twenty_boxes")
    a, b = (_mission(s, "mission.explore=false", seed=2) for _ in range(2))
    for m in (a, b):
        m.launch_survey()
        while m.snapshot().t < 40.0:
            m.step()
    # same frames, same parameters so far (Open3D's RANSAC shares one generator between the two)
    assert abs(a._segmented_points - b._segmented_points) <= 0.01 * a._segmented_points
    before_a, before_b = a._segmented_points, b._segmented_points
    b.set_params({"obstacles": {"plane_threshold_m": 0.01}})  # what PATCH /api/params and the slider call
    for m in (a, b):
        while m.snapshot().t < 60.0:
            m.step()
    assert b.config.obstacles.plane_threshold_m == 0.01 and a.config.obstacles.plane_threshold_m == 0.02
    assert b._segmented_points - before_b > 1.08 * (a._segmented_points - before_a) > 0


def test_a_step_that_raises_ends_the_mission_failed_with_the_error_and_the_vehicles_stopped():
    s = load_scenario("localization_single")
    m = _mission(s, "mission.explore=false")
    m.launch_survey()

    def broken(frame, now):
        raise ValueError("bad colour frame")

    m._process_color = broken
    run_to_end(m, max_sim_s=120)
    assert m.snapshot().phase == "failed" and m.snapshot().crashed and "ValueError: bad colour frame" in m.snapshot().last_error
    assert any(e.level == "error" and "bad colour frame" in e.message for e in m.events())
    assert m._uav.link.phase in ("landing", "aborted", "done")  # the UAV was told to land
    for _ in range(200):  # a crashed mission still steps its world and link (heartbeats, the landing)
        m.step()
    assert m.snapshot().phase == "failed"


def test_a_survey_whose_vehicle_never_answers_ends_failed_with_the_links_reason_in_the_report():
    import socket

    from app.evaluation.report import Evaluator
    from app.mavlink.transport import mavlink_endpoint

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:  # a port nobody sends to
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]

    class NoVehicle(SimBackend):  # the simulated world, but the ground link hears no PX4
        def mavlink(self):
            if not hasattr(self, "_silent"):
                self._silent = mavlink_endpoint(f"udpin:127.0.0.1:{port}")
            return self._silent

    s = load_scenario("localization_single")
    config = _config(s, "mission.explore=false", "mavlink.connect_timeout_s=2")
    m = Mission(config, NoVehicle(config, s))
    try:
        m.launch_survey()
        run_to_end(m, max_sim_s=60)
        report = Evaluator(None).report(m)
    finally:
        m._uav.link.close()
    assert report["phase"] == "failed"
    assert "no heartbeat and position from the vehicle" in report["last_error"], report["last_error"]
    assert any("survey_failed" in e["message"] for e in report["events"])  # the link's own word, not only info
    # in process the simulator's camera streams are counted too, with nothing on the way to lose
    assert sorted(f["topic"] for f in report["frames"]) == ["sim:color", "sim:depth"]
    assert all(f["received"] > 0 and f["lost"] == f["late"] == 0 for f in report["frames"]), report["frames"]
    assert m.status().frames == tuple(m.findings().frames)


def test_a_headless_wait_nobody_ends_fails_the_mission_with_why_and_lands_the_uav():
    # the operator's Hold leaves the survey interrupted_wait: with an operator it waits for them;
    # headless nobody lands the hovering UAV, so the bound ends it (issue 28: it waited 813 s)
    m = _mission(load_scenario("localization_single"), "mission.explore=false", "mission.headless_wait_s=5")
    m.launch_survey()
    while m.snapshot().link_phase != "survey":
        m.step()
    m.guided("hold")
    run_to_end(m, max_sim_s=600)
    snap = m.snapshot()
    assert snap.phase == "failed" and "internal error" not in snap.last_error
    assert "phase interrupted_wait" in snap.last_error and "mission.headless_wait_s = 5" in snap.last_error
    assert snap.t < 300  # the bound, not max_sim_s, ended it
    assert m._uav.link.phase in ("landing", "aborted")  # told to land


def test_refusals_and_a_time_limit_end_the_headless_mission_failed_with_why_and_no_traceback(caplog):
    from app.interfaces import UgvRefused
    from tests.console_server import FAST

    s = load_scenario("localization_single")
    quick = [o for o in FAST if not o.startswith("sim.world.speed")]
    m = _mission(s, *quick)

    def refused():
        raise UgvRefused("robot_1: nothing subscribes to /robot_1/cmd_vel after 10 s")

    m._backend.ugvs["robot_1"].start = refused
    m.launch_survey()
    run_to_end(m, max_sim_s=600)
    snap = m.snapshot()
    assert snap.phase == "failed" and not snap.crashed  # a cause the mission knows, not a broken mission
    assert snap.last_error == "the exploration was refused: robot_1: nothing subscribes to /robot_1/cmd_vel after 10 s"
    late = _mission(s, *quick)
    late.launch_survey()
    run_to_end(late, max_sim_s=5.0)
    assert late.snapshot().phase == "failed" and not late.snapshot().crashed
    assert late.snapshot().last_error == "the survey did not finish within 5 s of mission time"
    from app.backends.compose import SimProvider
    from app.session import open_session, run_headless

    session = open_session(SimProvider(s), _config(s, *quick))
    try:
        session.mission.launch_survey()  # launched already: the headless launch is refused
        report = run_headless(session, max_sim_s=60)
    finally:
        session.close()
    assert report["phase"] == "failed" and not session.mission.snapshot().crashed
    assert session.mission.snapshot().last_error == "the survey was refused: cannot launch a survey in phase 'survey'"
    assert not [r for r in caplog.records if r.exc_info]  # said in one line each, no traceback
