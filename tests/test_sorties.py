"""The survey against the battery: the plan's flight time (pipeline/survey.py), its split into
sorties, the preflight's words, and whole headless and attended missions flown in sorties on a
tiny battery (app/mission/sorties.py, POST /api/survey/swap)."""

from __future__ import annotations

import dataclasses
import math

import pytest
from fastapi.testclient import TestClient

from app.backends.sim import SimBackend
from app.config import Config, ServerConfig, load_config
from app.evaluation.report import Evaluator
from app.mission import sorties
from app.mission.mission import Mission
from app.mission.runner import run_to_end
from app.sim.scenario import load_scenario
from app.sim.truth import SimTruth
from app.web.server import create_app, get_console
from pipeline.survey import (CameraFov, FlightLimits, SortieError, SurveyParams, endurance_s, fit_hints, plan_survey,
                             sortie_plan, split_sorties)

COLOR = CameraFov(69.0, 1280, 720)
DEPTH = CameraFov(87.0, 848, 480)
# a 200 mAh pack at the nominal 10 A: 54 s above the 25 % reserve, for a 76 s survey of full_two_ugvs
TINY = ("uav.speed_mps=0.3", "camera.color_width=640", "camera.color_height=480", "sim.px4.bat_capacity_mah=200",
        "sim.px4.battery_swap_s=20")
TOKEN = "sorties-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _rest_to_rest(d: float, v: float, a: float) -> float:
    return d / v + v / a if d >= v * v / a else 2 * math.sqrt(d / a)


# --- pure: the plan's time and its sorties ------------------------------------------------------

def test_a_sortie_time_is_its_climb_transits_lane_way_home_and_descent():
    p = SurveyParams(speed_mps=0.2, transit_speed_mps=0.4)
    plan = plan_survey((6.0, 3.0), p, cameras=[COLOR], start_xy=(0.5, 0.5), accel_mps2=1.0, climb_speed_mps=0.8,
                       descent_speed_mps=0.4)
    assert plan.limits == FlightLimits(1.0, 0.8, 0.4) and plan.n_lanes >= 2
    one = sortie_plan(plan, [1])
    a, b = one.waypoints[0, :2], one.waypoints[1, :2]
    start = plan.start[:2]
    h = plan.height_m
    expect = (_rest_to_rest(h, 0.8, 1.0) + _rest_to_rest(math.dist(start, a), 0.4, 1.0)
              + _rest_to_rest(math.dist(a, b), 0.2, 1.0) + _rest_to_rest(math.dist(b, start), 0.4, 1.0) + h / 0.4)
    assert math.isclose(one.duration_s, expect, rel_tol=1e-9)
    assert one.lane.tolist() == [1, 1, -1] and one.n_lanes == 1  # the whole plan's lane index is kept
    # every lane in one sortie is the whole plan again (it returns to the start too)
    whole = sortie_plan(plan, list(range(plan.n_lanes)))
    assert math.isclose(whole.duration_s, plan.duration_s) and math.isclose(whole.length_m, plan.length_m)


def test_endurance_is_the_charge_above_the_reserve_at_the_drain():
    assert math.isclose(endurance_s(100.0, 0.1, 25.0), 750.0)
    assert endurance_s(20.0, 0.1, 25.0) == 0.0
    with pytest.raises(ValueError, match="drain_pct_s = 0"):
        endurance_s(100.0, 0.0, 25.0)


