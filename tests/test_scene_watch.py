"""app/viz/scene.py: the watch's uncertainty ellipses and its line from the UAV to its target, on a
real viser server (what a browser draws of them: tests/test_browser_watch.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.viz.scene import LIVE_Z_M, UNCERTAINTY_RGB, WATCH_RGB
from pipeline.frames import pose2d
from tests.scene_server import recording_lines


@pytest.fixture
def scene():
    added = []  # the names of every line node added
    with recording_lines(lambda name, points: added.append(name)) as view:
        yield view, added


def _belief(x, y, sx, sy):
    return (x, y, 0.0, np.diag([sx ** 2, sy ** 2, 1e-4]))


def test_each_ellipse_is_two_sigma_at_the_robots_top_and_updated_in_place(scene):
    view, added = scene
    view.update_uav(pose2d(1.0, 1.0, 0.3))
    view.update_watch({"robot_1": _belief(1.0, 0.5, 0.04, 0.02), "robot_2": _belief(3.0, 2.0, 0.03, 0.03)}, None)
    assert sorted(added) == ["/uncertainty/robot_1", "/uncertainty/robot_2"]
    h = view._ellipses["robot_1"][0]
    ring = h.points[:, 0].astype(float) + h.position  # a ring about its node, placed at the belief
    assert np.allclose(h.points[:, :, 2], 0.0) and h.position == pytest.approx((1.0, 0.5, LIVE_Z_M))
    r = np.linalg.norm(ring[:, :2] - (1.0, 0.5), axis=1)
    assert (r.max(), r.min()) == (pytest.approx(0.08, abs=1e-4), pytest.approx(0.04, abs=1e-3))
    assert tuple(h.colors.reshape(-1)) == UNCERTAINTY_RGB
    # the belief grows and the watch takes robot_1 as its target: the same nodes, moved and recoloured
    view.update_watch({"robot_1": _belief(1.1, 0.5, 0.06, 0.02), "robot_2": _belief(3.0, 2.0, 0.03, 0.03)}, "robot_1")
    assert added.count("/uncertainty/robot_1") == 1 and view._ellipses["robot_1"][0] is h
    assert h.position == pytest.approx((1.1, 0.5, LIVE_Z_M))
    assert np.abs(h.points[:, 0, :2].astype(float)).max() == pytest.approx(0.12, abs=1e-4)
    assert tuple(h.colors.reshape(-1)) == WATCH_RGB
    # a UGV gone from the beliefs (another mission) loses its ellipse
    view.update_watch({"robot_2": _belief(3.0, 2.0, 0.03, 0.03)}, None)
    assert set(view._ellipses) == {"robot_2"}


def test_the_line_hangs_from_the_uav_down_to_its_targets_belief(scene):
    view, added = scene
    T = pose2d(2.0, 1.5, math.radians(30), 1.25)
    view.update_uav(T)
    beliefs = {"robot_1": _belief(2.2, 1.4, 0.04, 0.04)}
    view.update_watch(beliefs, "robot_1")
    line = view._watch_line[0]
    assert line.name == "/uav/watch_target"  # the UAV's child: its top is the UAV wherever the client draws it
    top, bottom = (np.asarray(line.points[0], float) @ T[:3, :3].T) + T[:3, 3]
    assert top == pytest.approx(T[:3, 3], abs=1e-6) and bottom == pytest.approx((2.2, 1.4, LIVE_Z_M), abs=1e-5)
    T[0, 3] = 2.1  # the UAV moves on: the same node, its end still on the target
    view.update_uav(T)
    view.update_watch(beliefs, "robot_1")
    assert view._watch_line[0] is line and added.count("/uav/watch_target") == 1
    _, bottom = (np.asarray(line.points[0], float) @ T[:3, :3].T) + T[:3, 3]
    assert bottom == pytest.approx((2.2, 1.4, LIVE_Z_M), abs=1e-5)
    view.update_watch(beliefs, None)  # no target: no line
    assert view._watch_line is None
