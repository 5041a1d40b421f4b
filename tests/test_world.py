"""World geometry and ground truth: what is where, what a UGV touches, what can be mapped."""

import math

import numpy as np
import pytest

from app.sim.scenario import load_scenario
from app.sim.world import FLOOR, MARKER, OBSTACLE, PIT, UGV, WALL, World


def _down_rays(xy, z=1.25):
    xy = np.asarray(xy, float).reshape(-1, 2)
    o = np.column_stack([xy, np.full(len(xy), z)])
    d = np.tile([0.0, 0.0, -1.0], (len(xy), 1))
    return np.hstack([o, d]).astype(np.float32)


@pytest.fixture(scope="module")
def trapped():
    return World(load_scenario("full_three_ugvs_trapped"))


def test_downward_rays_hit_the_right_surfaces(trapped):
    s = trapped.scenario
    box = s.obstacles[2]
    u = s.ugv("robot_1")
    pts = [(2.5, 2.0), box.center, u.pose[:2], (0.0, 1.0)]
    hits = trapped.cast(_down_rays(pts))
    kinds = hits.kinds(trapped)
    assert list(kinds[:2]) == [FLOOR, OBSTACLE] and kinds[2] in (UGV, MARKER) and kinds[3] == WALL
    assert hits.t_hit[0] == pytest.approx(1.25, abs=1e-4)
    assert 1.25 - hits.t_hit[1] == pytest.approx(box.size[2], abs=1e-4)
    # the marker lies 0.10 m ahead of the robot centre, on top of it
    T = trapped.T_map_marker("robot_1")
    h = trapped.cast(_down_rays([T[:2, 3]]))
    assert h.kinds(trapped)[0] == MARKER and trapped.surfaces[h.surface[0]].index == u.marker_id
    assert 1.25 - h.t_hit[0] == pytest.approx(T[2, 3], abs=1e-3)
    assert np.hypot(*(T[:2, 3] - np.array(u.pose[:2]))) == pytest.approx(0.10)


def test_holes_are_pits_below_the_floor():
    w = World(load_scenario("holes"))
    hole = w.scenario.obstacles[0]
    h = w.cast(_down_rays([hole.center, (0.3, 0.3)]))
    assert h.kinds(w)[0] == PIT and 1.25 - h.t_hit[0] == pytest.approx(-hole.size[2], abs=1e-3)
    assert w.floor_height(np.array([hole.center]))[0] == pytest.approx(-hole.size[2])
    assert w.hole_mask(np.array([hole.center, (0.3, 0.3)])).tolist() == [0, -1]


def test_moving_a_ugv_moves_its_geometry(trapped):
    w = World(load_scenario("full_two_ugvs"))
    w.set_ugv_pose("robot_1", 1.0, 2.5, 0.0)
    kinds = w.cast(_down_rays([(1.0, 2.5), (0.5, 0.5)])).kinds(w)
    assert kinds[0] in (UGV, MARKER) and kinds[1] == FLOOR


def test_contacts_collisions_and_hole_falls():
    w = World(load_scenario("full_two_ugvs"))
    box = w.scenario.obstacles[0]
    w.set_ugv_pose("robot_1", box.center[0] - box.size[0] / 2 - 0.05, box.center[1], 0.0)
    hits, holes, wall = w.ugv_contacts("robot_1")
    assert hits == [0] and holes == [] and not wall
    w.set_ugv_pose("robot_1", 0.10, 1.5, 0.0)
    assert w.ugv_contacts("robot_1")[2]  # touching the x = 0 wall
    hw = World(load_scenario("holes"))
    hole = hw.scenario.obstacles[0]
    hw.set_ugv_pose("robot_1", hole.center[0], hole.center[1] - 0.02, 0.0)
    assert hw.ugv_contacts("robot_1")[1] == [0]


