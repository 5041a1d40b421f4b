"""The simulator's cameras at rest: a pose seen again in an unchanged World is not cast again
(app/sim/camera.py PinholeRays.cast_image), and its frames are exactly those of a fresh cast; idle,
a frame of an unchanged scene is not rendered at all but delivered again (app/sim/render.py
FramePipeline.reuse_unchanged), and a survey's frames are every one rendered."""

from __future__ import annotations

import numpy as np

from app.backends.sim import SimBackend
from app.config import CameraConfig, load_config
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


IDLE_S = 1.0  # one frame of each kind a second: the mission's idle rate
SMALL = ("camera.color_width=320", "camera.color_height=240", "camera.depth_width=212", "camera.depth_height=120")


def _backend(*, idle: float | None, reuse: bool = True) -> SimBackend:
    s = load_scenario("map_init_three")
    b = SimBackend(load_config(None, s.site().config_overrides() + list(SMALL)), s, seed=5)
    b.cameras.idle(idle)
    if not reuse:  # the reference: every frame rendered, as before reuse
        b.sim.frames.reuse_unchanged(False)
    b.cameras.start()
    return b


def _run(backends, seconds: float, *, drive: tuple[float, float] | None = None) -> list[tuple[list, list]]:
    """Step `backends` alike for `seconds` (robot_1 driven at `drive` = (v, w) meanwhile); their frames."""
    out = [([], []) for _ in backends]
    for _ in range(round(seconds / backends[0].tick_s)):
        for b, (color, depth) in zip(backends, out):
            if drive is not None:
                b.ugvs["robot_1"].cmd_vel(*drive)
            b.step()
            c, d = b.cameras.poll()
            color += c
            depth += d
    return out


def test_an_idle_unchanged_world_delivers_frames_without_rendering_them():
    reusing, reference = _backend(idle=IDLE_S), _backend(idle=IDLE_S, reuse=False)
    try:
        (color, depth), (ref_color, ref_depth) = _run([reusing, reference], 10.0)
        assert reusing.sim.frames.rendered == {"in_process": 2, "in_workers": 0, "reused": len(color) + len(depth) - 2}
        assert reference.sim.frames.rendered["in_process"] == len(ref_color) + len(ref_depth)
        for frames, ref, pixels in ((color, ref_color, "image"), (depth, ref_depth, "depth")):
            assert len(frames) == len(ref) >= 9  # a live camera: a frame a second, as without reuse
            assert [f.seq for f in frames] == [f.seq for f in ref]
            assert [f.stamp_s for f in frames] == [f.stamp_s for f in ref]  # stamps and their jitter as before
            assert len({f.seq for f in frames}) == len(frames)
            first = getattr(frames[0], pixels)
            np.testing.assert_array_equal(first, getattr(ref[0], pixels))  # the one rendered is today's
            for f in frames[1:]:
                np.testing.assert_array_equal(getattr(f, pixels), first)
                assert getattr(f, pixels) is not first  # each frame's own pixels: a consumer may write to them
        # rendered anew, a frame's noise differs (landed, the depth camera is too near the floor to see)
        assert not np.array_equal(ref_color[1].image, color[0].image)
    finally:
        reusing.close()
        reference.close()


def test_a_moved_robot_is_rendered_anew():
    reusing, reference = _backend(idle=IDLE_S), _backend(idle=IDLE_S, reuse=False)
    try:
        _run([reusing, reference], 3.0)
        rendered = reusing.sim.frames.rendered["in_process"]
        assert rendered == 2
        (color, depth), (ref_color, ref_depth) = _run([reusing, reference], 3.0, drive=(0.1, 0.2))
        # every frame while it drives shows it elsewhere (the depth camera sees it or not: the scene moved)
        assert reusing.sim.frames.rendered["in_process"] == rendered + len(color) + len(depth)
        for frames, ref, pixels in ((color, ref_color, "image"), (depth, ref_depth, "depth")):
            for f, r in zip(frames, ref, strict=True):
                np.testing.assert_array_equal(getattr(f, pixels), getattr(r, pixels))  # bit for bit today's
        rendered = reusing.sim.frames.rendered["in_process"]
        _run([reusing, reference], 5.0)  # it brakes to rest (one or two frames more), then nothing renders
        settled = reusing.sim.frames.rendered["in_process"]
        assert settled <= rendered + 6
        _run([reusing, reference], 3.0)
        assert reusing.sim.frames.rendered["in_process"] == settled
    finally:
        reusing.close()
        reference.close()


def test_survey_frames_are_never_reused():
    b = _backend(idle=IDLE_S)
    try:
        _run([b], 3.0)
        b.cameras.idle(None)  # a survey (or a watch's look): every frame at the configured rate
        before = dict(b.sim.frames.rendered)
        color, depth = _run([b], 3.0)[0]
        assert len(color) >= 10 and len(depth) >= 2
        assert b.sim.frames.rendered["reused"] == before["reused"]
        assert b.sim.frames.rendered["in_process"] - before["in_process"] >= len(color) + len(depth)
        assert not any(np.array_equal(a.image, c.image) for a, c in zip(color, color[1:]))
        b.cameras.idle(IDLE_S)  # landed again: the first idle frame of each kind renders, not a survey frame's again
        before = dict(b.sim.frames.rendered)
        _run([b], 0.6)
        assert b.sim.frames.rendered["in_process"] - before["in_process"] == 2
        assert b.sim.frames.rendered["reused"] == before["reused"]
    finally:
        b.close()
