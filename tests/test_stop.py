"""Stop means stop: Abort, the emergency stop and every other end of a mission leave no UGV moving,
measured with the simulator's own truth (true poses, contacts), not with what the fleet believes."""

from __future__ import annotations

import math

import pytest

from app.backends.compose import SimProvider
from app.backends.sim import SimBackend
from app.config import load_config
from app.mission.mission import Mission, MissionConflict
from app.mission.runner import MissionRunner, safe_step
from app.session import open_session
from app.sim.scenario import load_scenario
from tests.console_server import FAST

STOP_LIMIT_M = 0.02  # the bound on how far a UGV may move after Abort
HOLD_S = 10.0  # simulated time watched after the stop


def _exploring(*extra: str) -> tuple[Mission, SimBackend]:
    """A mission on full_two_ugvs in exploration, both UGVs driving at speed (true speed from the simulator)."""
    scenario = load_scenario("full_two_ugvs")
    config = load_config(None, scenario.site().config_overrides() + [o for o in FAST if not o.startswith("sim.world.speed")]
                         + list(extra))
    backend = SimBackend(config, scenario)
    mission = Mission(config, backend)
    mission.launch_survey()
    while mission.snapshot().phase == "survey":
        mission.step()
    assert mission.snapshot().phase == "map_initialised", mission.snapshot().last_error
    mission.start_exploration()
    ugvs = backend.sim.ugvs
    t_end = mission.snapshot().t + 120.0
    while not all(abs(u.v) > 0.15 for u in ugvs.values()):
        mission.step()
        assert mission.snapshot().phase == "exploration" and mission.snapshot().t < t_end, "the UGVs never drove at speed"
    return mission, backend


def _watch(mission: Mission, backend: SimBackend, seconds: float) -> tuple[float, int]:
    """Step for `seconds` of simulated time: (largest true displacement of any UGV [m], new contacts)."""
    start = {n: u.pose for n, u in backend.sim.ugvs.items()}
    contacts = sum(len(u.events) for u in backend.sim.ugvs.values())
    t_end = mission.snapshot().t + seconds
    moved = 0.0
    while mission.snapshot().t < t_end:
        mission.step()
        for n, u in backend.sim.ugvs.items():
            moved = max(moved, math.hypot(u.pose[0] - start[n][0], u.pose[1] - start[n][1]))
    return moved, sum(len(u.events) for u in backend.sim.ugvs.values()) - contacts


@pytest.mark.slow
def test_abort_mid_exploration_stops_every_ugv_within_2_cm_and_no_contact_follows():
    mission, backend = _exploring()
    mission.abort()
    assert mission.snapshot().phase == "aborted"
    assert all(a.nav.handle is None for a in mission._fleet.agents.values())  # goals cancelled
    moved, contacts = _watch(mission, backend, HOLD_S)
    assert moved < STOP_LIMIT_M, f"a UGV moved {100 * moved:.1f} cm after Abort"
    assert contacts == 0
    assert all(u.v == 0.0 and u.w == 0.0 for u in backend.sim.ugvs.values())


@pytest.mark.slow
def test_emergency_stop_holds_against_any_command_until_released():
    mission, backend = _exploring()
    mission.emergency_stop()
    assert mission.snapshot().phase == "aborted" and mission.status().estop
    # whatever still commands a robot (a stale controller, another client), the stop holds on the next tick
    for ugv in backend.ugvs.values():
        ugv.cmd_vel(0.22, 0.0)
    moved, contacts = _watch(mission, backend, HOLD_S)
    assert moved < STOP_LIMIT_M and contacts == 0
    with pytest.raises(MissionConflict, match="emergency stop"):
        mission.launch_survey()
    mission.release_stop()
    assert not mission.status().estop
    moved, _ = _watch(mission, backend, 2.0)
    assert moved < 1e-9  # released, nothing moves until the operator starts anew


def test_the_emergency_stop_blocks_reset_and_scenario_change_until_released():
    scenario = load_scenario("localization_single")
    config = load_config(None, scenario.site().config_overrides())
    runner = MissionRunner(lambda c, n, **kw: open_session(SimProvider(scenario), c, n, **kw), config)
    try:
        runner.mission.emergency_stop()
        with pytest.raises(MissionConflict, match="emergency stop"):
            runner.reset()
        with pytest.raises(MissionConflict, match="emergency stop"):
            runner.load("holes")
        runner.mission.release_stop()
        assert runner.reset().snapshot().estop is False
    finally:
        runner.stop()


def test_exploration_timeout_stops_every_ugv():
    mission, backend = _exploring("mission.exploration_timeout_s=10")
    while mission.snapshot().phase == "exploration":
        mission.step()
    assert mission.snapshot().phase == "done" and "stopped after" in mission.events()[-1].message
    moved, contacts = _watch(mission, backend, HOLD_S)
    assert moved < STOP_LIMIT_M and contacts == 0


def test_a_failing_step_in_exploration_stops_every_ugv(monkeypatch):
    mission, backend = _exploring()

    def broken(now):
        raise RuntimeError("planner exploded")

    monkeypatch.setattr(mission, "_explore", broken)
    assert safe_step(mission)
    assert mission.snapshot().phase == "failed" and "planner exploded" in mission.snapshot().last_error
    moved, contacts = _watch(mission, backend, HOLD_S)
    assert moved < STOP_LIMIT_M and contacts == 0


@pytest.mark.slow
def test_a_lost_uav_link_in_exploration_leaves_the_ugvs_controlled_and_abort_still_stops_them():
    mission, backend = _exploring()
    backend.mavlink().impairment.cut()  # the UAV (landed) falls silent
    t_end = mission.snapshot().t + 10.0
    while mission.snapshot().t < t_end:
        mission.step()
    assert any("link_lost" in e.message for e in mission.events())
    assert mission.snapshot().phase == "exploration"  # the UGVs explore on their own sensors, still commanded
    mission.abort()  # the UAV cannot hear the land command; the UGVs stop all the same
    moved, contacts = _watch(mission, backend, HOLD_S)
    assert moved < STOP_LIMIT_M and contacts == 0
