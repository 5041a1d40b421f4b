"""Costmap values as costmap_2d computes them, and the layer rules (UAV marks never cleared)."""

import math

import numpy as np
import pytest

from pipeline.costmap import (FREE_SPACE, INSCRIBED_INFLATED_OBSTACLE, LETHAL_OBSTACLE, NO_INFORMATION,
                              Costmap, CostmapParams, combine_max)
from pipeline.frames import GridMap, pose2d
from pipeline.occupancy import OccupancyGrid
from pipeline.params import ParamError, updated
from tests import ugv_synth

GRID = GridMap((0.0, 0.0), 0.05, 40, 40)
THESIS = updated(CostmapParams(), {"inflation_radius_m": 0.15})  # its inflation radius


def free_costmap(params=CostmapParams(), grid=GRID) -> Costmap:
    cm = Costmap(grid, params=params)
    cm.update_static(OccupancyGrid(np.zeros(grid.shape, np.int8), grid))
    return cm


def costmap_2d_cost(d_cells: float, p: CostmapParams, res: float) -> int:
    """costmap_2d InflationLayer::computeCost, written out independently."""
    if d_cells == 0:
        return 254
    if d_cells * res <= p.inscribed_radius_m:
        return 253
    if d_cells > math.ceil(p.inflation_radius_m / res):
        return 0
    return int(252 * math.exp(-p.cost_scaling_factor * (d_cells * res - p.inscribed_radius_m)))


@pytest.mark.parametrize("params", [THESIS, CostmapParams()], ids=["thesis", "default"])
def test_inflation_matches_costmap_2d_at_known_distances(params):
    cm = free_costmap(params)
    centre = np.array([[1.025, 1.025, 0.05]])  # the centre of cell (20, 20)
    cm.mark_uav_obstacles(centre)
    costs = cm.update()
    p = cm.params
    for dr in range(-8, 9):
        for dc in range(-8, 9):
            d = math.hypot(dr, dc)
            assert costs[20 + dr, 20 + dc] == costmap_2d_cost(d, p, 0.05), (dr, dc)
    if params is not THESIS:
        assert costs[20, 26] == 35  # 0.30 m: int(252 exp(-10 * 0.195)) = int(35.9)
        assert costs[20, 27] == FREE_SPACE
        return
    # The thesis setting (inflation 0.15 m, inscribed 0.105 m, scaling 10): hand-checked values.
    assert costs[20, 20] == LETHAL_OBSTACLE
    assert costs[20, 22] == INSCRIBED_INFLATED_OBSTACLE  # 0.10 m
    assert costs[21, 22] == 235  # 0.112 m: 252 exp(-10 * 0.0068)
    assert costs[22, 22] == 175  # 0.141 m
    assert costs[20, 23] == 160  # 0.150 m, the inflation radius
    assert costs[21, 23] == FREE_SPACE  # 0.158 m, beyond it


def test_inflation_table_rebuilt_only_when_its_parameters_change():
    cm = free_costmap(THESIS)
    lut = cm._lut
    cm.set_params(updated(cm.params, {"obstacle_max_z_m": 0.3}))
    assert cm._lut is lut
    cm.set_params(updated(cm.params, {"cost_scaling_factor": 3.0}))
    assert cm._lut is not lut
    cm.mark_uav_obstacles(np.array([[1.025, 1.025, 0.05]]))
    assert cm.update()[20, 23] == int(252 * math.exp(-3.0 * (0.15 - 0.105)))


def test_bad_parameter_names_key_and_range_and_changes_nothing():
    p = CostmapParams()
    with pytest.raises(ParamError) as err:
        updated(p, {"inflation_radius_m": -1.0})
    assert err.value.key == "inflation_radius_m" and "0.0" in err.value.allowed
    assert p.inflation_radius_m == 0.30


