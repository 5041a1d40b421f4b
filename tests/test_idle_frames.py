"""The simulator's cameras at rest: a pose seen again in an unchanged World is not cast again
(app/sim/camera.py PinholeRays.cast_image), and its frames are exactly those of a fresh cast."""

from __future__ import annotations

import numpy as np

from app.config import CameraConfig
from app.sim.camera import ColorCamera, DepthCamera
from app.sim.scenario import load_scenario
from app.sim.world import World
from pipeline.frames import pose2d


def _counted(cam) -> list[int]:
    """How often each of `cam`'s ray sets really cast an image (one cell per call)."""
    calls: list[int] = []
    for rays in {id(r): r for r in (cam.rays, getattr(cam, "_shading_rays", cam.rays))}.values():
        cast = rays._cast_image

        def counting(*a, _cast=cast, **k):
            calls.append(1)
            return _cast(*a, **k)

        rays._cast_image = counting
    return calls


def test_the_same_pose_is_cast_once_and_renders_as_a_fresh_cast():
    world = World(load_scenario("map_init_three"))
    x, y, _ = world.ugv_poses["robot_1"]
    T_map_uav = pose2d(x, y, 0.2, z=1.25)
    for make in (lambda w: ColorCamera(w, CameraConfig()), lambda w: DepthCamera(w, CameraConfig())):
        cam, fresh = make(world), make(World(load_scenario("map_init_three")))
        calls = _counted(cam)
        T = cam.T_map_camera(T_map_uav)
        first = cam.render(T, np.random.default_rng(3))
        again = cam.render(T, np.random.default_rng(4))  # the noise is drawn anew, the cast is kept
        assert len(calls) == 1
        np.testing.assert_array_equal(again, fresh.render(T, np.random.default_rng(4)))
        assert not np.array_equal(first, again)


def test_a_moved_robot_or_camera_is_cast_again():
    world = World(load_scenario("map_init_three"))
    cam = DepthCamera(world, CameraConfig())
    calls = _counted(cam)
    x, y, yaw = world.ugv_poses["robot_1"]
    T = cam.T_map_camera(pose2d(x, y, 0.0, z=1.25))
    before = cam.render(T, np.random.default_rng(1))
    world.set_ugv_pose("robot_1", x + 0.3, y, yaw)  # under the camera: the depth changes
    moved = cam.render(T, np.random.default_rng(1))
    cam.render(cam.T_map_camera(pose2d(x + 0.01, y, 0.0, z=1.25)), np.random.default_rng(1))
    assert len(calls) == 3
    assert not np.array_equal(before, moved)
    fresh = World(load_scenario("map_init_three"))
    fresh.set_ugv_pose("robot_1", x + 0.3, y, yaw)
    np.testing.assert_array_equal(moved, DepthCamera(fresh, CameraConfig()).render(T, np.random.default_rng(1)))
