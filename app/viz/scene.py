"""The viser 3D scene: the survey area, the UAV, the UGVs' estimates, obstacles, map and plans, and
in simulation the arena and the UGVs' true poses as ghosts (handed over by the simulator backend).

Each UGV is drawn three ways, told apart at a glance: its current estimated pose (a large frame
at the robot's top, labelled with its name and how it is localized, e.g. "robot_1 (estimate)"),
the UAV's estimate of its start pose (a small frame on the floor, labelled "robot_1 start", where
it stays), and, in simulation only, its true pose (a translucent body labelled "truth").
A replay's scene (app/replay/view.py) draws the recorded arena (`arena`, a foxglove.SceneUpdate)
instead of the site's and the simulator's.

Only this module touches viser. Nodes are added once and then moved through their handles;
clouds and maps are resent only when they changed (STYLE: never re-add a node every frame).
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import viser

from app.interfaces import GhostScene
from app.replay.reader import arena_bounds
from app.site import MARKER_OFFSET_M, MARKER_SIZE_M, UGV_HEIGHT_M, Site
from app.viz.layers import DEFAULT_VISIBLE, LAYER_STYLE, PreviewFrame, ground_colors
from pipeline.frames import GridMap, apply, invert
from pipeline.watch import ellipse

log = logging.getLogger(__name__)

FLOOR_RGB = (205, 205, 200)
WALL_RGB = (120, 120, 130)
OBSTACLE_RGB = (235, 235, 240)
HOLE_RGB = (40, 30, 30)
UGV_RGB = (50, 60, 70)
OBSTACLE_CLOUD_RGB = (30, 200, 60)
UAV_RGB = (220, 120, 30)
PATH_CHUNK = 256  # segments per node of the drawn UAV path
FRONTIER_RGB = (40, 110, 230)
PLAN_RGB = (200, 40, 160)
UNCERTAINTY_RGB = (90, 90, 220)  # a UGV's 2-sigma position ellipse
WATCH_RGB = (220, 120, 30)  # the watch's target: its ellipse and the line from the UAV, in the UAV's colour
ELLIPSE_POINTS = 48
MAX_LAYER_POINTS = 40000  # per segmentation layer drawn (every k-th beyond): a frame has ~30k floor cells at 1 cm
LAYER_PERIOD_S = 0.2  # live layers resent at most at 5 Hz (each resend is ~5 clouds of up to MAX_LAYER_POINTS)
LAYER_LIFT_M = 0.004  # segmentation points drawn this much higher, so the floor box does not hide the ground layer
# A UGV's estimate and truth labels are anchored on opposite corners (the estimate's text above and
# right of a point higher up, the truth's below and left of a lower one), so they never overlap
# however close the two poses are, from above or from the side.
ESTIMATE_LABEL_Z_M = 0.35  # above the estimate frame (at the UGV's top)
TRUTH_LABEL_Z_M = 0.12  # above the ghost's base
START_Z_M = 0.01  # the start estimate lies on the floor, under the robot's body
# its label above and left of a point higher than the truth's (whose label is below and left of
# it) and lower than the current estimate's (above and right): the three stay apart, from above or
# from the side, while the robot has not moved
START_LABEL_Z_M = 0.2
LIVE_AXES_M, START_AXES_M = 0.25, 0.1  # the current estimate stands out, the start one is small
START_ORIGIN_RGB = (150, 150, 150)  # and dim
# how a UGV's current pose is known: the UAV's marker fix until its exploration starts, then its own
STATE_LOCATED = "located by UAV"
STATE_ESTIMATE = "estimate"

LIVE_Z_M = UGV_HEIGHT_M + 0.01  # the current estimate's frame, at the robot's top


def scene_area(site: Site, arena: dict | None) -> tuple[float, float]:
    """(x, y) [m] the scene covers from the origin: the recorded arena's, else the site's area."""
    bounds = arena_bounds(arena)
    return site.area if bounds is None else (max(bounds[2], 0.1), max(bounds[3], 0.1))


def _rgb(c: dict) -> tuple[int, int, int]:
    """A foxglove Color (0..1 floats) as RGB bytes."""
    return tuple(int(round(255 * min(max(float(c.get(k, 0.0)), 0.0), 1.0))) for k in "rgb")


def _wxyz_yaw(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


class SceneView:
    """Owns the viser scene for one site; `update_*` methods move or refresh the nodes. `ghosts`:
    the simulator's arena and robot body, drawn with the UGVs' true poses (None: real robots)."""

    START_Z_M, LIVE_Z_M = START_Z_M, LIVE_Z_M  # for a replay's nodes (app/replay/view.py)

    def __init__(self, server: viser.ViserServer, site: Site, *, ghosts: GhostScene | None = None,
                 marker_textures: dict[int, np.ndarray] | None = None, arena: dict | None = None):
        self.server = server
        self.site = site
        self.ghosts = ghosts
        self.arena = arena  # a recorded arena (foxglove.SceneUpdate) drawn instead of the site's and ghosts'
        self.area = scene_area(site, arena)
        self._live_labels = {}  # name -> (label handle, its text)
        self._marker_textures = marker_textures or {}
        self._ugv = {}
        self._ghosts = {}
        self._cloud = None
        self._cloud_version = -1
        self._map = None
        self._map_version = -1
        self._uav = None
        self._live = {}
        self._plans = []
        self._plans_key = None
        self._ellipses: dict[str, tuple] = {}  # UGV -> (its uncertainty ellipse's node, segments drawn, colour)
        self._watch_line: tuple | None = None  # (the line from the UAV to the watch's target, its segment drawn)
        self._T_map_uav = np.eye(4)
        self._path_chunks: list[tuple[np.ndarray, viser.LineSegmentsHandle]] = []  # (points drawn, node)
        self._seg: dict[str, viser.PointCloudHandle] = {}
        self._seg_version = -1
        self._seg_sent = -math.inf
        self._seg_frame: PreviewFrame | None = None
        self._seg_drawn: dict[str, tuple[np.ndarray, object]] = {}  # layer -> (points, colours) on screen
        self._visible = dict(DEFAULT_VISIBLE)
        self.layer_controls = None  # app/viz/layers.LayerControls bound to this scene, if any
        self.draw_static()

    # --- static scene --------------------------------------------------------------------------

    def draw_static(self) -> None:
        scene = self.server.scene
        scene.reset()
        sx, sy = self.area
        scene.set_up_direction("+z")
        scene.add_grid("/grid", width=sx + 1, height=sy + 1, position=(sx / 2, sy / 2, -0.002),
                       cell_size=0.5, section_size=1.0, plane="xy")
        if self.arena is not None:  # a replay's: its floor and outline as recorded
            self._draw_recorded_arena(self.arena)
        else:
            scene.add_box("/arena/floor", dimensions=(sx, sy, 0.002), color=FLOOR_RGB, position=(sx / 2, sy / 2, -0.001))
            if self.ghosts is not None:
                self._draw_arena(self.ghosts)
        self._uav = scene.add_frame("/uav", axes_length=0.15, axes_radius=0.008, position=(*self.site.uav_start, 0.05))
        scene.add_box("/uav/body", dimensions=(0.25, 0.25, 0.06), color=UAV_RGB)
        for k, (dx, dy) in enumerate(((0.17, 0.17), (-0.17, 0.17), (-0.17, -0.17), (0.17, -0.17))):
            scene.add_cylinder(f"/uav/rotor{k}", radius=0.09, height=0.01, color=(60, 60, 60), opacity=0.7,
                               position=(dx, dy, 0.04))

    def _draw_arena(self, g: GhostScene) -> None:
        scene = self.server.scene
        h, t = g.wall_height, g.wall_thickness
        for i, (p, q) in enumerate(g.walls):
            L = math.dist(p, q)
            yaw = math.atan2(q[1] - p[1], q[0] - p[0])
            scene.add_box(f"/arena/walls/{i}", dimensions=(L + t, t, h), color=WALL_RGB, opacity=0.6,
                          position=((p[0] + q[0]) / 2, (p[1] + q[1]) / 2, h / 2), wxyz=_wxyz_yaw(yaw))
        for i, (kind, center, size, yaw_deg) in enumerate(g.obstacles):
            yaw = math.radians(yaw_deg)
            if kind == "hole":
                scene.add_box(f"/arena/obstacles/{i}", dimensions=(size[0], size[1], 0.004), color=HOLE_RGB,
                              position=(center[0], center[1], 0.001), wxyz=_wxyz_yaw(yaw))
            elif kind == "cylinder":
                scene.add_cylinder(f"/arena/obstacles/{i}", radius=size[0] / 2, height=size[2],
                                   color=OBSTACLE_RGB, position=(center[0], center[1], size[2] / 2))
            else:
                scene.add_box(f"/arena/obstacles/{i}", dimensions=size, color=OBSTACLE_RGB,
                              position=(center[0], center[1], size[2] / 2), wxyz=_wxyz_yaw(yaw))

    def _draw_recorded_arena(self, update: dict) -> None:
        """A recorded foxglove.SceneUpdate's cubes (boxes) and lines (segments), in its colours."""
        scene = self.server.scene
        for e, entity in enumerate(update.get("entities", [])):
            for i, cube in enumerate(entity.get("cubes", [])):
                p, o, d, c = cube["pose"]["position"], cube["pose"]["orientation"], cube["size"], cube["color"]
                scene.add_box(f"/arena/recorded/{e}/cube{i}", dimensions=(d["x"], d["y"], d["z"]),
                              color=_rgb(c), opacity=max(float(c.get("a", 1.0)), 0.35),
                              position=(p["x"], p["y"], p["z"]), wxyz=(o["w"], o["x"], o["y"], o["z"]))
            for i, line in enumerate(entity.get("lines", [])):
                pts = np.array([(q["x"], q["y"], q["z"]) for q in line.get("points", [])], np.float32).reshape(-1, 3)
                o = line.get("pose", {}).get("position", {"x": 0.0, "y": 0.0, "z": 0.0})
                pts = pts + np.float32((o["x"], o["y"], o["z"]))
                kind = int(line.get("type", 0))  # 0: strip, 1: loop, 2: list of pairs
                if kind == 1 and len(pts):
                    pts = np.concatenate([pts, pts[:1]])
                seg = pts.reshape(-1, 2, 3) if kind == 2 else np.stack([pts[:-1], pts[1:]], axis=1)
                if len(seg):
                    scene.add_line_segments(f"/arena/recorded/{e}/line{i}", seg, colors=_rgb(line["color"]),
                                            thickness=3.0, thickness_units="screen")

    # --- a UGV's nodes, styled alike in the live scene and a replay's -----------------------------

    def add_live_node(self, node: str, name: str, state: str = STATE_ESTIMATE):
        """A UGV's current estimated pose: a large frame labelled "NAME (STATE)"; (frame, label)."""
        api = self.server.scene
        h = api.add_frame(node, axes_length=LIVE_AXES_M, axes_radius=0.012)
        label = api.add_label(node + "/label", f"{name} ({state})", anchor="bottom-left",
                              position=(0, 0, ESTIMATE_LABEL_Z_M))
        return h, label

    def add_start_node(self, node: str, name: str):
        """The UAV's estimate of a UGV's start pose: a small, dim frame on the floor labelled "NAME start"."""
        api = self.server.scene
        h = api.add_frame(node, axes_length=START_AXES_M, axes_radius=0.004, origin_radius=0.008,
                          origin_color=START_ORIGIN_RGB)
        api.add_label(node + "/label", f"{name} start", anchor="bottom-right", font_screen_scale=0.8,
                      position=(0, 0, START_LABEL_Z_M - START_Z_M))
        return h

    def add_truth_node(self, node: str, name: str):
        """A UGV's true pose without the simulator's body (a replay on a console of real robots)."""
        api = self.server.scene
        h = api.add_frame(node, axes_length=0.15, axes_radius=0.006)
        api.add_label(node + "/label", f"{name} truth", anchor="top-right", position=(0.0, 0.0, TRUTH_LABEL_Z_M))
        return h

    def _ghost(self, name: str):
        """A UGV's true-pose ghost, added when the simulator first reports the pose."""
        h = self._ghosts.get(name)
        if h is None and self.ghosts is not None:
            scene = self.server.scene
            h = scene.add_mesh_simple(f"/ugv/{name}/truth", self.ghosts.ugv_vertices, self.ghosts.ugv_triangles,
                                      color=UGV_RGB, opacity=0.35)
            # a replay's robot the live site does not have: no marker drawn
            marker_id = next((u.marker_id for u in self.site.ugvs if u.name == name), None)
            tex = self._marker_textures.get(marker_id)
            if tex is not None:
                scene.add_image(f"/ugv/{name}/truth/marker", tex, MARKER_SIZE_M, MARKER_SIZE_M,
                                position=(-MARKER_OFFSET_M, 0.0, UGV_HEIGHT_M + 0.005))
            text = f"{name} truth" + ("" if marker_id is None else f" (id {marker_id})")
            scene.add_label(f"/ugv/{name}/truth/label", text, anchor="top-right", position=(0.0, 0.0, TRUTH_LABEL_Z_M))
            h.visible = self._visible["truth"]
            self._ghosts[name] = h
        return h

    # --- live updates --------------------------------------------------------------------------

    def update_uav(self, T_map_uav: np.ndarray) -> None:
        self._T_map_uav = np.asarray(T_map_uav, float)
        self._uav.position = T_map_uav[:3, 3]
        self._uav.wxyz = _wxyz_from_matrix(T_map_uav[:3, :3])

    def update_uav_path(self, points: np.ndarray) -> None:
        """Flown path (N, 3) in map, drawn in chunks of PATH_CHUNK segments: a path that grew resends
        only its last chunk (a 100 x 100 m survey's whole path, ~9000 points, was ~0.2 MB to every
        client each time it grew); a chunk whose points changed (another mission, a replay's seek) is redrawn."""
        points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        keep = 0  # chunks still drawn as they should be
        for k, (drawn, _) in enumerate(self._path_chunks):
            start = k * PATH_CHUNK
            if not np.array_equal(points[start:start + len(drawn)], drawn):
                break
            keep = k + 1
        drawn_n = (len(self._path_chunks) - 1) * PATH_CHUNK + len(self._path_chunks[-1][0]) if self._path_chunks else 0
        if keep == len(self._path_chunks) and drawn_n == len(points):
            return  # nothing new
        if keep and len(self._path_chunks[keep - 1][0]) < PATH_CHUNK + 1:
            keep -= 1  # the open chunk grows: redrawn
        for _, node in self._path_chunks[keep:]:
            node.remove()
        del self._path_chunks[keep:]
        for start in range(keep * PATH_CHUNK, len(points) - 1, PATH_CHUNK):
            chunk = points[start:start + PATH_CHUNK + 1]
            node = self.server.scene.add_line_segments(f"/uav_path/{start // PATH_CHUNK}",
                                                       np.stack([chunk[:-1], chunk[1:]], axis=1),
                                                       colors=UAV_RGB, thickness=3.0, thickness_units="screen")
            self._path_chunks.append((chunk.copy(), node))

    def update_ugv_truth(self, name: str, x: float, y: float, yaw: float) -> None:
        h = self._ghost(name)
        if h is None:
            return
        h.position = (x, y, 0.0)
        h.wxyz = _wxyz_yaw(yaw)

    def update_ugv_estimate(self, name: str, x: float, y: float, yaw: float) -> None:
        """The UAV's estimate of a UGV's start pose, drawn small and dim on the floor once it exists."""
        h = self._ugv.get(name)
        if h is None:
            h = self.add_start_node(f"/ugv_estimate/{name}", name)
            h.visible = self._visible["estimates"]
            self._ugv[name] = h
        h.position = (x, y, START_Z_M)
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
                                                            colors=OBSTACLE_CLOUD_RGB, point_size=0.012,
                                                            visible=self._visible["fused"])

    def update_segmentation(self, frame: PreviewFrame | None) -> None:
        """The latest depth frame's segmentation (app/viz/layers.py), one point cloud per layer in
        its legend colour. Only the layers that are shown and whose points (or, for the ground, its
        shading) changed are resent: a preview's new threshold mostly recolours the ground alone."""
        if frame is None or frame.version == self._seg_version:
            return
        now = time.monotonic()
        if not frame.preview and now - self._seg_sent < LAYER_PERIOD_S:  # a preview goes at once
            return
        self._seg_version, self._seg_sent, self._seg_frame = frame.version, now, frame
        for key in LAYER_STYLE:
            if self._visible[key]:
                self._draw_layer(key)
        if self.layer_controls is not None:
            self.layer_controls.show_counts(frame)

    def _draw_layer(self, key: str) -> None:
        """Layer `key` of the current segmentation frame, unless what is drawn already shows it."""
        frame = self._seg_frame
        pts = getattr(frame.layers, key)
        k = max(1, -(-len(pts) // MAX_LAYER_POINTS))
        pts = pts[::k]
        colors = LAYER_STYLE[key][1]
        if key == "ground" and len(pts):  # shaded by how near each cell came to the threshold
            colors = ground_colors(frame.layers.ground_height[::k], frame.params.plane_threshold_m)
        drawn = self._seg_drawn.get(key)
        if drawn is not None and np.array_equal(drawn[0], pts) and np.array_equal(drawn[1], colors):
            return
        old = self._seg.pop(key, None)
        if old is not None:
            old.remove()
        self._seg_drawn[key] = (pts, colors)
        if len(pts):
            self._seg[key] = self.server.scene.add_point_cloud(
                f"/segmentation/{key}", pts + np.float32((0.0, 0.0, LAYER_LIFT_M)), colors=colors,
                point_size=0.012, point_shape="square", visible=True)

    def segmentation_bounds(self) -> tuple[float, float, float, float] | None:
        """(xmin, ymin, xmax, ymax) [m] of the drawn segmentation's ground and kept points, or None."""
        if self._seg_frame is None:
            return None
        L = self._seg_frame.layers
        pts = np.concatenate([L.ground, L.kept])
        if not len(pts):
            return None
        lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    def set_layer_visible(self, key: str, visible: bool) -> None:
        """Show or hide one layer of app/viz/layers.py (a segmentation layer, `fused`, `truth`, `estimates`)."""
        self._visible[key] = visible
        if visible and key in LAYER_STYLE and self._seg_frame is not None:
            self._draw_layer(key)  # hidden layers are not sent: brought up to date when shown
        handles = {"fused": [self._cloud], "truth": list(self._ghosts.values()),
                   "estimates": list(self._ugv.values()) + list(self._live.values())}.get(key, [self._seg.get(key)])
        for h in handles:
            if h is not None:
                h.visible = visible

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

    def update_ugv_live(self, name: str, x: float, y: float, yaw: float, state: str = STATE_ESTIMATE) -> None:
        """A UGV's current estimated pose, labelled "NAME (STATE)": the UAV's fix of it before its
        exploration (STATE_LOCATED), then its own (UAV initial pose + odometry + scan matching)."""
        h = self._live.get(name)
        if h is None:
            h, label = self.add_live_node(f"/ugv_live/{name}", name, state)
            h.visible = self._visible["estimates"]
            self._live[name] = h
            self._live_labels[name] = [label, state]
        elif self._live_labels[name][1] != state:
            self._live_labels[name][0].text = f"{name} ({state})"
            self._live_labels[name][1] = state
        h.position = (x, y, LIVE_Z_M)
        h.wxyz = _wxyz_yaw(yaw)

    def update_watch(self, beliefs: dict, target: str | None) -> None:
        """Each UGV's 2-sigma position ellipse (its fused belief) at the robot's top, where its
        current estimate is drawn (on the floor the robot's body hid it: a localized UGV's ellipse
        is smaller than the robot), and a line from the UAV down to the UGV the watch looks at.
        Poses carry what moves: an ellipse is a ring about its node, placed at the belief, and the
        line is the UAV's child. viser's client applies a pose at its next frame but a node's new
        points through React, which a slow client (software WebGL) ran seconds behind: a line in
        `map` was left hanging where the UAV had been. Points are resent in place (a node removed
        and added again is missing from the client between the two messages), only once an
        ellipse's shape changed by a millimetre or the line by a centimetre."""
        scene = self.server.scene
        k = np.linspace(0.0, 2 * math.pi, ELLIPSE_POINTS + 1)
        drawable = {}
        for name, (x, y, _, c) in beliefs.items():
            a, b, ang = ellipse(c)
            if math.isfinite(a) and a > 0:
                ca, sa = math.cos(ang), math.sin(ang)
                u, v = a * np.cos(k), b * np.sin(k)
                ring = np.column_stack([ca * u - sa * v, sa * u + ca * v, np.zeros(len(k))])
                drawable[name] = ((x, y, LIVE_Z_M), np.stack([ring[:-1], ring[1:]], axis=1).astype(np.float32))
        for name in [n for n in self._ellipses if n not in drawable]:
            self._ellipses.pop(name)[0].remove()
        for name, (at, segments) in drawable.items():
            rgb = WATCH_RGB if name == target else UNCERTAINTY_RGB
            if name not in self._ellipses:
                h = scene.add_line_segments(f"/uncertainty/{name}", segments, colors=rgb, thickness=3.0,
                                            thickness_units="screen", position=at)
                self._ellipses[name] = (h, segments, rgb)
                continue
            h, was, was_rgb = self._ellipses[name]
            h.position = at
            reshaped = np.abs(segments - was).max() >= 1e-3
            if reshaped:
                h.points = segments
            if rgb != was_rgb:
                h.colors = np.asarray(rgb, np.uint8)  # one colour: per-vertex ones were drawn white
            self._ellipses[name] = (h, segments if reshaped else was, rgb)
        self._update_watch_line(beliefs.get(target) if target is not None else None)

    def _update_watch_line(self, belief) -> None:
        """The line from the UAV to its target's belief (None: no target), in the UAV's frame."""
        if belief is None:
            if self._watch_line is not None:
                self._watch_line[0].remove()
                self._watch_line = None
            return
        end = apply(invert(self._T_map_uav), np.array([[belief[0], belief[1], LIVE_Z_M]]))[0]
        segment = np.array([[(0.0, 0.0, 0.0), end]], dtype=np.float32)
        if self._watch_line is None:
            h = self.server.scene.add_line_segments("/uav/watch_target", segment, colors=WATCH_RGB, thickness=3.0,
                                                    thickness_units="screen")
            self._watch_line = (h, segment)
        elif np.abs(segment - self._watch_line[1]).max() >= 1e-2:  # a centimetre: not the hover's jitter
            self._watch_line[0].points = segment
            self._watch_line = (self._watch_line[0], segment)

    def live_label(self, name: str) -> str | None:
        """The text of a UGV's current-pose label, None before it is drawn."""
        entry = self._live_labels.get(name)
        return None if entry is None else f"{name} ({entry[1]})"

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
