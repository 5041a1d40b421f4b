"""sim.world.realism: presets of the simulated errors, drawn per seed, never handed to the mission."""

import dataclasses

import numpy as np
import pytest

from app.sweep.task import run_scenario
from app.config import REALISM, Config, load_config, render_toml
from app.sim.engine import Simulation
from app.sim.realism import CameraErrors, EstimateBias
from app.sim.scenario import load_scenario
from app.sim.ugv import Ugv
from app.sim.world import World
from app.site import MARKER_SIZE_M
from pipeline.frames import pose2d
from pipeline.params import ParamError

SMALL = {"camera": {"color_width": 320, "color_height": 180, "depth_width": 212, "depth_height": 120}}


def test_ideal_is_the_default_and_lab_fills_its_keys():
    assert load_config(None, ["sim.world.realism=ideal"]).sim == Config().sim
    lab = load_config(None, ["sim.world.realism=lab"])
    assert lab.sim.camera.mount_error_sigma_deg == REALISM["lab"]["sim.camera"]["mount_error_sigma_deg"] > 0
    assert lab.sim.px4.est_att_bias_sigma_deg == REALISM["lab"]["sim.px4"]["est_att_bias_sigma_deg"]
    assert lab.sim.ugv == Config().sim.ugv  # the lab's floor is the default's
    field = Config().with_changes({"sim.world": {"realism": "field"}})
    assert field.sim.ugv.odom_slip_sd > 0 and field.sim.camera.focal_error_pct > lab.sim.camera.focal_error_pct


def test_a_key_set_beside_the_preset_wins(tmp_path):
    path = tmp_path / "c.toml"
    # a file's key at its default says nothing (config.toml lists every key): the preset fills it
    path.write_text("[sim.world]\nrealism = \"lab\"\n[sim.camera]\nfocal_error_pct = 0.2\nmount_error_sigma_deg = 0.0\n")
    c = load_config(path, ["sim.px4.est_pos_bias_sigma_m=0.05", "sim.camera.marker_size_error_pct=0"])
    assert c.sim.camera.focal_error_pct == 0.2 and c.sim.px4.est_pos_bias_sigma_m == 0.05
    assert c.sim.camera.mount_error_sigma_deg == 0.5  # the file's default-valued line
    assert c.sim.camera.marker_size_error_pct == 0.0  # on --set any value is explicit
    # realism on the command line picks its preset under the file's own keys
    c = load_config(path, ["sim.world.realism=field"])
    assert c.sim.camera.focal_error_pct == 0.2 and c.sim.camera.mount_error_sigma_deg == 1.0


