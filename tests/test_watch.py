"""The UAV's watch during the exploration (issue 24): the planner (pipeline/watch.py), the link's
flight that ends in a hover, and a whole headless mission with `uav.watch` on."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from app.backends.compose import SimProvider
from app.backends.sim import SimBackend
from app.config import load_config
from app.mavlink.link import run_lockstep
from app.mission.mission import Mission
from app.mission.watch import Watch
from app.session import open_session, run_headless
from app.sim.scenario import load_scenario
from pipeline.mount_calibration import calibrated_mount
from pipeline.params import ParamError, from_mapping
from pipeline.survey import CameraFov, SurveyParams
from pipeline.watch import choose_look, ellipse, fix_covariance, look_height, sigma_major

CAMERA = CameraFov(69.0, 640, 480)
BOARD = 0.2
PARAMS = SurveyParams(watch=True)


@dataclass
class B:
    x: float
    y: float
    covariance: np.ndarray


def cov(sx, sy=None, syaw_deg=1.0):
    sy = sx if sy is None else sy
    return np.diag([sx ** 2, sy ** 2, math.radians(syaw_deg) ** 2])


def choose(beliefs, *, here=(1.0, 1.0, 1.25), battery=90.0, drain=0.05, params=PARAMS):
    return choose_look(beliefs, here_xyz=here, home_xy=(0.2, 0.2), area=(4.0, 4.0), battery_pct=battery,
                       drain_pct_s=drain, params=params, camera=CAMERA, board_m=BOARD)


def test_the_most_uncertain_ugv_is_looked_at_first():
    c = choose({"a": B(1.0, 1.0, cov(0.05)), "b": B(3.0, 3.0, cov(0.20))})
    assert c.look is not None and c.look.ugv == "b"
    assert c.look.hover_xyz[:2] == (3.0, 3.0)
    assert c.look.sigma_m == pytest.approx(0.20)


def test_flight_time_weighs_against_a_far_ugv():
    # equal uncertainty: the nearer one gives more per second
    c = choose({"far": B(3.8, 3.8, cov(0.1)), "near": B(1.1, 1.0, cov(0.1))})
    assert c.look is not None and c.look.ugv == "near"


def test_no_look_below_the_minimum_uncertainty():
    c = choose({"a": B(1.0, 1.0, cov(0.01))})
    assert c.look is None and "watch_min_sigma_m" in c.why


def test_no_look_when_the_reserve_would_be_crossed():
    c = choose({"a": B(3.0, 3.0, cov(0.2))}, battery=31.0, drain=0.5)
    assert c.look is None and "watch_reserve_pct" in c.why and c.why.startswith("battery")
    assert choose({"a": B(3.0, 3.0, cov(0.2))}, battery=31.0, drain=0.0).look is not None


def test_a_look_the_battery_refuses_gives_way_to_one_it_allows():
    # the best look is far; a near one still fits above the reserve
    c = choose({"far": B(3.8, 3.8, cov(0.3)), "near": B(1.0, 1.0, cov(0.1))}, battery=40.0, drain=0.3,
               here=(1.0, 1.0, 1.25))
    assert c.look is not None and c.look.ugv == "near"
    assert 40.0 - c.look.needed_pct >= PARAMS.watch_reserve_pct


def test_height_makes_the_ellipse_fit_the_colour_footprint():
    low = look_height(0.01, CAMERA, PARAMS, BOARD)
    assert low == PARAMS.watch_height_m
    h = look_height(0.3, CAMERA, PARAMS, BOARD)
    assert PARAMS.watch_height_m < h <= PARAMS.watch_max_height_m
    across, along = CAMERA.footprint(h)
    if h < PARAMS.watch_max_height_m:
        assert min(across, along) / 2 == pytest.approx(2 * 0.3 + BOARD / 2)
    assert look_height(5.0, CAMERA, PARAMS, BOARD) == PARAMS.watch_max_height_m


def test_hover_point_stays_inside_the_area():
    c = choose({"a": B(-0.5, 4.5, cov(0.2))})
    assert c.look is not None
    x, y, _ = c.look.hover_xyz
    assert x == PARAMS.margin_m and y == 4.0 - PARAMS.margin_m


def test_ellipse_and_sigma():
    c = np.array([[0.04, 0, 0], [0, 0.01, 0], [0, 0, 0.001]])
    a, b, ang = ellipse(c)
    assert (a, b) == (pytest.approx(0.4), pytest.approx(0.2))
    assert abs(math.sin(ang)) == pytest.approx(0.0, abs=1e-9)
    assert sigma_major(c) == pytest.approx(0.2)


def test_fix_covariance_is_the_per_reading_spread_with_floors():
    est = np.diag([1e-6, 4e-6, 1e-6])
    out = fix_covariance(est, 100, PARAMS)
    # 100 readings: per-reading variance 1e-4 (1 cm) -> floored to 2 cm; 4e-4 (2 cm) stays at the floor
    assert out[0, 0] == pytest.approx(PARAMS.watch_fix_sigma_m ** 2)
    assert out[1, 1] == pytest.approx(max(4e-4, PARAMS.watch_fix_sigma_m ** 2))
    assert out[2, 2] == pytest.approx(max(1e-4, math.radians(PARAMS.watch_fix_sigma_deg) ** 2))
    big = fix_covariance(np.diag([1e-4, 1e-4, 1e-4]), 100, PARAMS)
    assert big[0, 0] == pytest.approx(1e-2)
    assert np.allclose(big, big.T)


def test_the_closing_round_finishes_the_look_then_looks_once_at_each_ugv_still_uncertain_and_flies_home():
    flights = []
    w = Watch(PARAMS, CAMERA, (4.0, 3.0), (0.2, 0.2), 0.0, lambda plan, hover: flights.append((plan, hover)))
    w.hovering((0.2, 0.2, 1.25))
    beliefs = {"a": B(1.0, 1.0, cov(0.2)), "b": B(3.0, 2.0, cov(0.1)), "c": B(2.0, 1.0, cov(0.01))}
    battery = {"battery_pct": 90.0, "drain_pct_s": 0.05}
    here = (0.2, 0.2, 1.25)
    w.begin(0.0, here_xyz=here, beliefs=beliefs, **battery)
    assert w.target == "a" and flights[-1][1]

    def hover_out(t0: float) -> float:  # the link reaches the hover, then the look's hover passes
        hover_at = w.legs[-1].look.hover_xyz
        w.update(t0, link_phase="hover", here_xyz=hover_at, beliefs=beliefs, battery_low=False, **battery)
        assert w.looking
        t1 = t0 + PARAMS.watch_hover_s + 0.1
        w.update(t1, link_phase="hover", here_xyz=hover_at, beliefs=beliefs, battery_low=False, **battery)
        return t1

    assert "finishes its look at a" in (w.end(5.0, here_xyz=(0.6, 0.6, 1.25), beliefs=beliefs, **battery) or "")
    t = hover_out(6.0)
    assert w.target == "b" and len(w.legs) == 2  # a is not looked at twice; c is certain enough
    beliefs["a"] = B(1.0, 1.0, cov(0.2))  # however uncertain it stays, the round looks at each UGV once
    hover_out(t + 10.0)
    assert w.phase == "home" and "the exploration ended" in w.why and len(w.legs) == 2
    assert flights[-1][1] is False  # the way home ends in a landing


def test_a_watch_waiting_when_the_exploration_ends_looks_at_the_uncertain_ugv_first():
    flights = []
    w = Watch(PARAMS, CAMERA, (4.0, 3.0), (0.2, 0.2), 0.0, lambda plan, hover: flights.append((plan, hover)))
    w.hovering((0.2, 0.2, 1.25))
    w.begin(0.0, here_xyz=(0.2, 0.2, 1.25), beliefs={"a": B(1.0, 1.0, cov(0.01))}, battery_pct=90.0, drain_pct_s=0.05)
    assert w.phase == "waiting"
    w.end(9.0, here_xyz=(0.2, 0.2, 1.25), beliefs={"a": B(1.0, 1.0, cov(0.2))}, battery_pct=90.0, drain_pct_s=0.05)
    assert w.target == "a" and w.phase == "flying"
    w.end(9.0, here_xyz=(0.2, 0.2, 1.25), beliefs={"a": B(1.0, 1.0, cov(0.01))}, battery_pct=90.0, drain_pct_s=0.05)
    assert w.target == "a"  # said twice, still the one round
    nothing = Watch(PARAMS, CAMERA, (4.0, 3.0), (0.2, 0.2), 0.0, lambda plan, hover: flights.append((plan, hover)))
    nothing.hovering((0.2, 0.2, 1.25))
    nothing.end(9.0, here_xyz=(0.2, 0.2, 1.25), beliefs={"a": B(1.0, 1.0, cov(0.01))}, battery_pct=90.0,
                drain_pct_s=0.05)
    assert nothing.phase == "home" and "watch_min_sigma_m" in nothing.why and flights[-1][1] is False


def test_watch_config_is_checked():
    with pytest.raises(ParamError, match="uav.watch"):
        from_mapping(SurveyParams, {"watch": True, "survey_mode": "mission"})
    with pytest.raises(ParamError, match="watch_max_height_m"):
        replace(PARAMS, watch_height_m=2.0, watch_max_height_m=1.0)
    with pytest.raises(ParamError, match="watch_reserve_pct"):
        from_mapping(SurveyParams, {"watch_reserve_pct": 1.0})


# --- the link: a flight that ends in a hover, the next leg from there, the landing at home ----------

@pytest.mark.slow
def test_a_flight_can_end_in_a_hover_and_the_next_leg_flies_on_from_there():
    from tests.test_uav_link import Rig

    rig = Rig("uav.height_m=0.6", "uav.speed_mps=0.5", "uav.transit_speed_mps=0.5")
    link = rig.link
    first = _leg(rig.plan, (1.5, 1.0, 0.8), start=(0.2, 0.2, 0.0))
    link.fly_survey(first, hover=True)
    run_lockstep(rig.veh.step, link.update, rig.record, stop=lambda: link.phase == "hover", max_s=120)
    assert np.linalg.norm(rig.veh.p - np.array([1.5, 1.0, 0.8])) < 0.1
    takeoffs = len(rig.events("takeoff_complete"))
    link.fly_survey(_leg(rig.plan, (0.5, 1.2, 0.8), start=(1.5, 1.0, 0.8)), hover=True)
    run_lockstep(rig.veh.step, link.update, rig.record, stop=lambda: link.phase == "hover", max_s=120)
    assert np.linalg.norm(rig.veh.p - np.array([0.5, 1.2, 0.8])) < 0.1
    assert len(rig.events("takeoff_complete")) == takeoffs and rig.veh.armed  # no landing, no second take-off
    link.fly_survey(_leg(rig.plan, (0.2, 0.2, 0.8), start=(0.5, 1.2, 0.8)))
    run_lockstep(rig.veh.step, link.update, rig.record, stop=lambda: link.done, max_s=120)
    assert link.phase == "done" and not rig.veh.armed
    assert np.hypot(*(rig.veh.p[:2] - np.array([0.2, 0.2]))) < 0.1


@pytest.mark.slow
def test_a_hovering_flight_lands_on_abort():
    from tests.test_uav_link import Rig

    rig = Rig("uav.height_m=0.6", "uav.speed_mps=0.5", "uav.transit_speed_mps=0.5")
    rig.link.fly_survey(_leg(rig.plan, (1.0, 1.0, 0.8), start=(0.2, 0.2, 0.0)), hover=True)
    run_lockstep(rig.veh.step, rig.link.update, rig.record, stop=lambda: rig.link.phase == "hover", max_s=120)
    assert rig.link.land_now()  # the stop path's NAV_LAND reaches a hovering vehicle
    rig.link.abort()
    run_lockstep(rig.veh.step, rig.link.update, rig.record, stop=lambda: rig.link.done, max_s=120)
    assert rig.link.phase == "aborted" and not rig.veh.armed


def _leg(survey_plan, to, *, start):
    to, start = np.array(to, float), np.array(start, float)
    return replace(survey_plan, waypoints=to.reshape(1, 3), lane=np.array([-1]), speed=np.array([0.5]),
                   start=np.array([start[0], start[1], 0.0]), n_lanes=0)


# --- a whole headless mission with the watch ------------------------------------------------------

# two UGVs in 4 x 3 m, a quick survey, UGVs slowed to a third so that the exploration outlasts a few looks
WATCH = ("sim.world.realism=field", "uav.watch=true", "uav.watch_min_sigma_m=0.0", "uav.watch_hover_s=2",
         "uav.speed_mps=0.3", "uav.transit_speed_mps=0.4", "planning.max_linear_mps=0.08",
         "mission.exploration_timeout_s=60")


def _watched(*extra: str):
    s = load_scenario("full_two_ugvs")
    config = load_config(None, s.site().config_overrides() + list(WATCH) + list(extra))
    session = open_session(SimProvider(s), config, seed=2)
    try:
        report = run_headless(session, max_sim_s=900)
        return report, session.mission, s
    finally:
        session.close()


@pytest.mark.slow
def test_a_watched_exploration_flies_looks_fuses_fixes_and_lands_at_home():
    r, m, s = _watched()
    w = r["exploration"]["watch"]
    assert r["phase"] == "done", r.get("last_error")
    assert w["legs_flown"] >= 1 and w["fixes_accepted"] >= 1, w
    assert w["battery_at_landing_pct"] is not None and w["phase"] == "landed"
    assert "exploration ended" in w["why"] or "watch_reserve_pct" in w["why"], w["why"]
    assert r["exploration"]["collisions"] == 0
    tel = m._uav.link.telemetry
    assert not tel.armed and np.hypot(*(tel.position_enu[:2] - np.array(s.uav.start))) < 0.15
    assert any(e.source == "watch" and "accepted" in e.message for e in m.events())
    # the exploration's time ends when the UGVs are done, not when the UAV has flown home after them
    start, end = m.snapshot().exploration_span
    done = next(e for e in m.events() if e.source == "mission"
                and (e.message == "mission complete" or e.message.startswith("exploration stopped")))
    assert start is not None and end is not None and end < done.t - 1.0
    assert r["timing"]["exploration_s"] == pytest.approx(end - start, abs=1e-3)
    status = m.status()
    assert status.watch is not None and status.watch.fixes_accepted == w["fixes_accepted"]
    assert all(u.belief_covariance is not None for u in status.ugvs)


@pytest.mark.slow
def test_the_watch_lands_at_its_battery_reserve():
    # three times the nominal drain: the survey leaves about 83 %, a reserve of 76 % ends the watch
    # after a few looks, before the exploration
    r, m, s = _watched("sim.px4.bat_hover_current_a=30", "uav.watch_reserve_pct=76", "mission.exploration_timeout_s=120")
    w = r["exploration"]["watch"]
    assert r["phase"] == "done", r.get("last_error")
    assert "watch_reserve_pct" in w["why"] and w["legs_flown"] >= 1, w
    assert 70.0 <= w["battery_at_landing_pct"] <= 77.0
    tel = m._uav.link.telemetry
    assert not tel.armed and np.hypot(*(tel.position_enu[:2] - np.array(s.uav.start))) < 0.15
    assert r["exploration"]["collisions"] == 0


@pytest.mark.slow
def test_the_emergency_stop_lands_a_watching_uav_and_stops_every_ugv():
    s = load_scenario("full_two_ugvs")
    config = load_config(None, s.site().config_overrides() + list(WATCH))
    backend = SimBackend(config, s, seed=2)
    m = Mission(config, backend)
    m.launch_survey()
    while m.snapshot().phase == "survey":
        m.step()
    m.start_exploration()
    while m.status().watch.phase != "looking":
        assert m.snapshot().phase == "exploration" and m.snapshot().t < 600, m.status().watch
        m.step()
    m.emergency_stop(now=True)  # the stop path: no lock, NAV_LAND to the hovering vehicle
    m.emergency_stop()
    t_end = m.snapshot().t + 120
    while m._uav.link.telemetry.armed or m.status().watch.phase != "landed":
        assert m.snapshot().t < t_end, (m._uav.link.phase, m.status().watch)
        m.step()
    assert m.snapshot().phase == "aborted" and m._uav.link.phase == "aborted"
    assert all(u.v == 0.0 and u.w == 0.0 for u in backend.sim.ugvs.values())  # the simulator's truth


# --- the survey's last flight ends in a hover that the watch takes on --------------------------------

def _stepped(*extra: str):
    s = load_scenario("full_two_ugvs")
    config = load_config(None, s.site().config_overrides() + list(WATCH) + list(extra))
    backend = SimBackend(config, s, seed=2)
    m = Mission(config, backend)
    m.launch_survey()
    return m, backend, s


def _step_while(m: Mission, keep_on, *, within_s: float = 900.0, watch_link=None) -> None:
    """Step `m` while `keep_on()` holds (bounded in mission time); `watch_link(m)` after every step."""
    t_end = m.snapshot().t + within_s
    while keep_on():
        assert m.snapshot().t < t_end, (m.snapshot().phase, m._uav.link.phase, m.status().watch)
        m.step()
        if watch_link is not None:
            watch_link(m)


@pytest.mark.slow
def test_the_uav_does_not_land_between_the_survey_and_the_first_look():
    m, _, s = _stepped()
    link = m._uav.link
    _step_while(m, lambda: m.snapshot().phase == "survey")
    assert m.snapshot().phase == "map_initialised", m.snapshot().last_error
    assert link.phase == "hover" and link.telemetry.armed and link.telemetry.landed_state == "IN_AIR"
    assert m.status().watch.phase == "waiting"
    takeoffs = sum(1 for e in link.events if e["type"] == "takeoff_complete")
    seen: list[tuple[str, str]] = []

    def record(mm: Mission) -> None:
        seen.append((mm._uav.link.phase, mm._uav.link.telemetry.landed_state))

    # the operator's console takes a while to press Start: the UAV hovers meanwhile
    t_press = m.snapshot().t + 5.0
    _step_while(m, lambda: m.snapshot().t < t_press, watch_link=record)
    assert m.snapshot().phase == "map_initialised" and link.phase == "hover"
    m.start_exploration()
    _step_while(m, lambda: m.status().watch.phase != "looking", watch_link=record)
    assert {p for p, _ in seen} <= {"hover", "survey"}, set(seen)
    assert {ls for _, ls in seen} == {"IN_AIR"}, set(seen)
    assert sum(1 for e in link.events if e["type"] == "takeoff_complete") == takeoffs  # no second take-off
    # the looks' sightings are placed through the localizer's mount: the self-calibrated one
    assert m._mount_tilt is not None and m._localizer is not None and m._latest_color is not None
    assert np.allclose(m._localizer.T_uav_camera, calibrated_mount(m._latest_color[0].T_uav_camera, m._mount_tilt))
    _step_while(m, lambda: m.snapshot().phase == "exploration")
    assert m.snapshot().phase == "done", m.snapshot().last_error
    assert link.phase == "done" and not link.telemetry.armed
    assert np.hypot(*(link.telemetry.position_enu[:2] - np.array(s.uav.start))) < 0.15


@pytest.mark.slow
def test_without_the_exploration_the_watched_survey_lands_as_before():
    m, _, _ = _stepped("mission.explore=false")
    _step_while(m, lambda: m.snapshot().phase == "survey")
    link = m._uav.link
    assert m.snapshot().phase == "map_initialised" and link.phase == "done" and not link.telemetry.armed
    assert m.status().watch.phase == "off"


@pytest.mark.slow
def test_a_survey_that_fails_at_its_end_lands_the_hovering_uav_at_home():
    m, _, s = _stepped("localization.min_readings=5000", "relook.max_flights=0")
    _step_while(m, lambda: m.snapshot().phase == "survey")
    assert m.snapshot().phase == "failed" and "not every UGV was localized" in m.snapshot().last_error
    link = m._uav.link
    _step_while(m, lambda: link.telemetry.armed or not link.done, within_s=120)
    assert link.phase == "done" and m.status().watch.phase == "landed"
    assert np.hypot(*(link.telemetry.position_enu[:2] - np.array(s.uav.start))) < 0.15


@pytest.mark.slow
def test_the_hover_before_the_exploration_ends_at_the_battery_reserve():
    # three times the nominal drain (the survey leaves about 83 %) and a reserve of 80 %: the UAV
    # hovers after the survey until the charge with the way home reaches it, then lands at home
    m, _, s = _stepped("sim.px4.bat_hover_current_a=30", "uav.watch_reserve_pct=80")
    link = m._uav.link
    _step_while(m, lambda: m.snapshot().phase == "survey")
    assert m.snapshot().phase == "map_initialised" and link.phase == "hover"
    _step_while(m, lambda: m.status().watch.phase == "waiting", within_s=300)
    m.start_exploration()  # pressed on the way home: the exploration goes on without the UAV, it still lands
    _step_while(m, lambda: link.telemetry.armed or not link.done, within_s=120)
    w = m.status().watch
    assert w.phase == "landed" and "watch_reserve_pct" in w.why, w
    assert np.hypot(*(link.telemetry.position_enu[:2] - np.array(s.uav.start))) < 0.15
    assert any("watch not flown" in e.message for e in m.events()) and w.legs == 0


@pytest.mark.slow
def test_a_relook_is_flown_on_from_the_surveys_hover_and_ends_in_one():
    # 0.7 of the colour frames lost: the survey is short of readings and a re-look flies
    m, _, _ = _stepped("sim.camera.drop_color_frames=0.7")
    link = m._uav.link
    seen: list[str] = []
    _step_while(m, lambda: m.snapshot().phase == "survey",
                watch_link=lambda mm: seen.append(mm._uav.link.phase) if "hover" in seen or
                mm._uav.link.phase == "hover" else None)
    assert m.snapshot().phase == "map_initialised", m.snapshot().last_error
    assert m.status().relook is not None and m.status().relook.flights >= 1
    assert seen and set(seen) <= {"hover", "survey"}, set(seen)  # from the first hover on, no landing
    assert link.phase == "hover" and sum(1 for e in link.events if e["type"] == "takeoff_complete") == 1


@pytest.mark.slow
def test_sorties_land_for_their_swap_and_only_the_last_ends_in_a_hover():
    from tests.test_sorties import TINY

    s = load_scenario("full_two_ugvs")
    config = load_config(None, s.site().config_overrides() + list(TINY) + ["uav.watch=true"])
    m = Mission(config, SimBackend(config, s, seed=1))
    m.launch_survey()
    _step_while(m, lambda: m.snapshot().phase == "survey")
    link = m._uav.link
    assert m.snapshot().phase == "map_initialised", m.snapshot().last_error
    flown = m.findings().survey["sorties"]
    assert len(flown) == 2 and flown[0]["ended_s"] is not None and flown[0]["battery_end_pct"] is not None
    assert flown[1]["ended_s"] is None and link.phase == "hover"  # the last one still up
    # the tiny pack is near its reserve: the watch takes it home and lands it before any exploration
    _step_while(m, lambda: link.telemetry.armed or not link.done, within_s=120)
    assert link.phase == "done" and "watch_reserve_pct" in m.status().watch.why


@pytest.mark.slow
def test_an_abort_while_the_uav_hovers_for_the_exploration_lands_it_where_it_is():
    m, _, _ = _stepped()
    link = m._uav.link
    _step_while(m, lambda: m.snapshot().phase == "survey")
    assert m.snapshot().phase == "map_initialised" and link.phase == "hover"
    here = link.telemetry.position_enu[:2].copy()
    m.abort(now=True)  # the stop path: NAV_LAND at once, no lock
    m.abort()
    _step_while(m, lambda: link.telemetry.armed or not link.done, within_s=120)
    assert m.snapshot().phase == "aborted" and link.phase == "aborted" and m.status().watch.phase == "landed"
    assert np.hypot(*(link.telemetry.position_enu[:2] - here)) < 0.15
