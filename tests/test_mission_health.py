"""Results that never mislead, alarms and guided commands, headless: the real mission, simulated
PX4 and ground link over MAVLink bytes (app/mission/health.py, Mission.guided, the report's
success_state)."""

from __future__ import annotations

import numpy as np
import pytest

from app.config import load_config
from app.backends.sim import SimBackend
from app.evaluation.report import Evaluator
from app.mission import health
from app.mission.mission import Mission, MissionConflict
from app.sim.scenario import load_scenario
from app.sim.truth import SimTruth
from pipeline.obstacle_map import TallStructures
from pipeline.obstacles import ObstacleCluster

QUICK = ("uav.speed_mps=0.3", "camera.color_width=640", "camera.color_height=480")


def _mission(name: str, *extra: str, seed: int | None = 1) -> tuple[Mission, Evaluator]:
    s = load_scenario(name)
    config = load_config(None, s.site().config_overrides() + list(QUICK) + list(extra))
    backend = SimBackend(config, s, seed=seed)
    return Mission(config, backend), Evaluator(SimTruth(s, backend.sim.world, backend.sim.truth))


def _step_until(m: Mission, cond, *, max_s: float, what: str, ev: Evaluator | None = None) -> None:
    t_end = m.snapshot().t + max_s
    while not cond():
        if m.snapshot().t > t_end:
            raise AssertionError(f"not within {max_s} s of mission time: {what} (phase {m.snapshot().phase}, "
                                 f"link {m._uav.link.phase}, {m.snapshot().last_error})")
        m.step()
        if ev is not None:
            ev.observe(m.snapshot())


def _flying(m: Mission) -> bool:
    tel = m._uav.link.telemetry
    return m._uav.link.phase == "survey" and tel.airborne and tel.altitude_m > 1.0


def _ids(m: Mission) -> set[str]:
    return {a.id for a in m.status().alarms}


def test_preflight_names_each_check_from_what_the_vehicle_and_camera_report():
    m, _ = _mission("localization_single", "sim.px4.bat_initial_pct=18")
    checks = {c.name: c for c in m.status().preflight}
    assert set(checks) == {"battery", "endurance", "link", "estimate", "camera", "commands"}
    assert not any(c.ok for c in checks.values() if c.name != "commands")
    assert checks["commands"].ok and checks["commands"].detail == "robot_1: commands would be heard"  # in process
    with pytest.raises(MissionConflict, match="preflight failed: battery: no battery report") as err:
        m.launch_survey(preflight=True)
    assert all(name in str(err.value) for name in ("link:", "estimate:", "camera:"))
    _step_until(m, lambda: all(c.ok for c in m.status().preflight if c.name not in ("battery", "endurance")),
                max_s=10, what="checks pass")
    checks = {c.name: c for c in m.status().preflight}
    assert not checks["battery"].ok and "18 %" in checks["battery"].detail
    assert not checks["endurance"].ok and "the battery reads 18 %" in checks["endurance"].detail
    with pytest.raises(MissionConflict) as err:
        m.launch_survey(preflight=True)
    assert "battery: 18 %" in str(err.value) and "camera:" not in str(err.value) and m.snapshot().phase == "idle"
    m._uav.link.end.impairment.cut()  # the vehicle falls silent: link and estimate go stale
    _step_until(m, lambda: not {c.name: c.ok for c in m.status().preflight}["link"], max_s=10, what="link check fails")
    assert not {c.name: c.ok for c in m.status().preflight}["estimate"]
    assert "link_lost" in _ids(m)
    m._uav.link.end.impairment.restore()
    _step_until(m, lambda: "link_lost" not in _ids(m), max_s=10, what="the link alarm to clear")
    msgs = [(e.level, e.message) for e in m.events() if e.source == "alarm"]
    assert any(lv == "error" and "link lost" in msg for lv, msg in msgs) and any("cleared" in msg for _, msg in msgs)