def test_the_generated_config_toml_with_a_preset_is_the_preset(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(render_toml().replace('realism = "ideal"', 'realism = "lab"'))
    assert load_config(path).sim == Config().with_changes({"sim.world": {"realism": "lab"}}).sim


def test_choosing_ideal_again_undoes_a_preset():
    lab = Config().with_changes({"sim.world": {"realism": "lab"}})
    assert lab.sim != Config().sim
    back = lab.with_changes({"sim.world": {"realism": "ideal"}})
    assert back.sim == Config().sim


@pytest.mark.parametrize("value", ["real", 3, ""])
def test_a_bad_preset_names_its_key_and_the_choices(value):
    with pytest.raises(ParamError) as e:
        load_config(None, [f"sim.world.realism={value!r}" if isinstance(value, str) else f"sim.world.realism={value}"])
    assert e.value.key == "sim.world.realism" and "'ideal', 'lab', 'field'" in str(e.value)
    with pytest.raises(ParamError, match="sim.world.realism"):
        Config().with_changes({"sim.world": {"realism": value}})


def test_realism_is_not_an_old_name_under_sim():
    with pytest.raises(ParamError, match=r"\[sim\] holds only the tables"):
        load_config(None, ["sim.realism=lab"])


def _frames(config: Config, seed: int, ticks: int = 40) -> tuple[Simulation, list, list]:
    sim = Simulation(config, load_scenario("localization_single"), seed=seed)
    color, depth = [], []
    for _ in range(ticks):
        out = sim.step(pose2d(1.0, 1.5, 0.3, z=1.25))
        color += out.color
        depth += out.depth
    return sim, color, depth


def test_lab_changes_the_rendered_world_deterministically_per_seed():
    ideal = Config().with_changes(SMALL)
    lab = ideal.with_changes({"sim.world": {"realism": "lab"}})
    _, ci, di = _frames(ideal, 3)
    sim_a, ca, da = _frames(lab, 3)
    sim_b, cb, db = _frames(lab, 3)
    sim_c, _, _ = _frames(lab, 4)
    assert ci and di and len(ca) == len(ci)
    for x, y in zip(ca, cb):  # same seed: the same errors and the same pixels
        np.testing.assert_array_equal(x.image, y.image)
    for x, y in zip(da, db):
        np.testing.assert_array_equal(x.depth, y.depth)
    assert any(not np.array_equal(x.image, y.image) for x, y in zip(ca, ci))  # lab renders another world
    assert any(not np.array_equal(x.depth, y.depth) for x, y in zip(da, di))
    assert sim_a.errors == sim_b.errors and sim_a.errors != sim_c.errors  # another seed: other errors
    # the mission is told the nominal calibration, whatever the world's
    for x, y in zip(ca + da, ci + di):
        np.testing.assert_array_equal(x.K, y.K)
        np.testing.assert_array_equal(x.T_uav_camera, y.T_uav_camera)
    cam = sim_a.color_camera
    assert not np.array_equal(cam.K_true, cam.K) and not np.array_equal(cam.T_uav_camera_true, cam.T_uav_camera)
    assert sim_a.world.marker_size_m["robot_1"] != MARKER_SIZE_M


def test_each_source_alone_touches_only_its_own_error():
    base = Config().sim.camera
    only_focal = CameraErrors.drawn(dataclasses.replace(base, focal_error_pct=1.0), 5, ["a"])
    assert only_focal.mount_deg == (0.0, 0.0, 0.0) and only_focal.marker_size_m == {"a": MARKER_SIZE_M}
    assert only_focal.color.focal_rel != 0.0 and only_focal.color.principal_px == (0.0, 0.0)
    both = CameraErrors.drawn(dataclasses.replace(base, focal_error_pct=1.0, mount_error_sigma_deg=0.5), 5, ["a"])
    assert both.color == only_focal.color  # a source's draw does not depend on the others being on
    assert both.mount_deg != (0.0, 0.0, 0.0)
    fixed = CameraErrors.drawn(dataclasses.replace(base, mount_error_deg=(0.0, 2.0, 0.0)), 5, ["a"])
    assert fixed.mount_deg == (0.0, 2.0, 0.0)  # the fixed error alone, as before the spread existed


def test_the_uav_estimate_bias_is_drawn_per_seed_and_zero_by_default():
    cfg = Config().sim.px4
    zero = EstimateBias.drawn(cfg, 1)
    assert not zero.position_m.any() and np.array_equal(zero.R_body, np.eye(3))
    lab = load_config(None, ["sim.world.realism=lab"]).sim.px4
    a, b, c = EstimateBias.drawn(lab, 1), EstimateBias.drawn(lab, 1), EstimateBias.drawn(lab, 2)
    np.testing.assert_array_equal(a.R_body, b.R_body)
    assert not np.array_equal(a.R_body, c.R_body)
    tilt = np.degrees(np.arccos(np.clip(a.R_body[2, 2], -1, 1)))
    assert 0.0 < tilt < 3.0  # a few sigma of 0.3 deg


def test_wheel_slip_makes_odometry_over_report_distance():
    scenario = load_scenario("localization_single")
    name = scenario.ugvs[0].name
    travelled = {}
    for slip in (0.0, 0.2):
        cfg = Config().with_changes({"sim.ugv": {"odom_slip_sd": slip, "odom_scale_sd": 0.0, "odom_noise": 0.0,
                                                 "odom_yaw_drift_deg_s": 0.0}}).sim.ugv
        ugv = Ugv(World(scenario), name, cfg, np.random.default_rng(0))
        ugv.cmd_vel(0.2, 0.0)
        for _ in range(100):
            ugv.step(0.0, 0.02)
        travelled[slip] = (ugv.path_length_m, float(np.hypot(*ugv.odometry(0.0).T_odom_base[:2, 3])))
    true0, odom0 = travelled[0.0]
    true1, odom1 = travelled[0.2]
    assert odom0 == pytest.approx(true0, rel=1e-9)
    assert odom1 > true1 * 1.01  # the slipping wheels report more than the robot made


@pytest.mark.slow
def test_a_lab_survey_still_localizes_within_the_budget():
    """A whole survey under "lab": the mission, told only the nominal calibration, still localizes,
    and its error is the lab world's, not the ideal one's (bench/error_budget.py has the table)."""
    ideal = Config().with_changes({"mission": {"explore": False}})
    lab = ideal.with_changes({"sim.world": {"realism": "lab"}})
    scenario = load_scenario("localization_single")
    a = run_scenario(ideal, scenario, seed=2, max_sim_s=600)["localization"]
    b = run_scenario(lab, scenario, seed=2, max_sim_s=600)["localization"]
    assert a["max_position_error_m"] is not None and b["max_position_error_m"] is not None
    assert b["max_position_error_m"] < 0.03  # a few sigma of the lab sources together
    assert b["ugvs"][0]["estimated_pose"] != a["ugvs"][0]["estimated_pose"]


@pytest.mark.slow
def test_the_survey_calibrates_a_tilted_mount_from_its_floor_and_localizes_better():
    """A camera mount 0.8 deg off in roll and 0.6 in pitch, the mission told the nominal one:
    `localization.self_calibrate` (on by default) finds the tilt from the depth frames' floor
    (the opposite rotation) and the UGV lands nearer."""
    tilted = Config().with_changes({"mission": {"explore": False}, "sim.camera": {"mount_error_deg": (0.8, -0.6, 0.0)}})
    scenario = load_scenario("localization_single")
    plain = run_scenario(tilted.with_changes({"localization": {"self_calibrate": False}}), scenario, seed=3,
                         max_sim_s=600)
    calibrated = run_scenario(tilted, scenario, seed=3, max_sim_s=600)  # self-calibrated by default
    cal = calibrated["survey"]["mount_calibration"]
    assert cal["roll_deg"] == pytest.approx(-0.8, abs=0.1) and cal["pitch_deg"] == pytest.approx(0.6, abs=0.1)
    assert cal["frames"] >= 30 and 0 < cal["roll_sigma_deg"] < 0.1
    assert "mount_calibration" not in plain["survey"]
    e_plain = plain["localization"]["max_position_error_m"]
    e_cal = calibrated["localization"]["max_position_error_m"]
    assert e_cal < 0.5 * e_plain and e_plain > 0.01


class _Vehicle:
    """A UAV that moves along x at 1 m/s and says when it was stepped."""

    def __init__(self):
        self.now_s = 0.0

    def step(self, now_s: float) -> None:
        self.now_s = now_s

    def true_pose(self) -> np.ndarray:
        return pose2d(0.5 + self.now_s, 1.5, 0.0, z=1.25)


def test_a_flown_tick_renders_its_frames_with_the_uav_where_it_is_at_their_stamp():
    sim = Simulation(Config().with_changes(SMALL), load_scenario("localization_single"), seed=1)
    vehicle, jobs = _Vehicle(), []
    submit = sim.frames.submit
    sim.frames.submit = lambda job: (jobs.append(job), submit(job))[1]
    for _ in range(20):
        out = sim.step_flown(vehicle)
        assert vehicle.now_s == out.t_s
    assert jobs
    for job in jobs:
        np.testing.assert_allclose(job.T_map_uav[0, 3], 0.5 + job.stamp_s, atol=1e-12)


@pytest.mark.slow
def test_with_an_exact_estimate_the_surveys_floor_shows_no_tilt():
    """The floor fit's tilt on an ideal world with the UAV's estimate exact (no noise, no lag) is
    the fit's own error alone: a frame rendered a tick away from its stamp showed 0.14 deg of pitch."""
    exact = Config().with_changes({"mission": {"explore": False}, "localization": {"self_calibrate": True},
                                   "sim.px4": {"est_att_noise_deg": 0.0, "est_lag_s": 0.0}})
    cal = run_scenario(exact, load_scenario("localization_single"), seed=1, max_sim_s=600)["survey"]["mount_calibration"]
    assert cal["frames"] >= 30
    assert abs(cal["roll_deg"]) < 0.02 and abs(cal["pitch_deg"]) < 0.02
