"""The 3D view's robots and arena on a real console's viser server (issue 22, points 6 and 10):
each UGV's current estimate labelled and moving, its start estimate apart and still, the truth
ghosts labelled as such; a replay of another scenario's recording draws that recording's arena,
and "Back to live" the live one again. The scene's nodes are read from viser's server-side scene."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from app.export.mcap_sink import write_mcap
from app.export.sampler import Recorder
from app.viz.scene import STATE_ESTIMATE, STATE_LOCATED
from tests.console_server import FAST, ConsoleServer, wait_for

SCENARIO = "holes"  # a short survey, then a short exploration
OTHER_AREA = (8.0, 6.0)  # the recorded mission's arena, not the live one's
pytestmark = pytest.mark.slow  # a survey and an exploration on a real console


def _nodes(c) -> dict:
    return c.app.state.live.server.scene._handle_from_node_name


def _xy(handle) -> np.ndarray:
    return np.asarray(handle.position, float)[:2]


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    with ConsoleServer(scenario=SCENARIO, overrides=FAST, view=True) as c:
        yield c


def test_the_live_node_follows_the_estimate_and_the_start_node_stays(console):
    c = console
    live = c.app.state.live
    assert c.http.post("/api/survey", json={}).status_code == 200
    wait_for(lambda: c.status()["phase"] in ("map_initialised", "failed", "aborted"), timeout_s=300,
             what="the survey to end")
    assert c.status()["phase"] == "map_initialised"
    starts = c.console.snapshot(c.console.mission)["ugv_estimate"]
    assert starts, "the survey located no UGV"

    def drawn_at_the_fix() -> bool:
        """Before the exploration the current pose is the UAV's fix, labelled so (the view draws
        the newest snapshot on its own clock: this waits for it, it does not race it)."""
        fixes = c.console.snapshot(c.console.mission)["ugv_estimate"]
        nodes = _nodes(c)
        return all(live.scene.live_label(n) == f"{n} ({STATE_LOCATED})" and f"/ugv_live/{n}" in nodes
                   and np.allclose(_xy(nodes[f"/ugv_live/{n}"]), fixes[n][:2], atol=1e-6) for n in fixes)

    wait_for(drawn_at_the_fix, timeout_s=30, what="the located robots' labelled nodes at the UAV's fixes")
    starts = c.console.snapshot(c.console.mission)["ugv_estimate"]
    nodes = _nodes(c)
    for name in starts:
        assert f"/ugv_live/{name}/label" in nodes and f"/ugv_estimate/{name}/label" in nodes
        assert nodes[f"/ugv_estimate/{name}/label"].text == f"{name} start"
        assert nodes[f"/ugv_live/{name}"].axes_length > nodes[f"/ugv_estimate/{name}"].axes_length  # start: smaller
        # in simulation the truth is there too, translucent and labelled truth
        truth = wait_for(lambda: nodes.get(f"/ugv/{name}/truth"), timeout_s=30, what=f"{name}'s ghost")
        assert truth.opacity < 1.0 and "truth" in nodes[f"/ugv/{name}/truth/label"].text

    assert c.http.post("/api/explore", json={}).status_code == 200

    def moved() -> str | None:
        """A robot whose labelled live node drew away from its start (and the node drawn where its estimate is)."""
        snap = c.console.snapshot(c.console.mission)
        for name, (x, y, _) in (snap.get("ugv_pose_estimate_live") or {}).items():
            node = _nodes(c).get(f"/ugv_live/{name}")
            if node is None or live.scene.live_label(name) != f"{name} ({STATE_ESTIMATE})":
                continue
            if math.dist(_xy(node), starts[name][:2]) > 0.1:
                return name
        return None

    name = wait_for(moved, timeout_s=300, what="a robot's labelled live node to move off its start")
    nodes = _nodes(c)
    assert nodes[f"/ugv_live/{name}/label"].text == f"{name} ({STATE_ESTIMATE})"
    # the live node comes to where the estimate is: it trails it by what the robot moves between two
    # view frames, which depends on the machine's load, so this waits for it (at the latest the
    # robots stop when the exploration ends) instead of bounding the lag

    def drawn_at_estimate() -> bool:
        est = c.console.snapshot(c.console.mission)["ugv_pose_estimate_live"][name]
        return math.dist(_xy(_nodes(c)[f"/ugv_live/{name}"]), est[:2]) < 0.05

    wait_for(drawn_at_estimate, timeout_s=300, what=f"{name}'s live node drawn at its estimate")
    for n, (x, y, _) in starts.items():  # the start nodes stay where the UAV located the robots
        np.testing.assert_allclose(_xy(nodes[f"/ugv_estimate/{n}"]), (x, y), atol=1e-6)


def _other_recording(path) -> None:
    """A short recording of another scenario's mission (its arena 8 x 6 m), written as the console writes one."""
    rec = Recorder()
    for k in range(5):
        t = float(k)
        rec.arena(t, "/arena", "map", OTHER_AREA)
        T = np.eye(4)
        T[:3, 3] = (1.0 + k, 5.0, 1.0)
        rec.transform(t, "map", "uav/base_link", T)
        U = np.eye(4)
        U[:3, 3] = (6.0, 1.0 + 0.2 * k, 0.0)
        rec.transform(t, "map", "rover_9/ground_truth", U)
        S = np.eye(4)
        S[:3, 3] = (6.0, 1.0, 0.0)
        rec.pose(t, "/rover_9/initial_pose", "map", S, version=0)
    with open(path, "wb") as f:
        write_mcap(f, rec.samples(), metadata={"scenario": "another"})


