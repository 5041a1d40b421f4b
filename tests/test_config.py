"""config.toml and --set overrides: every bad value names its key, value and allowed range."""

import dataclasses
import tomllib

import pytest

from app.config import DEFAULT_CONFIG, SECTIONS, Config, load_config, parse_override, render_toml
from pipeline.params import ParamError


def test_config_toml_is_complete_and_holds_the_defaults():
    data = tomllib.loads(DEFAULT_CONFIG.read_text())
    assert set(data) == {name.split(".")[0] for name in SECTIONS}
    for name, cls in SECTIONS.items():
        table = data
        for part in name.split("."):  # [sim.camera] is the table camera in the table sim
            table = table[part]
        assert set(table) == {f.name for f in dataclasses.fields(cls)}, name
    assert load_config() == Config()
    assert DEFAULT_CONFIG.read_text() == render_toml(), "regenerate config.toml: python -m app config > config.toml"


def test_thesis_defaults():
    c = load_config()
    assert c.localization.min_readings == 10 and c.localization.min_seconds == 5.0
    assert c.localization.dictionary == "DICT_5X5_1000" and c.localization.marker_offset_m == 0.10
    assert c.obstacles.voxel_m == 0.01 and c.obstacles.plane_threshold_m == 0.02
    assert c.obstacles.min_cluster_points == 50
    assert c.uav.height_m == 1.25 and c.uav.speed_mps == 0.10


def test_overrides_apply_with_toml_values():
    c = load_config(overrides=["obstacles.mode=thesis", "mission.uav_obstacles=false", "uav.height_m=2"])
    assert c.obstacles.mode == "thesis" and c.mission.uav_obstacles is False and c.uav.height_m == 2.0


@pytest.mark.parametrize("override, key, fragment", [
    ("obstacles.plane_threshold_m=-0.01", "obstacles.plane_threshold_m", "[0.002, 0.1] m"),
    ("obstacles.mode=magic", "obstacles.mode", "one of 'default', 'thesis'"),
    ("localization.min_readings=2.5", "localization.min_readings", "integer"),
    ("mission.explore=1", "mission.explore", "boolean"),
    ("server.port=70000", "server.port", "[1, 65535]"),
    ("costmap.nonsense=1", "costmap.nonsense", "unknown key"),
    ("nosection.key=1", "nosection", "unknown section"),
    ("uav.speed_mps=nan", "uav.speed_mps", "number"),
])
def test_bad_values_name_key_value_and_range(override, key, fragment):
    with pytest.raises(ParamError) as err:
        load_config(overrides=[override])
    assert err.value.key == key
    assert fragment in str(err.value)


def test_malformed_override_and_file(tmp_path):
    with pytest.raises(ParamError, match="section.key=value"):
        parse_override("plane_threshold=0.01")
    bad = tmp_path / "bad.toml"
    bad.write_text("[obstacles\nvoxel_m = 1")
    with pytest.raises(ParamError, match="not valid TOML"):
        load_config(bad)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text("[obstacles]\nvoxel_m = 5.0\n")
    with pytest.raises(ParamError, match=r"obstacles.voxel_m = 5.0"):
        load_config(wrong)


def test_live_change_is_all_or_nothing():
    c = load_config()
    with pytest.raises(ParamError) as err:
        c.with_changes({"obstacles": {"plane_threshold_m": 0.01, "dbscan_eps_m": 9.0}})
    assert err.value.key == "obstacles.dbscan_eps_m"
    assert c.obstacles.plane_threshold_m == 0.02  # the valid half was not applied
    c2 = c.with_changes({"obstacles": {"plane_threshold_m": 0.01}})
    assert c2.obstacles.plane_threshold_m == 0.01 and c.obstacles.plane_threshold_m == 0.02
