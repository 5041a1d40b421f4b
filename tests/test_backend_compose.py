"""The backend parts ([backend] clock, cameras, vehicle, ugvs): the presets, refused names and
combinations, and the simulated world's truth handed out beside the backend, never on it."""

from __future__ import annotations

import pytest

from app.backends.compose import PARTS, PRESETS, ComposedBackend, SimProvider, provider, selected, uses_ros
from app.backends.sim import SimDisplay
from app.config import load_config
from app.sim.scenario import load_scenario
from app.sim.truth import SimTruth
from pipeline.params import ParamError

SCENARIO = "localization_single"


def test_the_presets_fill_the_parts_left_empty():
    assert selected(load_config()) == PRESETS["sim"] == {"clock": "sim", "cameras": "sim", "vehicle": "sim",
                                                         "ugvs": "sim"}
    assert selected(load_config(overrides=["mission.backend=ros2"])) == PRESETS["ros2"] == {
        "clock": "ros2", "cameras": "ros2", "vehicle": "mavlink", "ugvs": "ros2"}
    mixed = load_config(overrides=["mission.backend=ros2", "backend.clock=wall"])
    assert selected(mixed) == {**PRESETS["ros2"], "clock": "wall"}
    assert uses_ros(mixed) and not uses_ros(load_config())


@pytest.mark.parametrize("kind", ["clock", "cameras", "vehicle", "ugvs"])
def test_an_unknown_part_is_refused_naming_the_key_and_the_parts(kind):
    with pytest.raises(ParamError) as err:
        selected(load_config(overrides=[f"backend.{kind}=zenoh"]))
    assert err.value.key == f"backend.{kind}" and err.value.value == "zenoh"
    for name in PARTS[kind]:
        assert repr(name) in err.value.allowed


@pytest.mark.parametrize("override, simulated", [
    ("backend.vehicle=mavlink", "backend.clock, backend.cameras, backend.ugvs"),  # an external PX4 SITL
    ("backend.cameras=ros2", "backend.clock, backend.vehicle, backend.ugvs"),
    ("backend.clock=wall", "backend.cameras, backend.vehicle, backend.ugvs"),
])
def test_the_simulated_world_does_not_mix_with_real_parts(override, simulated):
    with pytest.raises(ParamError) as err:
        selected(load_config(overrides=[override]))
    assert err.value.key == "backend"
    assert f"{simulated} = 'sim' cannot be combined with" in err.value.allowed
    assert "all of backend.clock, backend.cameras, backend.vehicle and backend.ugvs are 'sim'" in err.value.allowed
    assert "external PX4 SITL is not supported" in err.value.allowed


def test_the_command_line_refuses_a_bad_combination_before_anything_starts(capsys):
    from app.__main__ import main

    assert main(["mission", "--scenario", SCENARIO, "--set", "backend.vehicle=mavlink"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: backend = ") and "backend.vehicle = 'mavlink'" in err


def test_the_default_is_the_embedded_simulator_and_its_truth_stays_with_the_provider():
    config = load_config()
    scenario = load_scenario(SCENARIO)
    backends = provider(config, scenario)
    assert backends.simulated and backends.names() == SimProvider(scenario).names()
    backend = backends.open(None, config)
    try:
        assert isinstance(backend, ComposedBackend) and not backend.realtime and backend.ros is None
        assert set(backend.ugvs) == {u.name for u in scenario.ugvs}
        t0 = backend.clock.now()
        backend.step()
        assert backend.clock.now() == pytest.approx(t0 + config.backend.tick_s)
        # what the mission holds reaches no truth; the provider hands it to the evaluation and the display
        assert not {"sim", "vehicle", "scenario", "truth", "display", "ghosts"} & set(vars(backend))
        assert isinstance(backends.truth(backend), SimTruth)
        assert isinstance(backends.display(backend), SimDisplay)
    finally:
        backend.close()


def test_a_provider_knows_no_truth_of_a_backend_it_did_not_open():
    scenario = load_scenario(SCENARIO)
    mine, other = SimProvider(scenario), SimProvider(scenario)
    backend = mine.open(None, load_config())
    try:
        assert other.truth(backend) is None and other.display(backend) is None
    finally:
        backend.close()