def test_a_plan_that_does_not_fit_is_split_into_consecutive_lanes_each_within_its_battery():
    plan = plan_survey((14.0, 10.0), SurveyParams(), cameras=[COLOR, DEPTH], start_xy=(0.2, 0.2))
    assert split_sorties(plan, plan.duration_s, plan.duration_s)[0].plan is plan  # fits: the plan itself
    first, full = 300.0, 600.0
    out = split_sorties(plan, first, full)
    assert [k for s in out for k in s.lanes] == list(range(plan.n_lanes))  # every lane once, in flight order
    assert [s.number for s in out] == list(range(1, len(out) + 1))
    assert out[0].plan.duration_s <= first and all(s.plan.duration_s <= full for s in out[1:])
    for s in out[:-1]:  # greedy: one lane more would not have fitted
        more = sortie_plan(plan, list(s.lanes) + [s.lanes[-1] + 1])
        assert more.duration_s > (first if s.number == 1 else full)
    for s in out:  # each flight starts and ends above the take-off point
        assert s.plan.waypoints[-1, :2].tolist() == pytest.approx(plan.start[:2].tolist())
    with pytest.raises(SortieError, match=r"lane 1 alone needs \d+ s of flight, the battery in the vehicle gives 20 s"):
        split_sorties(plan, 20.0, full)


def test_the_hints_each_make_the_survey_fit_one_battery():
    area, start = (12.0, 8.0), (0.3, 0.3)
    params = SurveyParams()
    plan = plan_survey(area, params, cameras=[COLOR, DEPTH], start_xy=start)
    budget = 0.8 * plan.duration_s
    hints = {h.kind: h for h in fit_hints(area, params, cameras=[COLOR, DEPTH], start_xy=start, budget_s=budget,
                                          min_readings=10, min_seconds=5.0)}
    assert set(hints) == {"height", "speed", "area"}
    high = plan_survey(area, dataclasses.replace(params, height_m=hints["height"].value), cameras=[COLOR, DEPTH],
                       start_xy=start)
    fast = plan_survey(area, dataclasses.replace(params, speed_mps=hints["speed"].value), cameras=[COLOR, DEPTH],
                       start_xy=start)
    assert high.duration_s <= budget and fast.duration_s <= budget
    assert "colour frames must be processed at" in hints["speed"].text
    assert 0 < hints["area"].value < 1 and "lanes" in hints["area"].text


def test_the_preflight_says_the_survey_time_the_battery_time_and_the_sorties():
    plan = plan_survey((14.0, 10.0), SurveyParams(), cameras=[COLOR, DEPTH], start_xy=(0.2, 0.2))
    assert round(plan.duration_s / 60) == 23
    e = sorties.Endurance(100.0, 75.0 / 840.0, "nominal", 25.0, 840.0, 840.0)
    check = sorties.preflight_check(plan, e)
    assert check.name == "endurance" and check.ok
    assert check.detail.startswith("survey 23 min; battery 14 min with 25 % reserve: 2 sorties (lanes 1-")
    low = sorties.Endurance(30.0, 75.0 / 840.0, "nominal", 25.0, 56.0, 840.0)  # too little for any sortie
    check = sorties.preflight_check(plan, low)
    assert not check.ok and "the battery reads 30 %, sortie 1 needs" in check.detail
    unknown = sorties.Endurance(100.0, None, "unknown: BAT1_CAPACITY not set on the vehicle", 25.0, None, None)
    check = sorties.preflight_check(plan, unknown)
    assert check.ok and "BAT1_CAPACITY not set" in check.detail and "one flight" in check.detail


# --- whole missions on a tiny battery -----------------------------------------------------------

def _mission(*extra: str, name: str = "full_two_ugvs") -> tuple[Mission, Evaluator]:
    s = load_scenario(name)
    config = load_config(None, s.site().config_overrides() + list(TINY) + list(extra))
    backend = SimBackend(config, s, seed=1)
    return Mission(config, backend), Evaluator(SimTruth(s, backend.sim.world, backend.sim.truth))


def _step_until(m: Mission, cond, *, max_s: float, what: str) -> None:
    t_end = m.snapshot().t + max_s
    while not cond():
        assert m.snapshot().t <= t_end, f"not within {max_s} s: {what} (phase {m.snapshot().phase})"
        m.step()


