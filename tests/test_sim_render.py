"""Camera frames rendered in worker processes (app/sim/render.py): the same frames, bit for bit,
as rendered in process, delivered at the same simulated times; workers end with their cameras,
their owner, or their owner's process."""

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from app.config import Config, load_config
from app.sim.engine import Simulation
from app.sim.scenario import load_scenario
from app.sweep.task import run_scenario
from pipeline.frames import pose2d

ROOT = Path(__file__).resolve().parent.parent
# small images keep this fast; every frame falling due is rendered, so workers stay busy
SMALL = Config().with_changes({"camera": {"color_width": 320, "color_height": 180,
                                          "depth_width": 212, "depth_height": 120},
                               "sim.camera": {"color_latency_wander": 0.0}})


def _wait_ready(sim: Simulation, timeout_s: float = 60.0) -> None:
    t0 = time.monotonic()
    while not sim.frames.ready():
        assert time.monotonic() - t0 < timeout_s, "no render worker came up"
        time.sleep(0.05)


def _frames(workers: int, ticks: int = 150) -> tuple[dict, dict]:
    sim = Simulation(SMALL.with_changes({"sim.camera": {"render_workers": workers}}),
                     load_scenario("map_init_three"), seed=4)
    try:
        sim.cmd_vel("robot_1", 0.15, 0.3)  # a robot moving under the camera: its pose goes with each job
        sim.cmd_vel("robot_3", -0.1, -1.0)
        if workers:
            _wait_ready(sim)
        rec: dict[str, list] = {"color": [], "depth": [], "delivered": []}
        for k in range(ticks):
            t = (k + 1) * sim.tick_s
            out = sim.step(pose2d(0.6 + 0.1 * t, 0.6 + 0.05 * t, 0.1 + t, z=1.25))
            rec["color"] += [f.image for f in out.color]
            rec["depth"] += [f.depth for f in out.depth]
            rec["delivered"] += [(f.index, f.stamp_s, f.delivered_s, f.truth_T_map_uav.tobytes())
                                 for f in out.color + out.depth]
        return rec, dict(sim.frames.rendered)
    finally:
        sim.close()


def test_workers_render_the_same_frames_at_the_same_times():
    inline, counts0 = _frames(0)
    assert counts0["in_workers"] == 0 and len(inline["color"]) > 20 and len(inline["depth"]) > 20
    for workers in (1, 2):
        got, counts = _frames(workers)
        assert counts["in_workers"] >= 5, counts  # the others rendered in process while the workers were busy
        assert got["delivered"] == inline["delivered"]
        for key in ("color", "depth"):
            assert len(got[key]) == len(inline[key])
            for a, b in zip(got[key], inline[key]):
                assert a.dtype == b.dtype and a.shape == b.shape
                np.testing.assert_array_equal(a, b)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone but for its parent's wait
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split(")")[-1].split()[0] != "Z"


def _gone(pids, timeout_s: float = 10.0) -> bool:
    t0 = time.monotonic()
    while any(_alive(p) for p in pids):
        if time.monotonic() - t0 > timeout_s:
            return False
        time.sleep(0.05)
    return True


def test_workers_end_when_the_cameras_stop_and_when_closed():
    sim = Simulation(SMALL.with_changes({"sim.camera": {"render_workers": 2}}), load_scenario("map_init_three"),
                     seed=1)
    try:
        _wait_ready(sim)
        pids = [p.pid for p in sim.frames._pool._procs]
        for _ in range(30):
            sim.step(pose2d(1.0, 1.0, 0.0, z=1.25))
        sim.enable("color", False)
        assert sim.frames._pool is not None  # the depth camera still streams
        sim.enable("depth", False)
        assert sim.frames._pool is None and _gone(pids)
        delivered = 0
        for _ in range(100):  # what was in flight is still delivered on time
            delivered += len(sim.step(pose2d(1.0, 1.0, 0.0, z=1.25)).color)
        assert delivered > 0
        sim.enable("color", True)
        _wait_ready(sim)
        pids = [p.pid for p in sim.frames._pool._procs]
    finally:
        sim.close()
    assert _gone(pids)


def test_a_killed_owner_leaves_no_worker_behind():
    script = textwrap.dedent("""
        import time
        from app.config import Config
        from app.sim.engine import Simulation
        from app.sim.scenario import load_scenario
        from pipeline.frames import pose2d
        sim = Simulation(Config().with_changes({"sim.camera": {"render_workers": 2}}),
                         load_scenario("localization_single"))
        while not sim.frames.ready():
            time.sleep(0.05)
        print(" ".join(str(p.pid) for p in sim.frames._pool._procs), flush=True)
        while True:
            sim.step(pose2d(1.0, 1.0, 0.0, z=1.25))
    """)
    owner = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(p) for p in owner.stdout.readline().split()]
        assert len(pids) == 2 and all(_alive(p) for p in pids)
    finally:
        owner.kill()  # SIGKILL: no finaliser, no atexit
        owner.wait()
    assert _gone(pids)


@pytest.mark.slow
def test_a_mission_reports_the_same_with_and_without_workers():
    scenario = load_scenario("localization_single")
    reports = []
    for workers in (0, 1):
        config = load_config(None, scenario.site().config_overrides()
                             + ["mission.explore=false", f"sim.camera.render_workers={workers}"])
        r = run_scenario(config, scenario, seed=3)
        for key in ("timing", "wall_time_s", "real_time_factor", "config"):  # wall time, and the setting itself
            r.pop(key)
        reports.append(json.dumps(r, sort_keys=True, default=str))
    assert reports[0] == reports[1]


FRAME_DIGESTS = textwrap.dedent("""
    import hashlib, sys
    import app.sim.render as render
    if sys.argv[1] == "untuned":
        render.keep_image_memory = lambda: False  # glibc maps and unmaps every image, as before issue 23
    from app.config import Config
    from app.sim.engine import Simulation
    from app.sim.scenario import load_scenario
    from pipeline.frames import pose2d
    sim = Simulation(Config(), load_scenario("map_init_three"), seed=5)
    sim.cmd_vel("robot_1", 0.15, 0.3)
    digest, n = hashlib.sha256(), 0
    for k in range(120):
        out = sim.step(pose2d(0.6 + 0.01 * k, 0.6 + 0.005 * k, 0.1 + 0.01 * k, z=1.25))
        for f in out.color:
            digest.update(f.image.tobytes())
        for f in out.depth:
            digest.update(f.depth.tobytes())
        n += len(out.color) + len(out.depth)
    print(n, digest.hexdigest())
""")


def test_frames_do_not_depend_on_how_memory_is_reused():
    """keep_image_memory hands a frame's temporaries memory that earlier frames wrote (fresh pages
    are zeros): a render reading memory it did not write would differ, and the reports with it."""
    digests = {}
    for mode in ("tuned", "untuned"):
        out = subprocess.run([sys.executable, "-c", FRAME_DIGESTS, mode], cwd=ROOT, capture_output=True, text=True,
                             env={**os.environ, "PYTHONPATH": str(ROOT)}, check=True)
        n, digests[mode] = out.stdout.split()[-2:]
        assert int(n) >= 20, out.stdout
    assert digests["tuned"] == digests["untuned"]