def test_an_idle_camera_delivers_what_the_preflight_needs_only_and_one_that_dies_fails_it():
    m, _ = _mission("localization_single")
    backend = m._backend
    delivered = {"color": 0, "depth": 0}
    poll = backend.cameras.poll

    def counted():
        color, depth = poll()
        delivered["color"] += len(color)
        delivered["depth"] += len(depth)
        return color, depth

    backend.cameras.poll = counted
    window_s = m.config.mission.preflight_camera_s
    camera_ok = lambda: {c.name: c.ok for c in m.status().preflight}["camera"]  # noqa: E731
    _step_until(m, camera_ok, max_s=window_s, what="the idle camera's first frames")
    t0 = m.snapshot().t
    while m.snapshot().t < t0 + 10 * window_s:
        m.step()
        assert camera_ok(), f"the camera check failed while idle at t = {m.snapshot().t:.2f} s"
    # one of each kind per half window (20 in 10 windows), not the processing rates (5 and 1 Hz: 300 and 60)
    assert all(18 <= n <= 22 for n in delivered.values()), delivered
    backend.sim.enable("color", False)  # the colour camera dies while idle
    t_dead = m.snapshot().t
    _step_until(m, lambda: not camera_ok(), max_s=window_s + 1.0, what="the camera check to fail")
    assert m.snapshot().t - t_dead <= window_s + 0.1
    with pytest.raises(MissionConflict, match="camera:"):
        m.launch_survey(preflight=True)
    backend.sim.enable("color", True)
    _step_until(m, camera_ok, max_s=window_s, what="the camera check to pass again")
    m.launch_survey(preflight=True)  # a survey takes every frame at the processing rates again
    delivered.update(color=0, depth=0)
    t0 = m.snapshot().t
    _step_until(m, lambda: m.snapshot().t >= t0 + 10.0, max_s=11.0, what="10 s of survey")
    assert delivered["color"] >= 45 and delivered["depth"] >= 9, delivered


def test_low_battery_failsafe_is_an_alarm_and_blocks_the_resume_it_would_undo():
    # 15.4 % at boot: PX4's low-battery failsafe (BAT_LOW_THR 15 %, COM_LOW_BAT_ACT return) in the survey
    m, _ = _mission("localization_single", "sim.px4.bat_initial_pct=15.4", "mission.explore=false")
    m.launch_survey()
    _step_until(m, lambda: "px4_failsafe" in _ids(m), max_s=120, what="the failsafe alarm")
    alarms = {a.id: a for a in m.status().alarms}
    assert alarms["px4_failsafe"].severity == "critical" and "Failsafe" in alarms["px4_failsafe"].text
    assert "battery_low" in alarms and m.status().alarms  # in the status the console serves
    assert any(e.source == "alarm" and e.level == "error" and "failsafe" in e.message.lower() for e in m.events())
    _step_until(m, lambda: m.snapshot().phase != "survey", max_s=200, what="the survey to end")
    assert m.snapshot().phase == "failed" and "battery" in m.snapshot().last_error
    # landed and disarmed: the failsafe is over, the low battery is not, and Resume is not offered
    _step_until(m, lambda: "px4_failsafe" not in _ids(m), max_s=30, what="the failsafe to clear")
    assert "battery_low" in _ids(m)
    assert m.status().resume_available is False  # and why, as the refusal says:
    with pytest.raises(MissionConflict, match="battery low"):
        m.resume_survey()