@pytest.mark.slow
def test_a_headless_survey_on_a_tiny_battery_flies_two_sorties_and_localizes_every_ugv():
    m, ev = _mission("mission.explore=false")
    m.launch_survey()
    run_to_end(m, max_sim_s=600)
    report = ev.report(m)
    assert m.snapshot().phase == "map_initialised", m.snapshot().last_error
    assert report["success"]["ugvs_localized"] and report["success"]["poses_support_merging"]
    survey = report["survey"]
    flown = survey["sorties"]
    assert survey["sorties_planned"] == 2 and [s["number"] for s in flown] == [1, 2]
    assert sorted(k for s in flown for k in s["lanes"]) == list(range(1, survey["lanes"] + 1))
    for s in flown:  # each landed with its reserve, above PX4's low-battery failsafe (15 %)
        assert s["battery_end_pct"] > 20 and s["flown_s"] > 0.9 * s["planned_s"]
    assert flown[1]["battery_start_pct"] >= 95  # after the simulated swap
    assert survey["drain_source"].startswith("measured") and survey["drain_pct_s"] == pytest.approx(1.39, rel=0.05)
    messages = [e.message for e in m.events()]
    assert any("survey in 2 sorties" in t for t in messages) and any("sortie 1 of 2 landed" in t for t in messages)
    assert not any("Failsafe" in t for t in messages)


def _waiting_swap(m: Mission) -> bool:
    plan = m.status().battery_plan
    return plan is not None and plan.waiting_swap


class _Console:
    """What the swap route calls on the console: the real mission's command (stepped by the test)."""

    def __init__(self, mission: Mission):
        self.mission = mission

    def confirm_swap(self) -> None:
        self.mission.resume_survey(battery_swapped=True)

    def status(self) -> dict:  # the phase the route's answer names
        return {"phase": self.mission.snapshot().phase}


@pytest.mark.slow
def test_the_operator_confirms_the_swap_on_the_web_route_and_the_next_sortie_takes_off(tmp_path):
    m, _ = _mission("mission.explore=false", "mission.min_launch_battery_pct=0")
    config = dataclasses.replace(Config(), server=ServerConfig(token=TOKEN, param_sets_dir=str(tmp_path)))
    app = create_app(config, provider=None, view=False)
    app.dependency_overrides[get_console] = lambda: _Console(m)
    client = TestClient(app, base_url="http://127.0.0.1")
    try:
        for headers in ({}, {"Authorization": "Bearer wrong"}):
            assert client.post("/api/survey/swap", headers=headers, json={}).status_code == 401
        r = client.post("/api/survey/swap", headers=AUTH, json={})
        assert r.status_code == 409 and "no survey flies" in r.json()["detail"]
        _step_until(m, lambda: all(c.ok for c in m.status().preflight), max_s=10, what="the preflight passes")
        endurance = {c.name: c for c in m.status().preflight}["endurance"]
        assert "2 sorties (lanes 1-2, lane 3) with battery swaps" in endurance.detail
        m.launch_survey(preflight=True)
        _step_until(m, lambda: _waiting_swap(m), max_s=120, what="the first sortie to land")
        r = client.post("/api/survey/swap", headers=AUTH, json={})  # the pack in the vehicle is still the flown one
        assert r.status_code == 409 and "sortie 2 needs" in r.json()["detail"]
        _step_until(m, lambda: m.status().uav.battery_pct >= 99, max_s=60, what="the simulated swap")
        for _ in range(300):  # a headless mission would take off now; the console waits for the operator
            m.step()
        assert m.status().battery_plan.waiting_swap and not m.status().uav.armed
        r = client.post("/api/survey/swap", headers=AUTH, json={})
        assert r.status_code == 200, r.text
        _step_until(m, lambda: m.status().uav.armed, max_s=30, what="the second sortie to take off")
        plan = m.status().battery_plan
        assert plan.sortie == 2 and not plan.waiting_swap and plan.sorties[0].flown_s is not None
        r = client.post("/api/survey/swap", headers=AUTH, json={})
        assert r.status_code == 409 and "no battery swap is awaited" in r.json()["detail"]
    finally:
        client.close()
        app.state.stop_pool.shutdown(wait=True)
