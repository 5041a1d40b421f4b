"""Frontiers, K-means and nearest-frontier assignment, and a whole exploration that terminates."""

import numpy as np
import pytest

from pipeline.costmap import Costmap
from pipeline.exploration import ExplorationParams, assign_frontiers, find_frontiers
from pipeline.frames import GridMap, invert, pose2d, wrap_angle
from pipeline.merge import merge_maps
from pipeline.occupancy import LogOddsGrid, OccupancyGrid
from pipeline.params import updated
from pipeline.planning import GlobalPlanner, PlanningError, PurePursuit, Recovery
from tests import ugv_synth

GRID = GridMap((-0.1, -0.1), 0.05, 84, 44)  # a 4 x 2 m arena with a margin


def corridor_map() -> OccupancyGrid:
    """Known free band y in [0.6, 1.4] from x 0.5 to 3.5, unknown elsewhere, walls along it."""
    data = np.full(GRID.shape, -1, np.int8)
    c = GRID.cell_centers()
    band = (c[..., 0] > 0.5) & (c[..., 0] < 3.5) & (c[..., 1] > 0.6) & (c[..., 1] < 1.4)
    data[band] = 0
    data[band & ((c[..., 1] < 0.65) | (c[..., 1] > 1.35))] = 100
    return OccupancyGrid(data, GRID)


def fields_for(merged: OccupancyGrid, starts, planner=None):
    planner = planner or GlobalPlanner()
    out = []
    for s in starts:
        cm = Costmap(merged.grid)
        cm.update_static(merged)
        cm.update()
        out.append(planner.cost_to_go(cm, s))
    return out


def test_frontiers_are_free_cells_next_to_unknown_grouped_and_filtered():
    merged = corridor_map()
    frontiers = find_frontiers(merged, min_cells=5)
    assert len(frontiers) == 2  # the two open ends of the corridor
    xs = sorted(f.centroid[0] for f in frontiers)
    assert xs[0] == pytest.approx(0.525, abs=0.03) and xs[1] == pytest.approx(3.475, abs=0.03)
    for f in frontiers:
        assert (merged.data[f.cells[:, 0], f.cells[:, 1]] == 0).all()
    # A blacklisted goal removes its frontier; a high minimum size removes both.
    left = min(frontiers, key=lambda f: f.centroid[0])
    kept = find_frontiers(merged, min_cells=5, blacklist=left.centroid[None], blacklist_radius_m=0.5)
    assert len(kept) == 1 and kept[0].centroid[0] > 3
    assert find_frontiers(merged, min_cells=100) == []


def test_kmeans_splits_the_robots_where_nearest_sends_both_to_the_same_end():
    merged = corridor_map()
    starts = [(1.2, 1.0), (1.6, 1.0)]  # both nearer the left end
    fields = fields_for(merged, starts)
    km = assign_frontiers(merged, fields, ExplorationParams())
    assert not km.done
    ends = sorted(g[0] for g in km.goals)
    assert ends[0] < 1.0 and ends[1] > 3.0  # one robot per end of the corridor
    # The robot closer to the right end takes it (minimum total planned cost).
    assert km.goals[1][0] > 3.0
    nearest = assign_frontiers(merged, fields, updated(ExplorationParams(), {"strategy": "nearest"}))
    assert all(g[0] < 1.0 for g in nearest.goals)


def test_unreachable_robot_gets_no_goal_and_done_when_nothing_is_reachable():
    merged = corridor_map()
    data = merged.data.copy()
    c = GRID.cell_centers()
    # Wall the first robot into a pocket of known free space.
    pocket = (c[..., 0] > 1.0) & (c[..., 0] < 1.6) & (c[..., 1] > 0.6) & (c[..., 1] < 1.4)
    ring = pocket & ~((c[..., 0] > 1.05) & (c[..., 0] < 1.55) & (c[..., 1] > 0.65) & (c[..., 1] < 1.35))
    data[ring] = 100
    walled = OccupancyGrid(data, GRID)
    fields = fields_for(walled, [(1.3, 1.0), (2.5, 1.0)])
    a = assign_frontiers(walled, fields, ExplorationParams())
    assert a.goals[0] is None and np.isinf(a.costs[0])
    assert a.goals[1] is not None and not a.done
    alone = assign_frontiers(walled, fields[:1], ExplorationParams())
    assert alone.done and alone.goals == [None]


WORLD_GRID = GridMap((-0.1, -0.1), 0.05, 144, 84)  # 7 x 4 m arena with a margin
# Three rooms joined by doorways; a low box (LiDAR-invisible) half-blocks the first doorway.
ROOM_WALLS = [((2.5, 0.0), (2.5, 2.6)), ((4.8, 4.0), (4.8, 1.4)), ((4.8, 1.4), (5.8, 1.4))]
LOW_BOX = ((2.2, 2.55), (2.9, 3.15))