def test_guided_return_ends_the_survey_as_interrupted_and_resume_is_offered_only_when_it_flies():
    m, _ = _mission("localization_single", "mission.explore=false")
    with pytest.raises(MissionConflict, match="not heard"):
        m.guided("land")
    _step_until(m, lambda: m._uav.link.telemetry.link_up, max_s=5, what="the vehicle heard")
    with pytest.raises(MissionConflict, match="not flying"):
        m.guided("hold")  # on the ground
    m.launch_survey()
    start = np.array(m.site.uav_start)
    _step_until(m, lambda: _flying(m) and np.hypot(*(m._uav.link.telemetry.position_enu[:2] - start)) > 0.5,
                max_s=60, what="the UAV on its lane, away from home")
    away = m._uav.link.telemetry.position_enu.copy()
    handle = m.guided("return")
    assert handle.answer() is None  # sent, not yet answered: the vehicle answers in a later step
    _step_until(m, lambda: m._uav.link.telemetry.mode == "AUTO.RTL", max_s=10, what="PX4 in RTL")
    assert handle.answer() == "ACCEPTED"
    assert m.status().resume_available is False
    with pytest.raises(MissionConflict, match="on its way down"):
        m.resume_survey()  # refused, nothing changed
    assert m.status().uav.survey_interrupted
    _step_until(m, lambda: m.snapshot().phase != "survey", max_s=120, what="the landing at home")
    landed = m._uav.link.telemetry.position_enu
    assert np.hypot(*(landed[:2] - start)) < 0.15 < np.hypot(*(away[:2] - start))  # home, not where it was
    assert m.snapshot().phase == "failed" and "operator return" in m.snapshot().last_error
    survey_s = m.findings().timers["survey_s"]
    for _ in range(300):
        m.step()
    assert m.findings().timers["survey_s"] == survey_s and m.status().mission_time_s == survey_s  # stopped with the survey
    assert m.status().resume_available
    m.resume_survey()  # offered, and it succeeds: takes off again and flies the survey to its end
    _step_until(m, lambda: m.snapshot().phase != "survey", max_s=300, what="the resumed survey to end")
    assert m.snapshot().phase == "map_initialised", m.snapshot().last_error
    assert m.findings().timers["survey_s"] > survey_s


def test_success_states_are_pending_until_decided_and_fail_on_an_abort():
    m, ev = _mission("localization_single", "mission.exploration_timeout_s=10")
    r = ev.report(m)
    assert all(v == "pending" for v in r["success_state"].values()) and not any(r["success"].values())
    m.launch_survey()
    _step_until(m, lambda: m.snapshot().phase != "survey", max_s=300, what="the survey", ev=ev)
    state = ev.report(m)["success_state"]
    assert m.snapshot().phase == "map_initialised" and state["ugvs_localized"] == "pass"
    assert state["obstacles_in_costmaps"] == state["safe_traversal"] == state["all"] == "pending"
    m.start_exploration()
    for _ in range(3):  # the report before the first merge of the map (was an HTTP 500)
        m.step()
        r = ev.report(m)
        assert r["success_state"]["safe_traversal"] == "pending" and not r["success"]["safe_traversal"]
    _step_until(m, lambda: m._fleet.merged is not None, max_s=30, what="the first merge", ev=ev)
    m.abort()
    r = ev.report(m)
    assert r["success_state"]["safe_traversal"] == "fail" and r["success_state"]["all"] == "fail"
    assert r["success"]["all"] is False and r["success"]["ugvs_localized"] is True
    t_expl = r["exploration"]["time_s"]
    for _ in range(500):
        m.step()
        ev.observe(m.snapshot())
    again = ev.report(m)
    assert again["exploration"]["time_s"] == t_expl == again["timing"]["exploration_s"]


def test_a_bumper_contact_is_an_alarm_and_fails_safe_traversal_at_once():
    m, ev = _mission("localization_single", "mission.exploration_timeout_s=120")
    m.launch_survey()
    _step_until(m, lambda: m.snapshot().phase != "survey", max_s=300, what="the survey", ev=ev)
    m.start_exploration()
    name = m.site.ugvs[0].name

    def straight_on() -> bool:  # after every step, override the fleet's command: into whatever is ahead
        m._backend.ugvs[name].cmd_vel(0.2, 0.0)
        return bool(m._fleet.contacts)

    _step_until(m, lambda: m.step() or ev.observe(m.snapshot()) or straight_on(), max_s=60, what="a bumper press")
    _step_until(m, lambda: f"contact:{name}" in _ids(m), max_s=1, what="the contact alarm")
    alarm = next(a for a in m.status().alarms if a.id == f"contact:{name}")
    assert alarm.severity == "critical" and name in alarm.text
    assert any(e.source == "alarm" and e.level == "error" and "bumper" in e.message for e in m.events())
    r = ev.report(m)
    assert m.snapshot().phase == "exploration" and r["success_state"]["safe_traversal"] == "fail"
    assert r["success_state"]["all"] == "fail" and r["success"]["safe_traversal"] is False
    m._backend.ugvs[name].stop()
    _step_until(m, lambda: f"contact:{name}" not in _ids(m), max_s=health.CONTACT_HOLD_S + 20,
                what="the contact alarm to clear once no press comes")


