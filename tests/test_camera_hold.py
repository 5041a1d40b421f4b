"""The 3D view's camera fit holds against the viser client's own reports, and yields to the operator.

The viser client reports its camera back on its own schedule: a report it made before it applied
the server's fit, and its reset of the camera to the initial one whenever the scene's up direction
is set (SceneView does on every new scene; the per-client fit and that reset come over two
unordered message streams), both reach the server after the fit. A report at a pose the server put
the camera in is answered with the fit again, and so is a view that changed shape with the camera
still at its fit; a pose the operator chose is kept.
No browser: a stand-in client reports poses straight into LiveView's camera callback.
"""

from __future__ import annotations

import contextlib

import numpy as np
import viser.transforms as vtf

from tests.console_server import FAST, ConsoleServer


class FakeCamera:
    """viser's CameraHandle as LiveView uses it: setting the position moves look_at along (viser's rule)."""

    def __init__(self, client, *, fov: float, aspect: float):
        self.client, self.fov, self.aspect = client, fov, aspect
        self._position, self._look_at = np.array([3.0, 3.0, 3.0]), np.zeros(3)
        self.up_direction = np.array([0.0, 0.0, 1.0])
        self.sent: list[tuple[str, np.ndarray]] = []
        self.forward: np.ndarray | None = None  # the camera's view direction when not towards look_at

    @property
    def wxyz(self):
        """OpenCV camera axes (+z forward) looking along `forward`, else at look_at."""
        z = self.forward if self.forward is not None else self._look_at - self._position
        z = z / np.linalg.norm(z)
        x = np.cross(z, (0.0, 0.0, 1.0))
        x /= np.linalg.norm(x)
        return vtf.SO3.from_matrix(np.stack([x, np.cross(z, x), z], axis=1)).wxyz

    @property
    def position(self):
        return self._position

    @position.setter
    def position(self, value):
        value = np.asarray(value, float)
        self._look_at = self._look_at + (value - self._position)
        self._position = value
        self.sent.append(("position", value))

    @property
    def look_at(self):
        return self._look_at

    @look_at.setter
    def look_at(self, value):
        self._look_at = np.asarray(value, float)
        self.sent.append(("look_at", self._look_at))

    def report(self, position, look_at) -> None:
        """The client says where its camera is (the server's copy then is that)."""
        self._position, self._look_at = np.asarray(position, float), np.asarray(look_at, float)


class FakeClient:
    client_id = 10_000

    def __init__(self, *, fov: float, aspect: float):
        self.camera = FakeCamera(self, fov=fov, aspect=aspect)

    def atomic(self):
        return contextlib.nullcontext()


def _report(live, client, position, look_at) -> int:
    """One camera report; returns how many camera messages the server sent in answer."""
    before = len(client.camera.sent)
    client.camera.report(position, look_at)
    live._on_camera(client.camera)
    return len(client.camera.sent) - before


def test_the_fit_survives_stale_reports_and_the_scene_reset_but_not_the_operator():
    with ConsoleServer(overrides=FAST, view=True) as c:
        live = c.app.state.live
        live.step()
        initial = live.server.initial_camera
        client = FakeClient(fov=initial.fov, aspect=1.9)  # wider than the initial camera's assumption
        default = (np.array([3.0, 3.0, 3.0]), np.zeros(3))

        # its first report: fitted to its own aspect
        assert _report(live, client, *default) > 0
        target = (client.camera.position.copy(), client.camera.look_at.copy())
        assert np.allclose(target[1], (2.0, 1.5, 0.0))  # full_two_ugvs: 4x3 m
        assert not np.allclose(target[0], initial.position)  # not the initial camera's pose
        assert _report(live, client, *target) == 0  # applied: nothing more to send

        # a report it made before it applied the fit, then its reset to the initial camera: fitted again
        assert _report(live, client, *default) > 0
        assert _report(live, client, *target) == 0
        assert _report(live, client, initial.position, initial.look_at) > 0
        assert np.allclose(client.camera.position, target[0]) and np.allclose(client.camera.look_at, target[1])
        assert _report(live, client, *target) == 0

        # its view changes shape (the side panel shown) while the camera is where it was fitted: fitted again
        client.camera.aspect = 1.2
        assert _report(live, client, *target) > 0
        narrower = (client.camera.position.copy(), client.camera.look_at.copy())
        assert np.linalg.norm(narrower[0] - narrower[1]) > np.linalg.norm(target[0] - target[1])  # farther
        assert _report(live, client, *narrower) == 0
        target = narrower

        # a report made mid-move (its look_at ahead of a camera still looking the old way): ignored
        client.camera.forward = np.array([0.0, 1.0, 0.0])
        assert _report(live, client, target[0] + 0.3, target[1]) == 0
        client.camera.forward = None
        assert _report(live, client, initial.position, initial.look_at) > 0  # still held
        assert _report(live, client, *target) == 0

        # the operator orbits: theirs, even when the view later passes a pose the server had set
        orbit = (target[0] + np.array([1.0, -0.5, 0.3]), target[1])
        assert _report(live, client, *orbit) == 0
        assert _report(live, client, initial.position, initial.look_at) == 0
        assert _report(live, client, *orbit) == 0
        client.camera.aspect = 1.9
        assert _report(live, client, *orbit) == 0  # nor refitted when its view changes shape

        # a new arena: fitted again on its next report, and held again
        c.console.load_scenario("rooms_three_ugvs")
        live.step()
        assert np.allclose(initial.look_at, (4.0, 3.0, 0.0))
        assert _report(live, client, *orbit) > 0
        assert np.allclose(client.camera.look_at, (4.0, 3.0, 0.0))
        target = (client.camera.position.copy(), client.camera.look_at.copy())
        assert _report(live, client, initial.position, initial.look_at) > 0
        assert np.allclose(client.camera.position, target[0])
