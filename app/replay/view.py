"""The 3D view of a replay: a recorded state drawn through the live view's SceneView (app/viz/scene.py).

While a replay is open the live view (app/viz/panel.py `LiveView.replay`) redraws its scene and
calls :meth:`ReplayView.draw` instead of drawing the mission: the UAV, its path, the UGVs' true
poses, their estimates and own localization, the obstacle cloud and the merged map, all as
recorded at the replay's time, under a "REPLAY" label, in the arena the recording holds (/arena:
`arena`, which the live view draws its replay scene with, so that a recording of another scenario
is never drawn over the live arena; "Back to live" redraws the live one). The estimates and the UGVs' own poses are
this module's frames (under /replay), not SceneView's: scrubbed back to before they existed, they
are hidden, where SceneView's would stay at their last place. The mission goes on underneath, and
viser's panel (with its emergency stop) stays the live mission's. Closing the replay redraws
the live scene from scratch, so nothing replayed stays behind.
"""

from __future__ import annotations

import threading

import numpy as np
from scipy.spatial.transform import Rotation

from app.replay.reader import ReplayState, arena_bounds, pose2d_of

LABEL_HEIGHT_M = 0.9  # the REPLAY label floats above the arena's far edge
# versions passed to SceneView for replayed clouds and maps: negative, so never a live one's
_UNKNOWN_MAP = -1


class ReplayView:
    """Thread-safe: web threads `show()` a state, the live view's thread `draw()`s it."""

    def __init__(self, name: str):
        self.name = name
        self._lock = threading.Lock()
        self._pending: ReplayState | None = None
        self._drawn_key = None
        self._scene = None
        self.arena: dict | None = None  # the recording's arena, known from the first state shown
        self._map_shown = False
        self._plans_cleared = False
        self._frames: dict = {}  # node name -> viser frame handle (estimates, UGVs' own poses)
        self.drawn: dict | None = None  # what the scene shows now (GET /api/replay/state reports it)

    def _frame(self, scene, node: str, add, position, yaw: float) -> str:
        """A pose frame of this module's, added once by `add(node)` (one of the SceneView's node
        makers: styled as the live scene's) and then moved; returns its node name."""
        handle = self._frames.get(node)
        if handle is None:
            handle = add(node)
            self._frames[node] = handle
        handle.position = position
        handle.wxyz = Rotation.from_euler("z", yaw).as_quat(scalar_first=True)  # viser: wxyz
        return node

    def show(self, state: ReplayState) -> None:
        with self._lock:
            self._pending = state
            self.arena = state.arena

    def draw(self, scene) -> None:
        """Draw the newest state shown into `scene` (a SceneView), if it is not drawn yet."""
        with self._lock:
            state = self._pending
        if state is None:
            return
        if scene is not self._scene:  # a new scene (the live view redrew it): nothing of ours in it yet
            self._scene, self._map_shown, self._plans_cleared, self._frames = scene, False, False, {}
            self._drawn_key = None
        key = (state.t, tuple(sorted(state.versions.items())))
        if key == self._drawn_key:
            return
        T_uav = state.transforms.get("uav/base_link")
        if T_uav is not None:
            scene.update_uav(T_uav)
        path = np.asarray(state.uav_path, float).reshape(-1, 3)
        if len(path) < 2:  # SceneView keeps its last path for fewer than 2 points: a point instead
            start = path[-1] if len(path) else (*scene.site.uav_start, 0.05) if T_uav is None else T_uav[:3, 3]
            path = np.array([start, start], float)
        scene.update_uav_path(path)
        ugvs, shown = {}, set()
        for frame, T in state.transforms.items():
            name, _, kind = frame.partition("/")
            if name == "uav" or kind not in ("ground_truth", "base_link"):
                continue
            x, y, yaw = pose2d_of(T)
            if kind == "ground_truth":
                if scene.ghosts is not None:  # the simulator's body, translucent, labelled truth
                    scene.update_ugv_truth(name, x, y, yaw)
                else:  # a console on real robots replaying a simulated mission: a frame labelled truth
                    shown.add(self._frame(scene, f"/replay/ugv_truth/{name}", lambda n: scene.add_truth_node(n, name),
                                          (x, y, 0.0), yaw))
            else:  # its own localization during the exploration
                shown.add(self._frame(scene, f"/replay/ugv_live/{name}", lambda n: scene.add_live_node(n, name)[0],
                                      (x, y, scene.LIVE_Z_M), yaw))
            ugvs.setdefault(name, {})[kind] = [round(x, 3), round(y, 3)]
        for topic, T in state.poses.items():
            name = topic.strip("/").split("/")[0]
            x, y, yaw = pose2d_of(T)  # the UAV's estimate of its initial pose
            shown.add(self._frame(scene, f"/replay/ugv_estimate/{name}", lambda n: scene.add_start_node(n, name),
                                  (x, y, scene.START_Z_M), yaw))
            ugvs.setdefault(name, {})["estimate"] = [round(x, 3), round(y, 3)]
        for node, handle in self._frames.items():
            handle.visible = node in shown  # not recorded yet at this time: not shown
        scene.update_obstacle_cloud(np.asarray(state.obstacles, np.float32).reshape(-1, 3),
                                    -2 - state.versions.get("/obstacles", -1))
        if state.grid is not None:
            grid, data = state.grid
            scene.update_map(grid, data, -2 - state.versions["/map"])
            self._map_shown = True
        elif self._map_shown:  # scrubbed back to before the map existed: all of it unknown again
            grid, data = self._last_grid
            scene.update_map(grid, np.full(data.shape, -1, np.int8), _UNKNOWN_MAP)
        if state.grid is not None:
            self._last_grid = state.grid
        if not self._plans_cleared:  # the plans are not recorded: none shown rather than live ones
            scene.update_plans(np.zeros((0, 2)), {}, _UNKNOWN_MAP)
            self._plans_cleared = True
        sx, sy = scene.area
        # a label node re-added under the same name replaces the previous one (viser)
        scene.server.scene.add_label("/replay_label", f"REPLAY {self.name}  t = {state.t:.1f} s",
                                     position=(sx / 2, sy, LABEL_HEIGHT_M))
        self._drawn_key = key
        self.drawn = {"t": round(state.t, 3), "uav": None if T_uav is None else [round(float(v), 3) for v in T_uav[:3, 3]],
                      "uav_path_points": int(len(state.uav_path)), "obstacle_points": int(len(state.obstacles)),
                      "map": None if state.grid is None else {
                          "known_cells": int((state.grid[1] >= 0).sum()), "cells": int(state.grid[1].size)},
                      "ugvs": ugvs, "frames_shown": sorted(shown), "site": scene.site.name,
                      "arena": {"recorded": scene.arena is not None, "area": [round(float(v), 3) for v in scene.area],
                                "bounds": arena_bounds(scene.arena)}}

