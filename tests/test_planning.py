"""Global planning around obstacles only the UAV saw, typed failures, path following, recovery."""

import numpy as np
import pytest

from pipeline.costmap import Costmap, CostmapParams
from pipeline.frames import GridMap, pose2d, wrap_angle
from pipeline.occupancy import OccupancyGrid
from pipeline.params import updated
from pipeline.planning import (GlobalPlanner, GoalOccupied, NoPath, PlanningParams, PurePursuit, Recovery,
                               StartOccupied, plan)
from tests import ugv_synth

GRID = GridMap((-0.1, -0.1), 0.05, 64, 44)
WORLD = ugv_synth.arena(3.0, 2.0)
# A low wall (8 cm) across most of the arena: below the LiDAR plane, seen only by the UAV.
LOW_WALL = np.array(ugv_synth.box_segments((1.45, 0.0), (1.55, 1.3)))


def arena_costmap(extra_walls=()) -> Costmap:
    walls = np.vstack([WORLD, *extra_walls]) if len(extra_walls) else WORLD
    data = np.where(ugv_synth.rasterize(walls, GRID), 100, 0).astype(np.int8)
    cm = Costmap(GRID)
    cm.update_static(OccupancyGrid(data, GRID))
    cm.update()
    return cm


def low_wall_cloud() -> np.ndarray:
    xs, ys, zs = np.meshgrid(np.arange(1.45, 1.551, 0.01), np.arange(0.0, 1.301, 0.01), [0.0, 0.04, 0.08])
    return np.column_stack([xs.ravel(), ys.ravel(), zs.ravel()])


def test_planner_goes_around_an_obstacle_only_the_uav_layer_has():
    cm = arena_costmap()
    start, goal = (0.5, 0.5), (2.5, 0.5)
    planner = GlobalPlanner()
    straight = planner.plan(cm, start, goal)
    assert (ugv_synth.clearance(LOW_WALL, straight.xy) < 0.05).any()  # control: through the wall

    cm.mark_uav_obstacles(low_wall_cloud())
    # The robot's LiDAR scans pass over the low wall; they must not clear the UAV marks.
    for x in (0.5, 1.0):
        pose = pose2d(x, 0.5, 0.0)
        cm.update_scan(ugv_synth.lidar(WORLD, x, 0.5, 0.0), ugv_synth.ANGLES, pose)
    cm.update()
    path = planner.plan(cm, start, goal)
    assert np.hypot(*(path.xy[0] - start)) < 0.05 and np.hypot(*(path.xy[-1] - goal)) < 0.05
    # The footprint (radius 0.105 m) never touches the low wall: the path passes above it.
    assert ugv_synth.clearance(LOW_WALL, path.xy).min() > CostmapParams().inscribed_radius_m
    assert path.xy[:, 1].max() > 1.3 + 0.105
    assert path.length_m > straight.length_m + 0.8
    assert ugv_synth.clearance(WORLD, path.xy).min() > 0.105


def test_path_is_near_the_straight_line_on_an_empty_map():
    cm = arena_costmap()
    path = plan(cm, (0.5, 0.5), (2.5, 1.5))
    dr, dc = np.abs(path.cells[-1] - path.cells[0])
    octile = (max(dr, dc) + (np.sqrt(2) - 1) * min(dr, dc)) * GRID.resolution
    assert path.length_m == pytest.approx(octile)  # the shortest 8-connected path
    assert path.cost == pytest.approx(PlanningParams().neutral_cost * octile)  # all free cells


def test_typed_failures():
    box = np.array(ugv_synth.box_segments((2.0, 0.7), (2.6, 1.3)))
    cm = arena_costmap([box])
    planner = GlobalPlanner()
    with pytest.raises(StartOccupied):
        planner.plan(cm, (0.0, 1.0), (1.0, 1.0))  # on the arena wall
    with pytest.raises(StartOccupied):
        planner.plan(cm, (-5.0, 1.0), (1.0, 1.0))  # off the map
    with pytest.raises(GoalOccupied):
        planner.plan(cm, (0.5, 1.0), (1.0, 5.0))
    with pytest.raises(NoPath):
        planner.plan(cm, (0.5, 1.0), (2.3, 1.0))  # inside the closed box
    with pytest.raises(GoalOccupied):
        planner.plan(cm, (0.5, 1.0), (0.5, -0.08))  # behind the arena wall, its inscribed zone
    # A goal on the box's wall moves to the nearest reachable cell within tolerance.
    near = planner.plan(cm, (0.5, 1.0), (2.0, 1.0))
    assert np.hypot(*(near.xy[-1] - (2.0, 1.0))) <= PlanningParams().goal_tolerance_m
    assert near.xy[-1][0] < 2.0


def test_unknown_policy():
    # The only way to the goal crosses unknown space.
    data = np.where(ugv_synth.rasterize(WORLD, GRID), 100, 0).astype(np.int8)
    cols = GRID.world_to_cell(np.array([[1.3, 0.0], [1.7, 0.0]]))[:, 1]
    data[:, cols[0]:cols[1]] = -1
    data[GRID.world_to_cell(np.array([[0, 0.0]]))[0, 0], :] = 100
    cm = Costmap(GRID)
    cm.update_static(OccupancyGrid(data, GRID))
    cm.update()
    start, goal = (0.5, 1.0), (2.5, 1.0)
    path = GlobalPlanner().plan(cm, start, goal)
    assert path.length_m < 2.2
    with pytest.raises(NoPath):
        GlobalPlanner(params=updated(PlanningParams(), {"unknown_policy": "lethal"})).plan(cm, start, goal)
    cheap = GlobalPlanner(params=updated(PlanningParams(), {"unknown_policy": "free"})).plan(cm, start, goal)
    assert cheap.cost < path.cost


