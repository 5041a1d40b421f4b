"""Every input gap the issue lists, closed with an error naming the key, the value and what is
allowed; the scenario and config parsers fuzzed (Hypothesis): whatever comes in, the answer is a
parsed object or ScenarioError / ParamError, never another exception."""

from __future__ import annotations

import copy
import math
import tomllib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.config import SECTIONS, SimWorldConfig, load_config
from app.sim.scenario import MAX_SEED, SCENARIO_DIR, ScenarioError, load_scenario, parse_scenario
from pipeline.params import MAX_ECHO, ParamError, from_mapping

MAX_OBSTACLES = SimWorldConfig().scenario_max_obstacles
BASE = tomllib.loads((SCENARIO_DIR / "full_two_ugvs.toml").read_text())
FUZZ = settings(max_examples=300, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])

# what TOML can hold, with the values that broke parsers before: infinities, NaN, huge integers
scalars = st.one_of(st.none(), st.booleans(), st.integers(), st.integers(min_value=2**62, max_value=2**80),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20),
                    st.sampled_from(["/etc/passwd", "../../etc/passwd", "box", "mesh", ""]))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                      max_leaves=12)


def _paths(obj, prefix=()):
    """Every leaf and container position in a parsed TOML document."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


BASE_PATHS = [p for p in _paths(BASE) if p]


def _replaced(doc, path, value):
    doc = copy.deepcopy(doc)
    node = doc
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return doc


@FUZZ
@given(path=st.sampled_from(BASE_PATHS), value=values)
def test_a_scenario_with_any_one_value_replaced_parses_or_names_the_problem(path, value):
    try:
        s = parse_scenario(_replaced(BASE, path, value))
    except ScenarioError as exc:
        assert len(str(exc)) < 2000  # the value is echoed cut short
        return
    # accepted: then it is a scenario the simulator can take
    assert all(math.isfinite(v) for u in s.ugvs for v in u.pose)
    assert all(math.isfinite(o.yaw_deg) for o in s.obstacles) and 0 <= s.seed <= MAX_SEED


@FUZZ
@given(doc=st.dictionaries(st.sampled_from(["scenario", "arena", "ugv", "obstacle", "uav", "x"]), values, max_size=6))
def test_any_document_parses_or_names_the_problem(doc):
    try:
        parse_scenario(doc)
    except ScenarioError:
        pass


@FUZZ
@given(section=st.sampled_from(sorted(SECTIONS)), key_value=st.data())
def test_any_config_value_is_taken_or_refused_by_name(section, key_value):
    cls = SECTIONS[section]
    keys = [f.name for f in cls.__dataclass_fields__.values()] + ["unknown_key"]
    key = key_value.draw(st.sampled_from(keys))
    value = key_value.draw(values)
    try:
        obj = from_mapping(cls, {key: value}, prefix=f"{section}.")
    except ParamError as exc:
        assert exc.key.startswith(f"{section}.{key}")
        assert len(str(exc)) < 1000
        return
    got = getattr(obj, key)
    assert not (isinstance(got, float) and not math.isfinite(got))


@FUZZ
@given(text=st.text(max_size=40))
def test_any_override_text_is_taken_or_refused_by_name(text):
    try:
        load_config(overrides=[text])
    except ParamError:
        pass


@pytest.mark.parametrize("path, value, words", [
    (("obstacle", 0, "yaw_deg"), math.inf, ["obstacle[0].yaw_deg", "inf", "finite"]),
    (("ugv", 0, "pose"), [0.6, 0.5, math.nan], ["ugv[0].pose[2]", "nan", "finite"]),
    (("scenario", "seed"), 10**30, ["scenario.seed", str(10**30), str(MAX_SEED)]),
    (("obstacle", 0, "kind"), "mesh", ["obstacle[0].mesh", "required"]),
])
def test_the_reported_scenario_gaps_name_key_value_and_range(path, value, words):
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(_replaced(BASE, path, value))
    for w in words:
        assert w in str(exc.value)


def test_a_mesh_path_cannot_leave_the_scenario_directory(tmp_path):
    (tmp_path / "inside.ply").write_text("ply\n")
    for mesh in ("/etc/passwd", "../../../../etc/passwd", "inside.txt"):
        doc = _replaced(BASE, ("obstacle", 0), {"kind": "mesh", "center": [1.5, 2.0], "size": [0.1, 0.1, 0.1],
                                                 "mesh": mesh})
        with pytest.raises(ScenarioError, match="obstacle\\[0\\].mesh"):
            parse_scenario(doc, str(tmp_path / "s.toml"))


def test_many_obstacles_are_refused_at_once_and_the_allowed_many_parse_in_linear_time():
    grid = [[0.2 + 0.1 * (i % 90), 0.2 + 0.1 * (i // 90)] for i in range(MAX_OBSTACLES)]
    doc = copy.deepcopy(BASE)
    doc["arena"]["size"] = [10.0, 10.0]
    doc["ugv"] = [{"name": "robot_1", "marker_id": 3, "pose": [9.5, 9.5, 0.0]}]
    doc["obstacle"] = [{"kind": "box", "center": c, "size": [0.05, 0.05, 0.05]} for c in grid]
    assert len(parse_scenario(doc).obstacles) == MAX_OBSTACLES  # bucketed overlap check: no O(n^2)
    doc["obstacle"] = doc["obstacle"] * 500  # a million: refused by count before anything else
    with pytest.raises(ScenarioError, match=f"at most {MAX_OBSTACLES}"):
        parse_scenario(doc)


def test_a_config_file_that_does_not_exist_is_an_error():
    with pytest.raises(ParamError, match="no such file"):
        load_config("/nonexistent/config.toml")


def test_a_scenario_file_that_does_not_exist_or_is_not_text_is_an_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe[scenario]")
    with pytest.raises(ScenarioError):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="no such file"):
        load_scenario(tmp_path / "none.toml")


def test_a_huge_value_is_echoed_cut_short():
    with pytest.raises(ParamError) as exc:
        load_config(overrides=["obstacles.mode=" + "x" * 10_000_000])
    assert len(str(exc.value)) < MAX_ECHO + 200