def test_static_layer_values_and_unknown_policy():
    data = np.zeros(GRID.shape, np.int8)
    data[:, :10] = -1
    data[5, 30] = 100
    data[6, 30] = 55  # between the free and lethal thresholds: costly, not forbidden
    occ = OccupancyGrid(data, GRID)
    cm = Costmap(GRID)
    cm.update_static(occ)
    costs = cm.update()
    assert costs[5, 30] == LETHAL_OBSTACLE
    assert costs[20, 20] == FREE_SPACE
    assert costs[20, 0] == NO_INFORMATION
    assert 0 < cm.static[6, 30] < INSCRIBED_INFLATED_OBSTACLE
    cm.set_params(updated(cm.params, {"track_unknown_space": False}))
    cm.update_static(occ)
    assert cm.update()[20, 0] == FREE_SPACE


def test_inflation_into_unknown_only_at_inscribed_cost():
    data = np.full(GRID.shape, -1, np.int8)
    data[20, 20] = 100
    cm = Costmap(GRID, params=THESIS)
    cm.update_static(OccupancyGrid(data, GRID))
    costs = cm.update()
    assert costs[20, 22] == INSCRIBED_INFLATED_OBSTACLE  # inside the inscribed radius
    assert costs[22, 22] == NO_INFORMATION  # 175 would be less certain than unknown


def test_combine_max_follows_update_with_max():
    master = np.array([NO_INFORMATION, 10, 200, 10], np.uint8)
    layer = np.array([0, NO_INFORMATION, 100, LETHAL_OBSTACLE], np.uint8)
    combine_max(master, layer)
    assert master.tolist() == [0, 10, 200, LETHAL_OBSTACLE]


def test_uav_layer_height_window_includes_holes_and_excludes_tall_points():
    cm = free_costmap()
    pts = np.array([[0.525, 0.525, -0.08],  # inside a hole
                    [1.025, 0.525, 0.05],  # short box
                    [1.525, 0.525, 0.50],  # above the robot: not an obstacle to it
                    [0.525, 1.525, -2.0]])  # below the window
    assert cm.mark_uav_obstacles(pts) == 2
    costs = cm.update()
    assert costs[10, 10] == LETHAL_OBSTACLE and costs[10, 20] == LETHAL_OBSTACLE
    assert costs[10, 30] == FREE_SPACE and costs[30, 10] == FREE_SPACE
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        cm.mark_uav_obstacles(np.zeros((4, 2)))


def test_lidar_clears_its_own_marks_but_never_the_uav_marks():
    grid = GridMap((-0.1, -0.1), 0.05, 64, 44)
    world = ugv_synth.arena(3.0, 2.0)
    cm = Costmap(grid)
    short_box = np.array([[1.5 + dx, 1.0 + dy, 0.04] for dx in (-0.02, 0.02) for dy in (-0.02, 0.02)])
    cm.mark_uav_obstacles(short_box)
    # The robot looks along the box's row: its LiDAR passes over the box and hits the wall.
    pose = pose2d(0.5, 1.0, 0.0)
    ranges = ugv_synth.lidar(world, 0.5, 1.0, 0.0)
    cm.update_scan(ranges, ugv_synth.ANGLES, pose)
    costs = cm.update()
    box_rc = grid.world_to_cell(np.array([[1.5, 1.0]]))[0]
    wall_rc = grid.world_to_cell(np.array([[3.0, 1.0]]))[0]
    assert costs[tuple(box_rc)] == LETHAL_OBSTACLE
    assert costs[tuple(wall_rc)] == LETHAL_OBSTACLE
    assert costs[tuple(grid.world_to_cell(np.array([[1.0, 1.0]]))[0])] == FREE_SPACE
    # Something seen once by the LiDAR, gone in the next scan: cleared by ray tracing.
    ghost = np.where(np.arange(360) == 0, 0.6, ranges)
    cm.update_scan(ghost, ugv_synth.ANGLES, pose)
    ghost_rc = tuple(grid.world_to_cell(np.array([[1.1, 1.0]]))[0])
    assert cm.lidar[ghost_rc] == LETHAL_OBSTACLE
    cm.update_scan(ranges, ugv_synth.ANGLES, pose)
    assert cm.lidar[ghost_rc] == FREE_SPACE
    costs = cm.update()
    assert costs[ghost_rc] == FREE_SPACE
    assert costs[tuple(box_rc)] == LETHAL_OBSTACLE
