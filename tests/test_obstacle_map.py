"""pipeline/obstacle_map.py: evidence fusion, the thesis store, the mapper and the evaluation."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from obstacle_synth import T_UAV_CAMERA, Scene, Thing, build_raycaster, intrinsics, render_depth, straight_poses
from pipeline.frames import GridMap
from pipeline.evaluation import TruthObstacle, _candidate_pairs, arena_walls, bbox, distance_to_polygon, evaluate
from pipeline.obstacle_map import EvidenceGrid, ObstacleMapper, PointAccumulator
from pipeline.obstacles import (DepthFrame, FloorObservation, ObstacleCluster, ObstacleParams, ObstacleResult,
                                UgvFootprint)

P = ObstacleParams()
GRID = GridMap((0.0, 0.0), 0.01, 200, 200)


def observation(obstacles: np.ndarray = np.zeros((0, 2)), *, height: float = 0.05,
                free_box: tuple[float, float, float, float] | None = (0.0, 0.0, 2.0, 2.0)) -> ObstacleResult:
    """A frame that saw obstacle columns at `obstacles` (M, 2) and floor everywhere else in
    `free_box` (xmin, ymin, xmax, ymax)."""
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 2)
    free = np.zeros(GRID.shape, dtype=bool)
    if free_box is not None:
        c = GRID.cell_centers()
        free = (c[..., 0] >= free_box[0]) & (c[..., 0] < free_box[2]) & (c[..., 1] >= free_box[1]) & \
            (c[..., 1] < free_box[3])
    if len(obstacles):
        rc = GRID.world_to_cell(obstacles)
        free[rc[:, 0], rc[:, 1]] = False
    n = len(obstacles)
    return ObstacleResult(mode="default", stamp_s=0.0, T_map_camera=np.eye(4),
                          points=np.concatenate([obstacles, np.full((n, 1), height)], axis=1),
                          labels=np.zeros(n, dtype=np.int64), heights=np.full(n, height), weights=np.full(n, 12.0),
                          clusters=(), floor=FloorObservation(GRID, free, np.ones(GRID.shape, dtype=bool)),
                          timings={})


def square(cx: float, cy: float, side: float = 0.05, res: float = 0.01) -> np.ndarray:
    """Column centres of a side x side square centred on (cx, cy), a column centre for odd counts."""
    k = int(round(side / res))
    g = (np.arange(k) - (k - 1) / 2) * res
    X, Y = np.meshgrid(cx + g, cy + g)
    return np.stack([X.ravel(), Y.ravel()], axis=1)


# --- EvidenceGrid ----------------------------------------------------------------------------

def test_repeated_hits_make_an_obstacle_single_noise_does_not():
    g = EvidenceGrid(0.01)
    box = square(1.005, 1.005)
    rng = np.random.default_rng(0)
    for k in range(6):
        noise = rng.uniform(0.2, 1.8, (40, 2))  # fresh noise columns every frame
        g.integrate(observation(np.concatenate([box, noise])), (), P)
        if k == 1:  # two hits: not yet evidence enough (threshold 2.0, hit 0.85)
            assert len(g.cloud(P)) == 0
    cl = g.clusters(P)
    assert len(cl) == 1
    assert math.dist(cl[0].center, (1.005, 1.005)) < 1e-9 and cl[0].n_points == 25
    assert abs(cl[0].height_m - 0.05) < 1e-9
    np.testing.assert_allclose(g.cloud(P)[:, 2], 0.05)


def test_an_obstacle_later_seen_gone_is_removed():
    g = EvidenceGrid(0.01)
    for _ in range(10):
        g.integrate(observation(square(1.0, 1.0)), (), P)
    assert len(g.clusters(P)) == 1
    views = 0
    while g.clusters(P):
        g.integrate(observation(), (), P)  # the floor is seen where the box was
        views += 1
    # from the clamp (3.5) below the threshold (2.0) at 0.4 per view: 4 views
    assert views == 4
    for _ in range(6):
        g.integrate(observation(), (), P)
    assert len(g) == 0  # no evidence left: forgotten


def test_columns_not_seen_keep_their_evidence():
    g = EvidenceGrid(0.01)
    for _ in range(5):
        g.integrate(observation(square(1.0, 1.0)), (), P)
    for _ in range(10):  # views that do not cover the box
        g.integrate(observation(free_box=(1.5, 1.5, 2.0, 2.0)), (), P)
    assert len(g.clusters(P)) == 1


def test_memory_is_bounded_and_the_weakest_go_first():
    p = ObstacleParams(fusion_max_voxels=200)
    g = EvidenceGrid(0.01)
    rng = np.random.default_rng(1)
    for _ in range(8):
        g.integrate(observation(square(1.005, 1.005), free_box=None), (), p)
    for _ in range(30):
        g.integrate(observation(rng.uniform(0.2, 1.8, (100, 2)), free_box=None), (), p)
        assert len(g) <= 200
    assert len(g.clusters(p)) == 1 and math.dist(g.clusters(p)[0].center, (1.005, 1.005)) < 1e-9


def test_ugv_footprint_is_cleared_but_a_neighbour_is_kept():
    g = EvidenceGrid(0.01)
    ugv = UgvFootprint("robot_1", 1.0, 1.0)
    for _ in range(5):  # the UGV seen before it was localized, and a box 4 cm from its edge
        g.integrate(observation(np.concatenate([square(1.0, 1.0, 0.2), square(1.175, 1.005)])), (), P)
    g.integrate(observation(free_box=None), (ugv,), P)
    cl = g.clusters(P)
    assert len(cl) == 1 and math.dist(cl[0].center, (1.175, 1.005)) < 1e-9


def test_voxel_change_rebins_the_store():
    g = EvidenceGrid(0.01)
    for _ in range(4):
        g.integrate(observation(square(1.01, 1.01, 0.1)), (), P)  # columns 0.96 .. 1.06
    coarse = ObstacleParams(voxel_m=0.02)
    g.integrate(observation(free_box=None), (), coarse)
    assert g.resolution_m == 0.02 and len(g) == 25
    assert math.dist(g.clusters(coarse)[0].center, (1.01, 1.01)) < 1e-9


def test_holes_are_clustered_apart_from_obstacles():
    g = EvidenceGrid(0.01)
    box, pit = square(1.005, 1.005), square(1.055, 1.005)  # touching
    for _ in range(4):
        r1 = observation(box, height=0.05)
        g.integrate(r1, (), P)
        g.integrate(observation(pit, height=-0.1, free_box=None), (), P)
    hs = sorted(c.height_m for c in g.clusters(P))
    np.testing.assert_allclose(hs, [-0.1, 0.05])


# --- thesis store ----------------------------------------------------------------------------

def test_thesis_store_grows_without_bound_and_erases_04m_around_ugvs():
    s = PointAccumulator()
    pts = np.array([[1.0, 1.0, 0.05], [1.3, 1.0, 0.05], [2.0, 1.0, 0.05]])
    res = ObstacleResult(mode="thesis", stamp_s=0.0, T_map_camera=np.eye(4), points=pts,
                         labels=np.arange(3), heights=pts[:, 2], weights=np.ones(3), clusters=(),
                         floor=None, timings={})
    for _ in range(5):
        s.integrate(res, (), P)
    assert len(s) == 15  # the same points stored again every frame
    s.integrate(res, (UgvFootprint("robot_1", 1.0, 1.05),), P)
    # the real obstacle 0.3 m from the UGV went too (the thesis fault the default store avoids)
    np.testing.assert_allclose(np.unique(s.cloud(P)[:, 0]), [2.0])


# --- evaluation ------------------------------------------------------------------------------

def cluster(xy, label=0, h=0.05) -> ObstacleCluster:
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    c = xy.mean(axis=0)
    return ObstacleCluster(label=label, center=(float(c[0]), float(c[1])), bbox=bbox(xy),
                           height_m=h, n_points=len(xy), xy=xy)


def test_distance_to_polygon():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    np.testing.assert_allclose(distance_to_polygon([[0.5, 0.5], [1.5, 0.5], [2, 2], [0.5, -0.25]], sq),
                               [0, 0.5, math.sqrt(2), 0.25])


def test_evaluate_detections_centre_error_and_false_detections():
    box = TruthObstacle((1.0, 1.0), np.array([[0.975, 0.975], [1.025, 0.975], [1.025, 1.025], [0.975, 1.025]]), 0.05)
    hole = TruthObstacle((2.0, 1.0), np.array([[1.9, 0.9], [2.1, 0.9], [2.1, 1.1], [1.9, 1.1]]), -0.1, "hole")
    missed = TruthObstacle((1.0, 2.0), np.array([[0.99, 1.99], [1.01, 1.99], [1.01, 2.01], [0.99, 2.01]]), 0.01)
    clusters = [cluster(square(1.01, 1.0)),  # the box, 1 cm off
                cluster(square(2.06, 1.0, 0.02), h=-0.08),  # at the hole's edge: within the grown footprint
                cluster(square(0.03, 1.5, 0.02)),  # on the wall x = 0
                cluster(square(2.6, 2.5, 0.02)),  # on the UGV at (2.7, 2.5)
                cluster(square(1.5, 1.5, 0.02))]  # false
    ev = evaluate(clusters, [box, hole, missed], arena_walls((3.0, 3.0)), [(2.7, 2.5, 0.0)])
    assert [r.detected for r in ev.truth] == [True, True, False]
    assert abs(ev.truth[0].center_error_m - 0.01) < 1e-9 and abs(ev.truth[1].center_error_m - 0.06) < 1e-9
    assert ev.truth[2].center_error_m is None and ev.detected_count == 2
    assert ev.false_detections == 1 and ev.false_clusters == (4,)
    assert abs(ev.mean_center_error_m - 0.035) < 1e-9


_xy = st.tuples(st.floats(0.0, 4.0), st.floats(0.0, 4.0))


@settings(max_examples=200, deadline=None, database=None, derandomize=True)
@given(clusters=st.lists(st.lists(_xy, min_size=1, max_size=6), max_size=8),
       polygons=st.lists(st.lists(_xy, min_size=3, max_size=5), max_size=8),
       grow_m=st.sampled_from([0.0, 0.05, 0.5]))
def test_the_evaluation_pruning_keeps_every_pair_within_grow(clusters, polygons, grow_m):
    """The bounding-circle pruning may keep far pairs, never drop a near one."""
    kept = set(_candidate_pairs([bbox(c) for c in clusters], [bbox(p) for p in polygons], grow_m))
    near = {(i, j) for i, c in enumerate(clusters) for j, p in enumerate(polygons)
            if distance_to_polygon(np.array(c), np.array(p)).min() <= grow_m}
    assert near <= kept


# --- fusion on rendered frames ---------------------------------------------------------------

@pytest.mark.slow
def test_fusion_detects_a_2cm_box_without_false_positives():
    """A 5 x 5 x 2 cm box sits right at the 2 cm threshold, so a frame sees only part of its
    top; eight fused frames of a 0.10 m/s pass find it, and nothing else, in the default store."""
    o3d.utility.random.seed(3)
    boxes = [Thing((1.1, 1.2), (0.05, 0.05), 0.02), Thing((1.4, 1.2), (0.05, 0.05), 0.04)]
    rs = build_raycaster(Scene(size=(2.4, 2.4), things=boxes))
    K = intrinsics()
    poses, _ = straight_poses((1.1, 1.2), (1.4, 1.2))
    mapper = ObstacleMapper(ObstacleParams())
    rng = np.random.default_rng(11)
    for t in np.linspace(0.5, 2.5, 8):
        depth = render_depth(rs, poses.at(t), K, rng=rng, s=0.10)
        mapper.process(DepthFrame(depth, K, T_UAV_CAMERA, float(t)), poses, now_s=float(t) + 0.2)
    truth = [TruthObstacle(b.center, b.corners(), b.height) for b in boxes]
    ev = evaluate(mapper.clusters(), truth, arena_walls((2.4, 2.4)), [])
    assert ev.detected_count == 2 and ev.false_detections == 0
    assert ev.mean_center_error_m < 0.01
    assert len(mapper.cloud()) > 25


@pytest.mark.slow
def test_a_live_mode_change_keeps_the_fused_obstacles_both_ways():
    from app.backends.sim import SimBackend
    from app.config import load_config
    from app.mission.mission import Mission
    from app.sim.scenario import load_scenario
    from tests.console_server import FAST

    scenario = load_scenario("full_two_ugvs")
    config = load_config(None, scenario.site().config_overrides() + [o for o in FAST if not o.startswith("sim.world.speed")]
                         + ["mission.explore=false"])
    mission = Mission(config, SimBackend(config, scenario))
    mission.launch_survey()
    while mission.snapshot().phase == "survey" and mission._uav.link.progress.fraction < 0.6:
        mission.step()

    def detected() -> set[int]:
        """The scenario's obstacles a stored cluster overlaps (grown by 5 cm, as the report counts)."""
        return {i for i, o in enumerate(scenario.obstacles)
                for c in mission._obstacles.clusters() if o.contains(np.asarray(c.xy), grow=0.05).any()}

    cloud, found = mission.snapshot().obstacle_cloud, detected()
    assert found
    for mode in ("thesis", "default"):
        mission.set_params({"obstacles": {"mode": mode}})
        assert detected() == found, mode
        moved = mission.snapshot().obstacle_cloud  # the same columns, one point each, at their mean z
        assert len(moved) == len(cloud) and np.allclose(np.sort(moved, axis=0), np.sort(cloud, axis=0), atol=1e-9)
    while mission.snapshot().phase == "survey":  # and fusion goes on in the store it was moved to
        mission.step()
    assert detected() >= found
