"""One clock, seeded: the same scenario and seed give the same data; streams are independent."""

import numpy as np
import pytest

from app.config import Config
from app.sim.engine import Simulation
from app.sim.scenario import load_scenario
from pipeline.frames import pose2d

# small images keep this fast; the rendering path is the same
SMALL = Config().with_changes({"camera": {"color_width": 320, "color_height": 180,
                                          "depth_width": 212, "depth_height": 120}})


def _run(seed: int, ticks: int = 200, *, color: bool = True, config: Config = SMALL) -> dict:
    sim = Simulation(config, load_scenario("map_init_three"), seed=seed)
    sim.cmd_vel("robot_1", 0.15, 0.3)
    sim.cmd_vel("robot_3", -0.1, -1.0)
    rec = {"color": [], "depth": [], "scans": [], "odom": [], "delivered": []}
    for k in range(ticks):
        t = (k + 1) * sim.tick_s
        out = sim.step(pose2d(0.6 + 0.1 * t, 0.6, 0.1, z=1.25), color=color)
        rec["color"] += [f.image for f in out.color]
        rec["depth"] += [f.depth for f in out.depth]
        rec["delivered"] += [(f.index, f.stamp_s, f.delivered_s) for f in out.color + out.depth]
        rec["scans"] += [s.ranges for s in out.scans.values()]
        rec["odom"] += [o.T_odom_base for o in out.odometry.values()]
    rec["truth"] = sim.truth()
    return rec


def test_same_seed_same_data():
    a, b = _run(4), _run(4)
    assert len(a["color"]) > 0 and len(a["depth"]) > 0 and len(a["scans"]) > 0
    for key in ("color", "depth", "scans", "odom"):
        assert len(a[key]) == len(b[key])
        for x, y in zip(a[key], b[key]):
            np.testing.assert_array_equal(x, y)
    assert a["delivered"] == b["delivered"] and a["truth"] == b["truth"]


def test_other_seed_other_noise():
    a, b = _run(4), _run(5)
    assert not np.array_equal(a["depth"][0], b["depth"][0])


def test_skipping_colour_frames_changes_no_other_stream():
    a, b = _run(4), _run(4, color=False)
    assert not b["color"]
    for key in ("depth", "scans", "odom"):
        for x, y in zip(a[key], b[key]):
            np.testing.assert_array_equal(x, y)


def test_sensors_fire_at_their_rates_on_integer_ticks():
    cfg = SMALL.with_changes({"sim.camera": {"color_rate_hz": 30.0, "depth_rate_hz": 15.0},
                              "sim.ugv": {"lidar_rate_hz": 5.0, "odom_rate_hz": 30.0}})
    sim = Simulation(cfg, load_scenario("map_init_three"), seed=1)
    sim.enable("color", False)
    counts = {"lidar": 0, "odom": 0, "depth_captured": 0}
    stamps = []
    ticks = round(2.0 / sim.tick_s)
    for _ in range(ticks):
        out = sim.step(pose2d(1.0, 1.0, 0.0, z=1.25), depth=False)
        counts["lidar"] += bool(out.scans)
        counts["odom"] += bool(out.odometry)
        counts["depth_captured"] += out.skipped.count("depth")
        if out.scans:
            stamps.append(out.t_s)
    assert sim.t_s == pytest.approx(2.0, abs=1e-12)
    # frame 0 at the first tick, then one every 1/rate up to and including t = 2 s
    assert counts == {"lidar": 11, "odom": 61, "depth_captured": 31}
    np.testing.assert_allclose(np.diff(stamps), 0.2, atol=sim.tick_s)


def test_frames_arrive_late_and_in_order():
    cfg = SMALL.with_changes({"sim.camera": {"color_latency_s": 0.25, "color_latency_jitter_s": 0.08,
                                             "color_latency_wander": 0.0}})
    sim = Simulation(cfg, load_scenario("map_init_three"), seed=2)
    sim.enable("depth", False)
    got = []
    for _ in range(round(3.0 / sim.tick_s)):
        out = sim.step(pose2d(1.0, 1.0, 0.0, z=1.25))
        for f in out.color:
            assert f.delivered_s <= out.t_s + 1e-9
            got.append((f.index, f.stamp_s, f.delivered_s))
    idx, stamp, deliv = map(np.array, zip(*got))
    assert (np.diff(idx) > 0).all() and (np.diff(deliv) >= 0).all()
    lat = deliv - stamp
    assert 0.15 < np.median(lat) < 0.35 and lat.min() >= 0
    with pytest.raises(ValueError, match="unknown sensor"):
        sim.enable("sonar", False)
