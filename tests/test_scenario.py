"""Scenario files: the built-ins load, and every bad case is refused with the place named."""

import copy
import tomllib

import pytest

from app.sim.scenario import SCENARIO_DIR, ScenarioError, builtin_scenarios, load_scenario, parse_scenario

BUILTINS = {"localization_single", "map_init_three", "twenty_boxes", "holes", "full_two_ugvs",
            "full_three_ugvs_trapped", "uneven_floor", "corridor_featureless"}


def test_builtins_load():
    assert BUILTINS <= set(builtin_scenarios())
    for name in BUILTINS:
        s = load_scenario(name)
        assert s.name == name and s.ugvs
    boxes = load_scenario("twenty_boxes").obstacles
    assert sorted(round(o.size[2] * 100) for o in boxes) == list(range(1, 21))
    assert all(o.size[:2] == (0.05, 0.05) for o in boxes)
    assert len(load_scenario("full_three_ugvs_trapped").ugvs) == 3


def _base():
    return tomllib.loads((SCENARIO_DIR / "full_two_ugvs.toml").read_text())


def _mutate(fn):
    d = copy.deepcopy(_base())
    fn(d)
    return d


@pytest.mark.parametrize("mutate, fragment", [
    (lambda d: d.pop("arena"), r"\[arena\]: missing section"),
    (lambda d: d["ugv"][0].pop("marker_id"), r"ugv\[0\].marker_id: missing"),
    (lambda d: d["ugv"][0].update(colour="red"), r"ugv\[0\].colour: unknown key"),
    (lambda d: d.update(extra={}), r"\[extra\]: unknown section"),
    (lambda d: d["ugv"][1].update(pose=[9.0, 1.0, 0.0]), r"ugv\[1\].pose .* outside the arena"),
    (lambda d: d["ugv"][0].update(pose=[1.5, 1.2, 0.0]), r"ugv\[0\].pose .* inside or on obstacle\[0\]"),
    (lambda d: d["ugv"][1].update(marker_id=3), r"ugv\[1\].marker_id = 3: duplicate marker id"),
    (lambda d: d["obstacle"][1].update(center=[1.55, 1.25]), r"obstacle\[1\] overlaps obstacle\[0\]"),
    (lambda d: d["obstacle"][0].update(kind="pyramid"), r"obstacle\[0\].kind = 'pyramid'"),
    (lambda d: d["obstacle"][0].update(size=[0.1, 0.1]), r"obstacle\[0\].size .* list of 3"),
    (lambda d: d["arena"].update(size=[0.1, 3.0]), r"arena.size\[0\] = 0.1: must be in"),
    (lambda d: d["arena"].update(terrain="rocky"), r"arena.terrain = 'rocky'"),
    (lambda d: d["ugv"][0].update(marker_id=-1), r"ugv\[0\].marker_id = -1"),
    (lambda d: d["obstacle"][2].update(center=[3.98, 0.6]), r"obstacle\[2\].center .* leaves the arena"),
])
def test_bad_scenarios_are_refused_with_the_place_named(mutate, fragment):
    with pytest.raises(ScenarioError, match=fragment):
        parse_scenario(_mutate(mutate))


def test_unknown_scenario_lists_builtins():
    with pytest.raises(ScenarioError, match="built-in: .*full_two_ugvs"):
        load_scenario("no_such_scenario")


def test_invalid_toml_file(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[scenario\nname='x'")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(p)
