"""A SceneView on a real viser server whose line nodes are recorded as they are added: what the
scene tests (tests/test_scene_*.py) check of what a browser would be sent."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import viser

from app.sim.scenario import load_scenario
from app.viz.scene import SceneView


@contextmanager
def recording_lines(record: Callable[[str, object], None]) -> Iterator[SceneView]:
    """`full_two_ugvs`'s SceneView on a loopback viser server; `record(name, points)` hears every
    `add_line_segments` before it goes to the server. The server stops at the end."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    add = server.scene.add_line_segments

    def spy(name, points, **kw):
        record(name, points)
        return add(name, points, **kw)

    server.scene.add_line_segments = spy
    try:
        yield SceneView(server, load_scenario("full_two_ugvs").site())
    finally:
        server.stop()