def test_truth_grid_regions(trapped):
    grid, occ, free = trapped.truth_grid(0.05)
    assert grid.shape == (60, 80) and not (occ & free).any()
    # robot_3 is boxed in: its pocket is free, and separate from the main region
    from scipy import ndimage
    labels, _ = ndimage.label(free)
    r3 = grid.world_to_cell(np.array([trapped.scenario.ugv("robot_3").pose[:2]]))[0]
    r1 = grid.world_to_cell(np.array([trapped.scenario.ugv("robot_1").pose[:2]]))[0]
    assert labels[tuple(r3)] != labels[tuple(r1)] and labels[tuple(r3)] > 0
    # an obstacle's cells are occupied
    c = grid.world_to_cell(np.array([trapped.scenario.obstacles[2].center]))[0]
    assert occ[tuple(c)]


def test_uneven_terrain_is_bounded_and_obstacles_sit_on_it():
    w = World(load_scenario("uneven_floor"))
    xy = np.random.default_rng(0).uniform(0.1, 2.9, (2000, 2))
    z = w.terrain_height(xy)
    assert 0.01 < z.max() <= 0.02 + 1e-9 and -0.02 - 1e-9 <= z.min() < -0.01
    o = w.scenario.obstacles[2]
    top = 1.25 - w.cast(_down_rays([o.center])).t_hit[0]
    assert top - w.terrain_height(np.array([o.center]))[0] == pytest.approx(o.size[2], abs=1e-3)
    assert math.isfinite(top)


def test_an_external_ugv_is_in_the_world_only_where_its_reported_odometry_puts_it():
    from app.config import Config
    from app.sim.engine import Simulation
    from pipeline.frames import pose2d

    s = load_scenario("full_two_ugvs")
    sim = Simulation(Config(), s, external=("robot_2",))  # robot_2 starts at (3.5, 2.5), yaw -135 deg
    start = s.ugv("robot_2").pose
    T_uav = pose2d(3.5, 2.5, 0.0, z=1.25)
    w = sim.world
    assert set(sim.ugvs) == {"robot_1"} and set(w.ugv_poses) == {"robot_1"}
    assert w.cast(_down_rays([start[:2]])).kinds(w)[0] == FLOOR  # not heard: nothing stands at its start
    assert sim.render_color(T_uav).image.any() and sim.markers_in_view(T_uav) == []  # a world without it
    out = sim.step(T_uav)
    assert "robot_2" not in out.scans | out.odometry
    assert sim.truth()["robot_2"] == {"pose": (3.5, 2.5, math.radians(-135.0)), "path_length_m": 0.0,
                                      "collisions": 0, "hole_falls": 0, "scored_from": "not heard"}
    sim.report_pose("robot_2", (0.0, 0.0, 0.0))
    assert w.cast(_down_rays([start[:2]])).kinds(w)[0] in (UGV, MARKER)
    sim.report_pose("robot_2", (0.3, 0.0, 0.0))  # 0.3 m ahead, towards the lower left
    x, y, yaw = w.ugv_poses["robot_2"]
    assert (x, y) == pytest.approx((3.5 - 0.3 / math.sqrt(2), 2.5 - 0.3 / math.sqrt(2))) \
        and yaw == pytest.approx(math.radians(-135.0))
    truth = sim.truth()["robot_2"]
    assert truth["path_length_m"] == pytest.approx(0.3) and truth["scored_from"] == "reported odometry"
    assert truth["collisions"] == 0
    for x_odom in (-0.6, -0.61):  # backwards into the corner: one contact episode
        sim.report_pose("robot_2", (x_odom, 0.0, 0.0))
    truth = sim.truth()["robot_2"]
    assert truth["collisions"] == 1 and truth["path_length_m"] == pytest.approx(0.3 + 0.9 + 0.01)
    assert [e.what for e in sim.events] == ["wall"]
    sim.report_pose("robot_2", (3.5, 2.5, 0.5), source="truth topic /robot_2/ground_truth", in_map=True)
    assert w.ugv_poses["robot_2"] == (3.5, 2.5, 0.5) and sim.truth()["robot_2"]["scored_from"] == \
        "truth topic /robot_2/ground_truth"  # a truth topic's pose is in map: back at its start, under the UAV
    assert sim.markers_in_view(T_uav) == ["robot_2"] and sim.render_color(T_uav).image.any()
