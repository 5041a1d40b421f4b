"""config.toml and --set overrides: every bad value names its key, value and allowed range."""

import dataclasses
import logging
import tomllib

import pytest

import app.config as config_module
from app.config import (DEFAULT_CONFIG, RENAMED, SECTIONS, Config, _toml_value, load_config, parse_override,
                        render_toml)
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


def _old_style(values: dict[str, object]) -> str:
    """TOML text with `values` under their old names (`px4.sys_id` as [px4] sys_id)."""
    tables: dict[str, list[str]] = {}
    for old, value in values.items():
        section, _, key = old.rpartition(".")
        tables.setdefault(section, []).append(f"{key} = {_toml_value(value)}")
    return "\n".join(f"[{s}]\n" + "\n".join(lines) for s, lines in tables.items()) + "\n"


def test_every_old_name_in_a_config_file_still_works_and_warns_naming_the_new_one(tmp_path, caplog, monkeypatch):
    monkeypatch.setattr(config_module, "_warned", set())
    changed = {}  # every moved key, at the low end of its range where it has one (mostly not the default)
    for old, new in RENAMED.items():
        section, _, key = new.rpartition(".")
        field = {f.name: f for f in dataclasses.fields(SECTIONS[section])}[key]
        lo = field.metadata.get("lo")
        changed[old] = field.default if lo is None or isinstance(field.default, tuple) else type(field.default)(lo)
    path = tmp_path / "old.toml"
    path.write_text(_old_style(changed))
    with caplog.at_level(logging.WARNING, logger="app.config"):
        c = load_config(path)
    for old, new in RENAMED.items():
        section, _, key = new.rpartition(".")
        assert getattr(c.section(section), key) == changed[old], old
        assert f"config: {old} is now {new} (the old name still works; rename it)" in caplog.messages


def test_old_and_new_names_on_the_command_line_the_command_line_winning(tmp_path, caplog, monkeypatch):
    monkeypatch.setattr(config_module, "_warned", set())
    path = tmp_path / "c.toml"
    path.write_text("[sim.px4]\nbat_initial_pct = 40.0\n[px4]\ncom_of_loss_t_s = 2.0\n")
    with caplog.at_level(logging.WARNING, logger="app.config"):
        c = load_config(path, ["px4.bat_initial_pct=50", "sim.camera.color_blur_px=1.5", "sim.speed=5",
                               "mission.transport=udp", "camera.color_width=640"])
    assert c.sim.px4.bat_initial_pct == 50.0 and c.sim.px4.com_of_loss_t_s == 2.0
    assert c.sim.camera.color_blur_px == 1.5 and c.sim.world.speed == 5.0 and c.sim.px4.transport == "udp"
    assert c.camera.color_width == 640  # a deployment's key stayed where it was: no warning
    assert [m for m in caplog.messages if "is now" in m] == [
        "config: px4.com_of_loss_t_s is now sim.px4.com_of_loss_t_s (the old name still works; rename it)",
        "config: px4.bat_initial_pct is now sim.px4.bat_initial_pct (the old name still works; rename it)",
        "config: sim.speed is now sim.world.speed (the old name still works; rename it)",
        "config: mission.transport is now sim.px4.transport (the old name still works; rename it)"]
    # and a checked change (PATCH /api/params, a saved parameter set) takes the old names as well
    assert c.with_changes({"px4": {"bat_initial_pct": 60.0}}).sim.px4.bat_initial_pct == 60.0


@pytest.mark.parametrize("override, key, fragment", [
    ("sim.nonsense=1", "sim.nonsense", "[sim] holds only the tables sim.world, sim.camera, sim.px4, sim.ugv"),
    ("sim.camera.nonsense=1", "sim.camera.nonsense", "unknown key"),
    ("sim.px4.bat_crit_thr=0.3", "sim.px4.bat_crit_thr", "must be below sim.px4.bat_low_thr"),
    ("px4.com_of_loss_t_s=-1", "sim.px4.com_of_loss_t_s", "[0.1, 60.0] s"),  # refused under its new name
    ("sim.world.speed=0", "sim.world.speed", "[0.1, 100.0]"),
])
def test_bad_simulator_values_name_their_new_key(override, key, fragment):
    with pytest.raises(ParamError) as err:
        load_config(overrides=[override])
    assert err.value.key == key
    assert fragment in str(err.value)


def test_the_simulator_keys_are_apart_from_a_deployments():
    """What app/sim models is under [sim.*]; the sections a real deployment sets hold none of it."""
    shown = Config().shown()
    assert [s for s in shown if s.startswith("sim")] == ["sim.world", "sim.camera", "sim.px4", "sim.ugv"]
    assert set(RENAMED.values()) <= {f"{s}.{k}" for s in shown for k in shown[s]}
    for old in RENAMED:
        section, _, key = old.rpartition(".")
        assert section not in SECTIONS or key not in shown[section], old
    text = render_toml()
    assert text.index("# ---- the embedded simulator alone") < text.index("[sim.world]") < text.index("[sim.ugv]")