def cluster(xy) -> ObstacleCluster:
    """A 0.3 m obstacle cluster of the planar points `xy` (what a wall test needs of one)."""
    xy = np.asarray(xy)
    return ObstacleCluster(0, tuple(xy.mean(axis=0)), (*xy.min(axis=0), *xy.max(axis=0)), 0.3, len(xy), xy)


def test_wall_bases_are_counted_apart_from_obstacles():
    area = (4.0, 3.0)

    wall = cluster(np.c_[np.linspace(0.5, 3.5, 50), np.full(50, 2.99)])
    box = cluster(np.c_[np.linspace(1.9, 2.1, 20), np.full(20, 1.5)])
    corner_box = cluster(np.c_[np.linspace(0.05, 0.25, 20), np.full(20, 0.2)])  # mostly off the wall
    assert health.is_wall(wall, area, 0.08) and not health.is_wall(box, area, 0.08)
    assert not health.is_wall(corner_box, area, 0.08)
    assert health.wall_mask(np.array([[-0.05, 1.0], [4.1, 1.0], [2.0, 0.05], [2.0, 0.2]]), area, 0.08).tolist() \
        == [True, True, True, False]


def test_the_base_of_an_inner_wall_the_uav_saw_standing_tall_is_a_wall_not_an_obstacle():
    area = (8.0, 6.0)
    tall = TallStructures()
    y = np.linspace(0.0, 3.0, 300)
    for _ in range(2):  # two frames' above-cap points along an inner wall at x = 4 m, 4 cm thick, 0.3 m tall
        tall.add(np.c_[4.0 + 0.04 * np.random.default_rng(1).random(300), y, np.full(300, 0.3)], 0.2)
    tall.add(np.array([[6.0, 5.0, 0.5]]), 0.2)  # one stray pixel marks nothing
    tall.add(np.c_[np.full(50, 1.0), np.linspace(4.0, 4.2, 50), np.full(50, 0.21)], 0.2)  # a box's top at the cap
    box_at_the_cap = cluster(np.c_[np.full(20, 1.0), np.linspace(4.0, 4.2, 20)])
    base = cluster(np.c_[np.full(40, 3.97), np.linspace(0.5, 2.5, 40)])
    box_beside = cluster(np.c_[np.linspace(4.15, 4.45, 30), np.full(30, 1.5)])  # 11 cm off the wall's face
    box_under_the_stray = cluster(np.c_[np.linspace(5.9, 6.1, 20), np.full(20, 5.0)])
    assert not health.is_wall(base, area, 0.08), "without the UAV's tall evidence only the boundary counts"
    assert health.is_wall(base, area, 0.08, tall)
    assert not health.is_wall(box_beside, area, 0.08, tall)
    assert not health.is_wall(box_under_the_stray, area, 0.08, tall)
    assert not health.is_wall(box_at_the_cap, area, 0.08, tall)
    assert health.wall_mask(np.array([[4.02, 1.0], [4.2, 1.0], [4.0, 4.0]]), area, 0.08, tall).tolist() == [True, False, False]


def _surveyed(name: str, max_s: float):
    """A mission on `name` after its survey (no exploration): the mission, its status, its report."""
    m, ev = _mission(name, "mission.explore=false", "sim.camera.depth_process_hz=1")
    m.launch_survey()
    _step_until(m, lambda: m.snapshot().phase != "survey", max_s=max_s, what="the survey", ev=ev)
    return m, m.status(), ev.report(m)