def explore(strategy: str, *, uav_obstacles: bool = True, max_time_s: float = 600.0):
    """Two robots explore three rooms (7 x 4 m) past a low box only the UAV sees."""
    world = ugv_synth.arena(7.0, 4.0, ROOM_WALLS)
    low_box = np.array(ugv_synth.box_segments(*LOW_BOX))
    (bx0, by0), (bx1, by1) = LOW_BOX
    box_cloud = np.array([(x, y, 0.05) for x in np.arange(bx0, bx1 + 1e-6, 0.02)
                          for y in np.arange(by0, by1 + 1e-6, 0.02)])
    starts = [(0.5, 0.5, 0.0), (0.6, 3.4, -np.pi / 2)]
    params = updated(ExplorationParams(), {"strategy": strategy})
    planner = GlobalPlanner()
    poses = [list(s) for s in starts]
    grids = [LogOddsGrid() for _ in starts]
    costmaps = [Costmap(WORLD_GRID) for _ in starts]
    if uav_obstacles:
        for cm in costmaps:
            cm.mark_uav_obstacles(box_cloud)
    followers: list = [None, None]
    recoveries = [Recovery(), Recovery()]
    blacklist = []
    dt, t, last_assign = 0.1, 0.0, -1e9
    min_clearance = np.inf
    merged = None
    done = False
    while t < max_time_s:
        if round(t / dt) % 2 == 0:  # 5 Hz LiDAR
            for k, (x, y, yaw) in enumerate(poses):
                ranges = ugv_synth.lidar(world, x, y, yaw)
                T_map_base = pose2d(x, y, yaw)
                grids[k].update(ranges, ugv_synth.ANGLES, invert(pose2d(*starts[k])) @ T_map_base)
                costmaps[k].update_scan(ranges, ugv_synth.ANGLES, T_map_base)
        need = any(f is None for f in followers) or t - last_assign >= params.reassign_period_s
        if need:
            merged = merge_maps([g.to_msg() for g in grids], starts, WORLD_GRID)
            for cm in costmaps:
                cm.update_static(merged)
                cm.update()
            fields = [planner.cost_to_go(cm, p[:2]) for cm, p in zip(costmaps, poses)]
            assignment = assign_frontiers(merged, fields, params, blacklist=np.array(blacklist).reshape(-1, 2))
            if assignment.done:
                done = True
                break
            last_assign = t
            for k, goal in enumerate(assignment.goals):
                followers[k] = None
                if goal is None:
                    continue
                try:
                    followers[k] = PurePursuit(fields[k].path_to(goal))
                    recoveries[k].reset()
                except PlanningError:
                    blacklist.append(goal)
        for k in range(len(poses)):
            x, y, yaw = poses[k]
            f = followers[k]
            if f is None:
                continue
            if planner.path_blocked(f.path, costmaps[k], from_index=f.index):
                followers[k] = None
                continue
            cmd = recoveries[k].update(t, x, y, yaw) or f.command(x, y, yaw)
            if cmd.done:
                if recoveries[k].gave_up:
                    blacklist.append(f.path.xy[-1])
                followers[k] = None
                continue
            poses[k] = [x + cmd.v * np.cos(yaw) * dt, y + cmd.v * np.sin(yaw) * dt,
                        float(wrap_angle(yaw + cmd.w * dt))]
        xy = np.array([p[:2] for p in poses])
        min_clearance = min(min_clearance, ugv_synth.clearance(np.vstack([world, low_box]), xy).min())
        t += dt
    centres = WORLD_GRID.cell_centers()
    inside = (centres[..., 0] > 0) & (centres[..., 0] < 7) & (centres[..., 1] > 0) & (centres[..., 1] < 4)
    truth_free = inside & (ugv_synth.clearance(world, centres.reshape(-1, 2)).reshape(WORLD_GRID.shape) > 0.05)
    merged = merge_maps([g.to_msg() for g in grids], starts, WORLD_GRID)
    coverage = (merged.free() & truth_free).sum() / truth_free.sum()
    return done, t, coverage, min_clearance


def test_two_robots_explore_three_rooms_to_the_end_without_touching_the_low_box():
    done, t, coverage, clearance = explore("kmeans")
    assert done and t < 300
    assert coverage >= 0.95
    assert clearance > 0.105  # the footprint never touched a wall or the UAV-only box
    # The control: without the UAV layer a robot drives into the box it cannot sense.
    _, _, _, blind_clearance = explore("kmeans", uav_obstacles=False)
    assert blind_clearance < 0.105


def test_nearest_frontier_baseline_also_terminates():
    done, t, coverage, clearance = explore("nearest")
    assert done and t < 300 and coverage >= 0.95 and clearance > 0.105


def test_a_frontier_under_the_robot_is_not_its_goal():
    data = corridor_map().data.copy()
    c = GRID.cell_centers()
    # Close the right end but for a gap of three cells: a small frontier, the robot on it.
    end = (c[..., 0] > 3.45) & (c[..., 0] < 3.5) & (data == 0) & (np.abs(c[..., 1] - 1.0) > 0.06)
    data[end] = 100
    merged = OccupancyGrid(data, GRID)
    params = updated(ExplorationParams(), {"strategy": "nearest", "min_frontier_cells": 1})
    small = max(find_frontiers(merged, min_cells=1), key=lambda f: f.centroid[0])
    assert small.size <= 3
    a = assign_frontiers(merged, fields_for(merged, [tuple(small.centroid)]), params)
    assert a.goals[0][0] < 1.0  # the far end, not the frontier it stands on