def test_replan_when_the_path_gets_blocked():
    cm = arena_costmap()
    path = GlobalPlanner().plan(cm, (0.5, 0.5), (2.5, 0.5))
    assert not GlobalPlanner().path_blocked(path, cm)
    cm.mark_uav_obstacles(np.array([[1.5, 0.5, 0.05]]))
    cm.update()
    assert GlobalPlanner().path_blocked(path, cm)
    assert not GlobalPlanner().path_blocked(path, cm, from_index=len(path.cells) - 3)


def simulate(path, params=PlanningParams(), pose=(0.5, 0.5, 0.0), dt=0.05, steps=2000):
    follower = PurePursuit(path, params=params)
    x, y, yaw = pose
    track, cmds = [], []
    for _ in range(steps):
        cmd = follower.command(x, y, yaw)
        cmds.append(cmd)
        if cmd.done:
            break
        x += cmd.v * np.cos(yaw) * dt
        y += cmd.v * np.sin(yaw) * dt
        yaw = float(wrap_angle(yaw + cmd.w * dt))
        track.append((x, y))
    return np.array(track), cmds


def test_pure_pursuit_reaches_the_goal_within_limits_and_close_to_the_path():
    cm = arena_costmap()
    cm.mark_uav_obstacles(low_wall_cloud())
    cm.update()
    path = GlobalPlanner().plan(cm, (0.5, 0.5), (2.5, 0.5))
    # Start facing away: the controller must turn in place first.
    track, cmds = simulate(path, pose=(0.5, 0.5, np.pi))
    p = PlanningParams()
    assert cmds[-1].done
    assert np.hypot(*(track[-1] - (2.5, 0.5))) <= p.xy_goal_tolerance_m + 1e-9
    assert max(abs(c.v) for c in cmds) <= p.max_linear_mps + 1e-9
    assert max(abs(c.w) for c in cmds) <= p.max_angular_rps + 1e-9
    dev = np.hypot(track[:, None, 0] - path.xy[None, :, 0], track[:, None, 1] - path.xy[None, :, 1]).min(axis=1)
    assert dev.max() < 0.08
    assert ugv_synth.clearance(LOW_WALL, track).min() > 0.105  # the real robot misses the wall too


def test_recovery_backs_up_rotates_then_gives_up():
    p = PlanningParams()
    rec = Recovery(params=p)
    t, x, y, yaw = 0.0, 1.0, 1.0, 0.0
    seen = []
    while t < 200 and not rec.gave_up:
        cmd = rec.update(t, x, y, yaw)
        seen.append("follow" if cmd is None else ("backup" if cmd.v < 0 else ("rotate" if cmd.w else "stop")))
        if cmd is not None:
            # A wedged robot: it backs up at half the commanded speed, then spins freely.
            x += 0.5 * cmd.v * 0.1
            yaw += cmd.w * 0.1
        t += 0.1
    assert rec.gave_up and rec.rounds == p.max_recoveries
    phases = [s for i, s in enumerate(seen) if i == 0 or s != seen[i - 1]]
    assert phases == ["follow", "backup", "rotate", "follow", "backup", "rotate", "follow", "stop"]
    # Progress resets the clock: a moving robot never triggers a recovery.
    rec = Recovery(params=p)
    assert all(rec.update(0.1 * i, 0.02 * i, 0.0, 0.0) is None for i in range(500))


def test_budgeted_search_is_exact_and_falls_back_for_long_detours():
    grid = GridMap((0.0, 0.0), 0.05, 200, 200)  # 10 x 10 m: near goals take the budgeted search
    walls = np.vstack([ugv_synth.arena(10.0, 10.0), [((5.0, 0.0), (5.0, 9.0))]])
    cm = Costmap(grid)
    cm.update_static(OccupancyGrid(np.where(ugv_synth.rasterize(walls, grid), 100, 0).astype(np.int8), grid))
    cm.update()
    planner = GlobalPlanner()
    for start, goal in [((2.0, 2.0), (4.0, 3.0)),  # near, direct: within the budget
                        ((4.5, 1.0), (5.5, 1.0))]:  # 1 m apart across the wall: an 17 m detour
        path = planner.plan(cm, start, goal)
        full = planner.cost_to_go(cm, start).path_to(goal)
        assert path.cost == pytest.approx(full.cost) and (path.cells == full.cells).all()
    assert path.length_m > 16.0


def test_a_robot_that_drifted_into_the_inscribed_zone_can_plan_out():
    cm = arena_costmap()
    cm.mark_uav_obstacles(low_wall_cloud())
    cm.update()
    start = (1.45 - 0.08, 0.5)  # 8 cm from the low wall: inside its inscribed radius
    assert cm.cost_at(np.array([start]))[0] == 253
    path = GlobalPlanner().plan(cm, start, (0.5, 0.5))
    assert ugv_synth.clearance(LOW_WALL, path.xy[3:]).min() > 0.105  # out of it within a few cells
    with pytest.raises(StartOccupied):
        GlobalPlanner().plan(cm, (1.5, 0.5), (0.5, 0.5))  # on the wall itself: lethal