@pytest.mark.slow
def test_the_inner_walls_of_rooms_three_ugvs_are_not_counted_as_obstacles():
    _, st, r = _surveyed("rooms_three_ugvs", max_s=1200)
    assert r["obstacles"]["detected_count"] == len(r["obstacles"]["truth"]) == 9, r["obstacles"]
    assert st.obstacle_count == 9, (st.obstacle_count, st.wall_cluster_count)  # was 11: two inner-wall bases


@pytest.mark.slow
def test_the_status_counts_the_obstacles_the_report_scores_and_the_walls_apart():
    m, st, r = _surveyed("full_two_ugvs", max_s=900)
    assert st.obstacle_count == r["obstacles"]["clusters"] and st.wall_cluster_count == r["obstacles"]["wall_clusters"]
    assert st.wall_cluster_count >= 1  # the arena's walls are seen from 1.25 m
    assert r["obstacles"]["detected_count"] == 3 and st.obstacle_count == 3, (st.obstacle_count, r["obstacles"])
    inner = m.snapshot().obstacle_cloud_without_walls
    assert len(inner) < len(m.snapshot().obstacle_cloud) and not health.wall_mask(inner[:, :2], m.site.area, 0.08).any()


def test_obstacles_in_costmaps_needs_every_found_obstacle_in_every_ugv_costmap():
    m, ev = _mission("holes")
    m.launch_survey()
    _step_until(m, lambda: m.snapshot().phase != "survey", max_s=600, what="the survey", ev=ev)
    assert m.snapshot().phase == "map_initialised", m.snapshot().last_error
    m.start_exploration()
    m.step()
    obstacles = m.findings().obstacles
    assert len(obstacles) >= 3  # the three holes
    assert ev.report(m)["success_state"]["obstacles_in_costmaps"] == "pass"
    # one UGV's costmap loses one hole (as a costmap that missed the UAV layer's update would)
    agent = next(iter(m._fleet.agents.values()))
    cm = agent.nav.costmap
    rc = cm.grid.world_to_cell(obstacles[0].xy)
    cm.uav[rc[:, 0], rc[:, 1]] = 0
    assert cm.uav_share(obstacles[0].xy) == 0.0
    assert ev.report(m)["success_state"]["obstacles_in_costmaps"] == "fail"


SURVEY_PART_S = 40.0


def _surveyed_cloud(*, previews: bool) -> tuple[np.ndarray, int]:
    """The holes survey's obstacle cloud (thesis mode: its RANSAC over the whole cloud depends on
    the draws), with or without the live preview (app/viz/layers.py)
    re-segmenting every new depth frame with other thresholds, as the Tuning tab's trial values
    do, between the mission's steps."""
    import dataclasses

    from app.viz.layers import SegmentationPreview

    m, _ = _mission("holes", "mission.explore=false", "obstacles.mode=thesis", seed=4)
    m.launch_survey()
    view, drawn, seen = SegmentationPreview(), 0, None
    trial = dataclasses.replace(m._obstacles.params, plane_threshold_m=0.012)
    # the first SURVEY_PART_S of the flight: its RANSAC draws are as many as a whole survey's, per frame
    while m.snapshot().phase == "survey" and m.snapshot().t < SURVEY_PART_S:
        m.step()
        if previews and m.snapshot().latest_depth is not None and m.snapshot().latest_depth is not seen:
            seen = m.snapshot().latest_depth
            drawn += view.current(seen, trial).preview
    assert m.snapshot().phase == "survey", m.snapshot().last_error
    return m.snapshot().obstacle_cloud, drawn


@pytest.mark.slow
def test_a_mission_repeats_whatever_the_live_preview_draws_from_open3d():
    alone, _ = _surveyed_cloud(previews=False)
    beside, drawn = _surveyed_cloud(previews=True)
    assert drawn > 5  # the preview ran RANSAC on its own between the mission's frames
    assert len(alone) > 100 and np.array_equal(alone, beside)