def _floor(c):
    """(x, y) [m] the scene's grid covers (it is 1 m larger than the arena drawn)."""
    node = _nodes(c).get("/grid")
    return None if node is None else (round(node.width - 1.0, 3), round(node.height - 1.0, 3))


def test_a_replay_of_another_scenario_draws_its_arena_and_back_to_live_the_live_one(console):
    c = console
    live = c.app.state.live
    live_area = tuple(c.console.mission.site.area)
    assert live_area != OTHER_AREA
    wait_for(lambda: _floor(c) == tuple(round(v, 3) for v in live_area), timeout_s=30, what="the live arena")
    walls = [n for n in _nodes(c) if n.startswith("/arena/walls/")]
    assert walls, "the simulator's walls are drawn live"

    name = "20240101T000000Z-another-abcd.mcap"
    _other_recording(Path(c.console.records.dir) / name)
    r = c.http.post("/api/replay/open", json={"name": name})
    assert r.status_code == 200, r.text

    def drawn():
        view = c.http.get("/api/replay/state", params={"t": 4.0}).json()["view"]
        return view if view and view["arena"]["recorded"] else None

    view = wait_for(drawn, timeout_s=60, what="the replay drawn in the recorded arena")
    assert view["arena"]["area"] == list(OTHER_AREA)
    nodes = _nodes(c)
    assert not [n for n in nodes if n.startswith("/arena/walls/")], "the live arena's walls stay drawn"
    assert any(n.startswith("/arena/recorded/") for n in nodes)
    assert _floor(c) == OTHER_AREA  # the grid and floor are the recording's
    assert live.scene.area == OTHER_AREA
    # the recording's robot, which the live site does not have, is drawn: its start and its truth
    assert "/replay/ugv_estimate/rover_9" in view["frames_shown"]
    assert "/ugv/rover_9/truth" in nodes

    assert c.http.post("/api/replay/close", json={}).json() == {"detail": "replay closed"}
    wait_for(lambda: _floor(c) == tuple(round(v, 3) for v in live_area) and live.scene.arena is None,
             timeout_s=30, what="the live arena back")
    nodes = _nodes(c)
    assert [n for n in nodes if n.startswith("/arena/walls/")] and not any(n.startswith("/arena/recorded/") for n in nodes)
