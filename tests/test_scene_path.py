"""app/viz/scene.py: the UAV's flown path drawn in chunks, on a real viser server."""

from __future__ import annotations

import numpy as np
import pytest

from app.viz.scene import PATH_CHUNK, SceneView
from tests.scene_server import recording_lines


@pytest.fixture
def scene():
    sent = []  # the segments of every line node sent
    with recording_lines(lambda name, points: sent.append((name, np.asarray(points)))) as view:
        yield view, sent


def _drawn(view: SceneView) -> np.ndarray:
    return np.concatenate([np.stack([p[:-1], p[1:]], axis=1) for p, _ in view._path_chunks])


def test_a_growing_path_resends_only_its_last_chunk_and_a_new_one_is_redrawn(scene):
    view, sent = scene
    flown = np.cumsum(np.random.default_rng(1).normal(0, 0.1, (3 * PATH_CHUNK + 40, 3)), axis=0).astype(np.float32)
    view.update_uav_path(flown[:2 * PATH_CHUNK + 10])
    assert [len(s) for _, s in sent] == [PATH_CHUNK, PATH_CHUNK, 9]
    sent.clear()
    view.update_uav_path(flown[:2 * PATH_CHUNK + 10])
    assert sent == []  # unchanged: nothing sent
    for n in range(2 * PATH_CHUNK + 11, len(flown) + 1):
        view.update_uav_path(flown[:n])
    assert max(len(s) for _, s in sent) <= PATH_CHUNK  # never the whole path again
    np.testing.assert_array_equal(_drawn(view), np.stack([flown[:-1], flown[1:]], axis=1))

    other = flown[: PATH_CHUNK + 5] + 1.0  # another mission (or a replay's seek): no stale segment stays
    view.update_uav_path(other)
    np.testing.assert_array_equal(_drawn(view), np.stack([other[:-1], other[1:]], axis=1))
    assert len(view._path_chunks) == 2
    view.update_uav_path(other[:1])
    assert view._path_chunks == []
