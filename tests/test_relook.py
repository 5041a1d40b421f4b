"""Re-looks (issue 27 point 2): a survey that ends with a UGV short of marker readings flies a short
pattern over where that marker should be, then decides again; the simulator's knob that loses
colour frames on purpose makes such a survey."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from app.backends.compose import SimProvider
from app.config import CameraConfig, Config, load_config
from app.mission.mission import Mission
from app.mission.relook import Relooks, ShortUgv
from app.mission.runner import run_to_end
from app.session import open_session
from app.sim.engine import Simulation
from app.sim.scenario import load_scenario
from app.site import Site, SiteUgv, load_site
from pipeline.frames import R_BODY_DOWNCAM, transform
from pipeline.params import ParamError
from pipeline import relook as relook_mod
from pipeline.relook import Coverage, RelookParams, RelookTarget, ground_footprint, plan_relook, square_at
from pipeline.survey import CameraFov, SurveyParams

CAM = CameraConfig()
CAMERAS = [CameraFov(CAM.color_hfov_deg, CAM.color_width, CAM.color_height),
           CameraFov(CAM.depth_hfov_deg, CAM.depth_width, CAM.depth_height)]
SITE = Site("relook_site", (4.0, 3.0), (SiteUgv("robot_1", 3), SiteUgv("robot_2", 7, (2.5, 1.5, 3.5, 2.5))),
            uav_start=(0.2, 0.2))


def _K(camera: CameraFov) -> np.ndarray:
    f = camera.width_px / 2 / math.tan(math.radians(camera.hfov_deg) / 2)
    return np.array([[f, 0, camera.width_px / 2], [0, f, camera.height_px / 2], [0, 0, 1.0]])


def _looking_down(x: float, y: float, height: float = 1.25) -> np.ndarray:
    """T_map_camera of the downward camera of a UAV at (x, y, height) heading along map x."""
    return transform(R_BODY_DOWNCAM, (x, y, height))


# --- the pattern (pipeline/relook.py) ---------------------------------------------------------

def test_a_relook_square_flies_its_lanes_over_the_marker_and_returns_home():
    params = SurveyParams()
    box = square_at((2.0, 1.5), 1.2, (4.0, 3.0), params.margin_m)
    plan = plan_relook([RelookTarget("robot_1", box, "last seen")], params, lanes=2, cameras=CAMERAS,
                       start_xy=(0.2, 0.2), home_xy=(0.2, 0.2))
    assert plan.n_lanes == 2 and np.allclose(plan.waypoints[:, 2], params.height_m)
    on_lanes = plan.waypoints[plan.lane >= 0, :2]
    assert (on_lanes >= np.array(box[:2]) - 1e-9).all() and (on_lanes <= np.array(box[2:]) + 1e-9).all()
    assert np.allclose(plan.waypoints[-1, :2], (0.2, 0.2)) and plan.lane[-1] == -1
    # each lane passes the marker within the colour image's half width: it is read on both
    across = CAMERAS[0].footprint(params.height_m)[0]
    for k in range(plan.n_lanes):
        a, b = plan.waypoints[plan.lane == k, :2]
        (ex, ey), (px, py) = b - a, np.array([2.0, 1.5]) - a
        d = abs(ex * py - ey * px) / math.hypot(ex, ey)
        assert d < across / 2 - 0.1
    assert 10.0 < plan.duration_s < 60.0 and plan.length_m > 2 * params.height_m


def test_several_squares_are_flown_nearest_first_in_one_flight():
    params = SurveyParams()
    far, near = (RelookTarget("robot_2", square_at(xy, 1.2, (4.0, 3.0), 0.1), "last seen")
                 for xy in ((3.4, 2.4), (1.0, 1.0)))
    plan = plan_relook([far, near], params, lanes=2, cameras=CAMERAS, start_xy=(0.2, 0.2), home_xy=(0.2, 0.2))
    assert plan.n_lanes == 4 and list(plan.lane) == [0, 0, 1, 1, 2, 2, 3, 3, -1]
    first = plan.waypoints[plan.lane == 0, :2]
    assert (first <= np.array(near.box[2:]) + 1e-9).all()  # the near square first
    assert (plan.waypoints[plan.lane == 3, :2] >= np.array(far.box[:2]) - 1e-9).all()


def test_a_square_near_the_wall_is_moved_inside_the_area_not_shrunk():
    x0, y0, x1, y1 = square_at((0.1, 2.95), 1.2, (4.0, 3.0), 0.1)
    assert math.isclose(x1 - x0, 1.2) and math.isclose(y1 - y0, 1.2)
    assert x0 >= 0.1 - 1e-9 and y1 <= 2.9 + 1e-9


def test_the_coverage_marks_what_a_downward_frame_saw_and_boxes_the_rest():
    color = CAMERAS[0]
    cov = Coverage((4.0, 3.0), 0.5, inset_m=0.07)
    fp = ground_footprint(_looking_down(1.0, 1.5), _K(color), color.width_px, color.height_px)
    assert fp is not None
    across, along = color.footprint(1.25)
    # the image's width spans across the UAV's heading (map y here), its height along it
    assert math.isclose(np.ptp(fp[:, 1]), across, rel_tol=1e-6) and math.isclose(np.ptp(fp[:, 0]), along, rel_tol=1e-6)
    cov.add(fp)
    assert cov.seen[3, 2] and not cov.seen[3, 7]  # under the camera, and 2.5 m away
    x0, y0, x1, y1 = cov.unseen_box()
    assert (x0, y0, x1, y1) == (0.0, 0.0, 4.0, 3.0)  # the corners were not seen yet
    for x in (0.5, 1.5, 2.5, 3.5):
        for y in (0.5, 1.5, 2.5):
            cov.add(ground_footprint(_looking_down(x, y), _K(color), color.width_px, color.height_px))
    assert cov.unseen_box() is None
    assert ground_footprint(_looking_down(1.0, 1.0, -0.1), _K(color), color.width_px, color.height_px) is None


# --- the decision (app/mission/relook.py) -----------------------------------------------------

def _relooks(**params) -> Relooks:
    return Relooks(RelookParams(**params), SITE, SurveyParams(), CAMERAS)


def test_where_to_look_last_sighting_expected_area_or_the_cells_no_frame_covered():
    r = _relooks()
    short = [ShortUgv("robot_1", 3, 6, "marker 3: 6 readings, needs at least 10", (1.0, 1.2)),
             ShortUgv("robot_2", 7, 0, "marker 7 never seen", None)]
    flight = r.next_flight(short, now_s=100.0, battery_pct=80.0, drain_pct_s=None, here_xy=(0.2, 0.2))
    assert flight is not None and flight.number == 1 and flight.ugvs == ("robot_1", "robot_2")
    by_ugv = {t.ugv: t for t in flight.targets}
    assert by_ugv["robot_1"].box == pytest.approx((0.4, 0.6, 1.6, 1.8)) and "last seen at (1.00, 1.20)" in by_ugv["robot_1"].why
    assert by_ugv["robot_2"].box == (2.5, 1.5, 3.5, 2.5) and "expected area" in by_ugv["robot_2"].why
    assert flight.readings_before == {"robot_1": 6, "robot_2": 0} and flight.markers == (3, 7) and r.active is flight
    r.ended(140.0, 75.0, {"robot_1": 14, "robot_2": 0}, {"robot_1"})
    assert r.active is None and flight.localized == ("robot_1",)
    assert flight.summary().endswith("in 40 s: robot_1 6 -> 14 readings, robot_2 0 -> 0 readings")
    row = r.report()["relooks"][0]
    assert row["duration_s"] == 40.0 and row["readings_after"] == {"robot_1": 14, "robot_2": 0}

    # never seen, no expected area: the rectangle of the cells no processed frame covered
    site = dataclasses.replace(SITE, ugvs=(SiteUgv("robot_1", 3), SiteUgv("robot_2", 7)))
    r = Relooks(RelookParams(), site, SurveyParams(), CAMERAS)
    color = CAMERAS[0]
    for x in (0.5, 1.5, 2.5):
        for y in (0.5, 1.5, 2.5):
            r.saw(_looking_down(x, y), _K(color), color.width_px, color.height_px)
    flight = r.next_flight(short[1:], now_s=100.0, battery_pct=80.0, drain_pct_s=None, here_xy=(0.2, 0.2))
    assert flight is not None and "cells no processed colour frame covered" in flight.targets[0].why
    x0, _, x1, _ = flight.targets[0].box
    assert x0 >= 3.0 and x1 <= 3.9 + 1e-9  # the strip at x > 3.3 m that no frame saw, inside the margin
    r.saw(_looking_down(3.5, 1.5), _K(color), color.width_px, color.height_px)
    r.flights.clear()
    for y in (0.5, 2.5):
        r.saw(_looking_down(3.5, y), _K(color), color.width_px, color.height_px)
    assert r.next_flight(short[1:], now_s=100.0, battery_pct=80.0, drain_pct_s=None, here_xy=(0.2, 0.2)) is None
    assert "nothing to look at again" in r.refused and "robot_2 (marker 7) never seen" in r.refused


def test_no_relook_beyond_the_battery_or_the_maximum():
    short = [ShortUgv("robot_1", 3, 6, "marker 3: 6 readings, needs at least 10", (1.0, 1.2))]
    r = _relooks(min_battery_pct=40.0)
    # 0.58 %/s (58 % in 100 s of flight): a re-look of ~35 s needs ~20 %
    assert r.next_flight(short, now_s=100.0, battery_pct=42.0, drain_pct_s=0.58, here_xy=(0.2, 0.2)) is None
    assert "relook.min_battery_pct = 40 %" in r.refused and "battery 42 %" in r.refused
    assert r.next_flight(short, now_s=100.0, battery_pct=75.0, drain_pct_s=0.58, here_xy=(0.2, 0.2)) is not None
    r.flights.clear()
    assert r.next_flight(short, now_s=100.0, battery_pct=float("nan"), drain_pct_s=0.58, here_xy=(0.2, 0.2)) is None
    assert "no battery charge" in r.refused
    assert r.next_flight(short, now_s=150.0, battery_pct=60.0, drain_pct_s=0.82, here_xy=(0.2, 0.2)) is None
    assert "battery 60 % would end at about" in r.refused
    assert r.next_flight(short, now_s=100.0, battery_pct=80.0, drain_pct_s=None, here_xy=(0.2, 0.2),
                         battery_low=True) is None
    assert "reports its battery low (80 %)" in r.refused
    r = _relooks(max_flights=1)
    assert r.next_flight(short, now_s=10.0, battery_pct=90.0, drain_pct_s=None, here_xy=(0.2, 0.2)) is not None
    r.ended(40.0, 88.0, {"robot_1": 8}, set())
    assert r.next_flight(short, now_s=40.0, battery_pct=88.0, drain_pct_s=None, here_xy=(0.2, 0.2)) is None
    assert r.refused == "no re-look left (relook.max_flights = 1)"
    assert r.said().startswith("after 1 re-look: re-look 1 for robot_1")
    r = _relooks(max_flights=0)
    assert r.next_flight(short, now_s=10.0, battery_pct=90.0, drain_pct_s=None, here_xy=(0.2, 0.2)) is None
    assert "re-looks are off" in r.refused


@pytest.mark.parametrize("override, key, fragment", [
    ("relook.max_flights=11", "relook.max_flights", "[0, 10]"),
    ("relook.max_flights=1.5", "relook.max_flights", "integer"),
    ("relook.min_battery_pct=120", "relook.min_battery_pct", "[0.0, 100.0] %"),
    ("relook.box_m=0", "relook.box_m", "[0.2, 20.0] m"),
    ("sim.camera.drop_color_frames=1.5", "sim.camera.drop_color_frames", "[0.0, 1.0]"),
])
def test_bad_relook_values_name_key_value_and_range(override, key, fragment):
    with pytest.raises(ParamError) as err:
        load_config(overrides=[override])
    assert err.value.key == key and fragment in str(err.value)


def test_a_site_file_may_give_where_a_ugv_should_stand(tmp_path):
    path = tmp_path / "lab.toml"
    path.write_text('[site]\narea = [6.0, 4.0]\n[[ugv]]\nname = "robot_1"\nmarker_id = 3\n'
                    'expected_area = [1.0, 1.0, 2.0, 2.5]\n[[ugv]]\nname = "robot_2"\nmarker_id = 7\n')
    site = load_site(path)
    assert site.ugvs[0].expected_area == (1.0, 1.0, 2.0, 2.5) and site.ugvs[1].expected_area is None
    path.write_text('[site]\narea = [6.0, 4.0]\n[[ugv]]\nname = "robot_1"\nmarker_id = 3\n'
                    'expected_area = [1.0, 1.0, 7.0, 2.5]\n')
    with pytest.raises(ParamError) as err:
        load_site(path)
    assert err.value.key == "ugv.robot_1.expected_area" and "inside the area" in str(err.value)


# --- the simulator's knob ------------------------------------------------------------------------

def test_the_simulator_loses_the_share_of_colour_frames_asked_for_before_the_time_asked():
    s = load_scenario("localization_single")
    config = load_config(None, ["sim.camera.drop_color_frames=0.5", "sim.camera.drop_color_until_s=1.0",
                                "sim.camera.color_rate_hz=10", "sim.camera.depth_rate_hz=0.1"])
    sim = Simulation(config, s)
    pose = transform(np.eye(3), (0.8, 1.5, 1.25))  # the UAV over the marker
    got = sum(len(sim.step(pose).color) for _ in range(300))  # 3 s; colour frames arrive ~0.4 s late
    assert 3 <= sim.color_frames_lost <= 8  # of the 10 due in the first second, none after
    assert got + sim.color_frames_lost >= 26
    again = Simulation(config, s)
    for _ in range(300):
        again.step(pose)
    assert again.color_frames_lost == sim.color_frames_lost  # seeded: the same frames lost


# --- whole surveys ----------------------------------------------------------------------------

def _survey(*extra: str) -> tuple[Mission, dict, list]:
    """A survey-only mission on localization_single with `extra` overrides: the mission, its
    report and the statuses seen while a re-look flew."""
    s = load_scenario("localization_single")
    config: Config = load_config(None, s.site().config_overrides() + ["mission.explore=false", *extra])
    session = open_session(SimProvider(s), config)
    flying: list = []

    def watch(m: Mission) -> None:
        st = m.status()
        if st.relook is not None and st.relook.active:
            flying.append(st)

    try:
        session.mission.launch_survey()
        run_to_end(session.mission, max_sim_s=600.0, observers=[session.observe, watch])
        return session.mission, session.report(), flying
    finally:
        session.close()


@pytest.mark.slow
def test_a_survey_short_of_readings_relooks_and_localizes_every_ugv():
    # 0.8 of the colour frames lost: the survey reads the marker 7 times (10 needed)
    mission, report, flying = _survey("sim.camera.drop_color_frames=0.8")
    st = mission.status()
    assert st.phase == "map_initialised" and all(u.localization == "localized" for u in st.ugvs)
    relooks = report["survey"]["relooks"]
    assert len(relooks) == 1 and relooks[0]["ugvs"] == ["robot_1"] and relooks[0]["localized"] == ["robot_1"]
    before, after = relooks[0]["readings_before"]["robot_1"], relooks[0]["readings_after"]["robot_1"]
    assert before < 10 <= after
    assert 0 < relooks[0]["duration_s"] < 120 and "last seen at" in relooks[0]["targets"][0]["why"]
    assert report["success"]["ugvs_localized"] and report["localization"]["ugvs"][0]["position_error_m"] < 0.02
    assert any(e["message"].startswith("re-look 1 for robot_1") for e in report["events"])
    # while it flew, the status said so, with its own progress rising and the survey's bar full
    assert flying and flying[0].relook.ugvs == ("robot_1",) and flying[0].relook.markers == (3,)
    assert flying[0].survey_lane is None
    progress = [f.relook.progress for f in flying]
    assert progress == sorted(progress) and progress[-1] > 0.9 and flying[-1].survey_progress == 1.0
    assert st.relook is not None and not st.relook.active and st.relook.flights == 1


@pytest.mark.slow
def test_a_survey_still_short_after_the_last_relook_fails_saying_so():
    mission, report, _ = _survey("sim.camera.drop_color_frames=0.9", "relook.max_flights=1")
    st = mission.status()
    assert st.phase == "failed"
    assert st.last_error.startswith("survey done but not every UGV was localized: robot_1 (marker 3)")
    assert "after 1 re-look: re-look 1 for robot_1" in st.last_error
    assert "no re-look left (relook.max_flights = 1)" in st.last_error
    assert report["survey"]["relooks"][0]["localized"] == [] and not report["success"]["ugvs_localized"]
    assert report["survey"]["relook_refused"] == "no re-look left (relook.max_flights = 1)"


@pytest.mark.slow
def test_a_marker_never_seen_is_looked_for_where_no_frame_looked():
    # every colour frame of the survey lost (it ends at 52 s): the re-look covers the whole area again
    mission, report, _ = _survey("sim.camera.drop_color_frames=1.0", "sim.camera.drop_color_until_s=52")
    assert mission.status().phase == "map_initialised"
    (flight,) = report["survey"]["relooks"]
    assert flight["readings_before"] == {"robot_1": 0} and flight["localized"] == ["robot_1"]
    assert "cells no processed colour frame covered" in flight["targets"][0]["why"]
    x0, y0, x1, y1 = flight["targets"][0]["box_m"]
    assert (x1 - x0) * (y1 - y0) > 0.8 * 1.6 * 3.0  # nearly the whole 1.6 x 3.0 m area, inside its margin


def test_the_coverage_tests_only_the_cells_near_a_footprint_and_marks_what_every_cell_test_marks():
    """Coverage.add tests the cells in the footprint's bounding box only: the same cells as the
    test of every cell of the area, for footprints anywhere, of either orientation, partly outside,
    or shrunk by the inset to a point (which every cell passes)."""
    rng = np.random.default_rng(3)
    for k in range(200):
        cov = Coverage((5.0, 3.5), 0.25, inset_m=0.07)
        c = rng.uniform(-1.0, 6.0, 2)
        angles = np.sort(rng.uniform(0, 2 * np.pi, 4))[:: 1 if k % 2 else -1]
        fp = c + rng.uniform(0.3, 2.0) * np.column_stack([np.cos(angles), np.sin(angles)])
        cov.add(fp)
        # every cell against the shrunk quad, as add() tested before
        mid = fp.mean(axis=0)
        quad = mid + (fp - mid) * relook_mod._shrink(fp, 0.07)
        inside = np.ones(len(cov._centres), bool)
        for a, b in zip(quad, np.roll(quad, -1, axis=0)):
            e = b - a
            inside &= (e[0] * (cov._centres[:, 1] - a[1]) - e[1] * (cov._centres[:, 0] - a[0])) \
                * relook_mod._orientation(quad) >= 0
        assert np.array_equal(cov.seen.ravel(), inside), k
