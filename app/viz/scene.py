"""The viser 3D scene: the arena, UGVs (true pose as a ghost, estimate solid), the UAV, obstacles.

Only this module touches viser. Nodes are added once and then moved through their handles;
clouds and maps are resent only when they changed (STYLE: never re-add a node every frame).
"""

from __future__ import annotations

import logging
import math

import numpy as np
import viser

from app.sim.scenario import MARKER_OFFSET_M, UGV_HEIGHT_M, Scenario
from app.sim.world import WALL_THICKNESS_M, ugv_mesh
from pipeline.frames import GridMap

log = logging.getLogger(__name__)

FLOOR_RGB = (205, 205, 200)
WALL_RGB = (120, 120, 130)
OBSTACLE_RGB = (235, 235, 240)
HOLE_RGB = (40, 30, 30)
UGV_RGB = (50, 60, 70)
OBSTACLE_CLOUD_RGB = (30, 200, 60)
UAV_RGB = (220, 120, 30)
FRONTIER_RGB = (40, 110, 230)
PLAN_RGB = (200, 40, 160)


def _wxyz_yaw(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


class SceneView:
    """Owns the viser scene for one scenario; `update_*` methods move or refresh the nodes."""

    def __init__(self, server: viser.ViserServer, scenario: Scenario, *, marker_textures: dict[int, np.ndarray] | None = None):
        self.server = server
        self.scenario = scenario
        self._marker_textures = marker_textures or {}
        self._ugv = {}
        self._ghost = {}
        self._labels = {}
        self._cloud = None
        self._cloud_version = -1
        self._map = None
        self._map_version = -1
        self._uav = None
        self._live = {}
        self._plans = []
        self._plans_key = None
        self._path = None
        self._path_len = 0
        self.draw_static()

    # --- static scene --------------------------------------------------------------------------

    def draw_static(self) -> None:
        scene = self.server.scene
        scene.reset()
        s = self.scenario
        sx, sy = s.arena.size
        scene.set_up_direction("+z")
        scene.add_grid("/grid", width=sx + 1, height=sy + 1, position=(sx / 2, sy / 2, -0.002),
                       cell_size=0.5, section_size=1.0, plane="xy")
        scene.add_box("/arena/floor", dimensions=(sx, sy, 0.002), color=FLOOR_RGB, position=(sx / 2, sy / 2, -0.001))
        h = s.arena.wall_height
        perimeter = [((0, 0), (sx, 0)), ((sx, 0), (sx, sy)), ((sx, sy), (0, sy)), ((0, sy), (0, 0))]
        for i, (p, q) in enumerate(perimeter + list(s.arena.walls)):
            L = math.dist(p, q)
            yaw = math.atan2(q[1] - p[1], q[0] - p[0])
            scene.add_box(f"/arena/walls/{i}", dimensions=(L + WALL_THICKNESS_M, WALL_THICKNESS_M, h),
                          color=WALL_RGB, opacity=0.6, position=((p[0] + q[0]) / 2, (p[1] + q[1]) / 2, h / 2),
                          wxyz=_wxyz_yaw(yaw))
        for i, o in enumerate(s.obstacles):
            yaw = math.radians(o.yaw_deg)
            if o.kind == "hole":
                scene.add_box(f"/arena/obstacles/{i}", dimensions=(o.size[0], o.size[1], 0.004), color=HOLE_RGB,
                              position=(o.center[0], o.center[1], 0.001), wxyz=_wxyz_yaw(yaw))
            elif o.kind == "cylinder":
                scene.add_cylinder(f"/arena/obstacles/{i}", radius=o.size[0] / 2, height=o.size[2],
                                   color=OBSTACLE_RGB, position=(o.center[0], o.center[1], o.size[2] / 2))
            else:
                scene.add_box(f"/arena/obstacles/{i}", dimensions=o.size, color=OBSTACLE_RGB,
                              position=(o.center[0], o.center[1], o.size[2] / 2), wxyz=_wxyz_yaw(yaw))
        body = ugv_mesh()
        verts, faces = np.asarray(body.vertices), np.asarray(body.triangles)
        for u in s.ugvs:
            x, y, yaw = u.pose[0], u.pose[1], math.radians(u.pose[2])
            self._ghost[u.name] = scene.add_mesh_simple(
                f"/ugv/{u.name}/truth", verts, faces, color=UGV_RGB, opacity=0.35,
                position=(x, y, 0.0), wxyz=_wxyz_yaw(yaw))
            tex = self._marker_textures.get(u.marker_id)
            if tex is not None:
                scene.add_image(f"/ugv/{u.name}/truth/marker", tex, 0.10, 0.10,
                                position=(-MARKER_OFFSET_M, 0.0, UGV_HEIGHT_M + 0.005))
            self._labels[u.name] = scene.add_label(f"/ugv/{u.name}/truth/label", f"{u.name} (id {u.marker_id})",
                                                   position=(0.0, 0.0, 0.3))
        self._uav = scene.add_frame("/uav", axes_length=0.15, axes_radius=0.008, position=(*s.uav.start, 0.05))
        scene.add_box("/uav/body", dimensions=(0.25, 0.25, 0.06), color=UAV_RGB)
        for k, (dx, dy) in enumerate(((0.17, 0.17), (-0.17, 0.17), (-0.17, -0.17), (0.17, -0.17))):
            scene.add_cylinder(f"/uav/rotor{k}", radius=0.09, height=0.01, color=(60, 60, 60), opacity=0.7,
                               position=(dx, dy, 0.04))

    # --- live updates --------------------------------------------------------------------------

    def update_uav(self, T_map_uav: np.ndarray) -> None:
        self._uav.position = T_map_uav[:3, 3]
        self._uav.wxyz = _wxyz_from_matrix(T_map_uav[:3, :3])

    def update_uav_path(self, points: np.ndarray) -> None:
        """Flown path (N, 3) in map; resent only when it grew."""
        if len(points) < 2 or len(points) == self._path_len:
            return
        seg = np.stack([points[:-1], points[1:]], axis=1).astype(np.float32)
        if self._path is not None:
            self._path.remove()
        self._path = self.server.scene.add_line_segments("/uav_path", seg, colors=UAV_RGB, thickness=3.0,
                                                         thickness_units="screen")
        self._path_len = len(points)

    def update_ugv_truth(self, name: str, x: float, y: float, yaw: float) -> None:
        h = self._ghost[name]
        h.position = (x, y, 0.0)
        h.wxyz = _wxyz_yaw(yaw)

    def update_ugv_estimate(self, name: str, x: float, y: float, yaw: float) -> None:
        """The UAV's estimate of a UGV pose, drawn as a frame once it exists."""
        h = self._ugv.get(name)
        if h is None:
            h = self.server.scene.add_frame(f"/ugv_estimate/{name}", axes_length=0.2, axes_radius=0.01)
            self.server.scene.add_label(f"/ugv_estimate/{name}/label", f"{name} estimate", position=(0, 0, 0.35))
            self._ugv[name] = h
        h.position = (x, y, UGV_HEIGHT_M + 0.01)
        h.wxyz = _wxyz_yaw(yaw)

    def update_obstacle_cloud(self, points: np.ndarray, version: int) -> None:
        """The fused obstacle cloud (N, 3) in map, green; resent only when its version changed."""
        if version == self._cloud_version:
            return
        self._cloud_version = version
        if self._cloud is not None:
            self._cloud.remove()
            self._cloud = None
        if len(points):
            self._cloud = self.server.scene.add_point_cloud("/obstacles", points.astype(np.float32),
                                                            colors=OBSTACLE_CLOUD_RGB, point_size=0.012)

    def update_map(self, grid: GridMap, data: np.ndarray, version: int) -> None:
        """An occupancy grid (nav_msgs conventions) drawn as a textured plane just above the floor."""
        if version == self._map_version:
            return
        self._map_version = version
        img = np.full(data.shape + (3,), 160, np.uint8)  # unknown: grey
        img[(data >= 0) & (data <= 25)] = (250, 250, 250)  # map_saver's free and occupied thresholds
        img[data >= 65] = (20, 20, 20)
        img = np.ascontiguousarray(img[::-1])  # row 0 of an image is its top: +y is up in the map
        w, h = grid.width * grid.resolution, grid.height * grid.resolution
        centre = (grid.origin[0] + w / 2, grid.origin[1] + h / 2, 0.003)
        if self._map is None:
            self._map = self.server.scene.add_image("/merged_map", img, w, h, position=centre, format="png")
        else:
            self._map.image = img

    def update_ugv_live(self, name: str, x: float, y: float, yaw: float) -> None:
        """A UGV's own pose estimate during exploration (UAV initial pose + odometry + scan matching)."""
        h = self._live.get(name)
        if h is None:
            h = self.server.scene.add_frame(f"/ugv_live/{name}", axes_length=0.12, axes_radius=0.006)
            self._live[name] = h
        h.position = (x, y, 0.02)
        h.wxyz = _wxyz_yaw(yaw)

    def update_plans(self, frontiers: np.ndarray, paths: dict[str, np.ndarray], version: int) -> None:
        """Frontier cells (M, 2) and each UGV's planned path (K, 2) in map; resent when they change."""
        key = (version, tuple((n, len(p), tuple(np.round(p[-1], 3)) if len(p) else ()) for n, p in sorted(paths.items())))
        if key == self._plans_key:
            return
        self._plans_key = key
        for h in self._plans:
            h.remove()
        self._plans = []
        scene = self.server.scene
        if len(frontiers):
            pts = np.column_stack([frontiers, np.full(len(frontiers), 0.01)]).astype(np.float32)
            self._plans.append(scene.add_point_cloud("/frontiers", pts, colors=FRONTIER_RGB, point_size=0.03))
        for name, xy in paths.items():
            if len(xy) < 2:
                continue
            p3 = np.column_stack([xy, np.full(len(xy), 0.02)]).astype(np.float32)
            seg = np.stack([p3[:-1], p3[1:]], axis=1)
            self._plans.append(scene.add_line_segments(f"/plans/{name}", seg, colors=PLAN_RGB, thickness=2.5,
                                                       thickness_units="screen"))
