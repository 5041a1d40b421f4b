"""TIMESYNC: the ground link puts the camera host's clock on the vehicle's, and the mission maps
frame stamps through it; a forged TIMESYNC answer is refused."""

from __future__ import annotations

import pytest

from app.config import load_config
from app.mavlink.link import UavLink
from app.mavlink.transport import mavlink2 as mav, memory_pipe
from app.sim.px4 import SimulatedPx4
from app.sim.scenario import load_scenario

OFFSET_S, DRIFT = 0.3, 20e-6


def _host(t: float) -> float:
    return t + OFFSET_S + DRIFT * t


def test_timesync_estimates_the_host_to_vehicle_offset_and_follows_the_drift():
    cfg = load_config("/dev/null")
    ground, vend = memory_pipe()
    px4 = SimulatedPx4(cfg, load_scenario("full_two_ugvs"), vend, seed=1, boot_s=-12.0)  # booted before us
    link = UavLink(cfg, ground, host_clock=_host)
    t = 0.0
    while t < 60.0:
        px4.step(t)
        link.update(t)
        t += 0.01
    true_offset = px4.time_boot_s - _host(t - 0.01)  # vehicle - host, now
    assert link.timesync.samples > 50
    assert link.timesync.offset_s == pytest.approx(true_offset, abs=0.001)
    assert link.timesync.to_vehicle(_host(30.0)) == pytest.approx(30.0 + 12.0, abs=0.001)


def test_a_forged_timesync_answer_is_refused():
    cfg = load_config("/dev/null")
    ground, vend = memory_pipe()
    px4 = SimulatedPx4(cfg, load_scenario("full_two_ugvs"), vend, seed=1)
    link = UavLink(cfg, ground, host_clock=_host)
    forger = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    for i in range(500):
        px4.step(i * 0.01)
        ground._inbox.append(bytes(forger.timesync_encode(int(99e9), 123456789).pack(forger)))
        link.update(i * 0.01)
    assert link.rx_stats()["unexpected_timesync"] == 500
    assert abs(link.timesync.offset_s + OFFSET_S) < 0.01  # the forged 99 s never entered the estimate


@pytest.mark.slow
@pytest.mark.parametrize("timesync", [True, False])
def test_camera_clock_offset_is_undone_by_timesync_in_a_whole_survey(timesync):
    """Issue 13: 0.3 s offset, 20 ppm drift, 5 ms jitter; the default estimator within 1.5 cm with
    TIMESYNC, and visibly worse when the stamps are taken as vehicle time."""
    from app.sweep.task import run_scenario
    cfg = load_config("/dev/null", overrides=[
        "mission.explore=false", f"mission.timesync={str(timesync).lower()}", "sim.camera.clock_offset_s=0.3",
        "sim.camera.clock_drift_ppm=20", "sim.camera.clock_jitter_ms=5"])
    report = run_scenario(cfg, load_scenario("localization_single"))
    err = report["localization"]["max_position_error_m"]
    if timesync:
        assert err <= 0.015
    else:
        assert err > 0.02  # 0.3 s at 0.10 m/s is 3 cm of along-track error
