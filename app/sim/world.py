"""The simulated arena as geometry: Open3D ray casting for every sensor, and the ground truth.

Static geometry (floor with pits cut out, walls, obstacles) lives in one RaycastingScene that is
built once; the UGVs move, so their meshes live in a second, small scene rebuilt only when a UGV
has moved. `cast` queries both and keeps the nearer hit, so sensors never care which is which.

Frames: `map` is ENU with its origin at the arena's lower-left corner, z = 0 the nominal floor.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy import ndimage

from app.sim.scenario import ObstacleSpec, Scenario, segment_distance
from app.site import BOARD_SIZE_M, MARKER_OFFSET_M, MARKER_SIZE_M, UGV_HEIGHT_M, UGV_RADIUS_M
from pipeline.frames import GridMap, pose2d

log = logging.getLogger(__name__)

# Surface kinds a ray can hit.
FLOOR, PIT, WALL, OBSTACLE, UGV, MARKER = range(6)
KIND_NAMES = ("floor", "pit", "wall", "obstacle", "ugv", "marker")

WALL_THICKNESS_M = 0.02
# The board carrying the marker (app/site.py): a 2 cm white margin, so the robot's dark body does
# not pull corner refinement off the marker's edge.
MARKER_PLATE_Z_M = UGV_HEIGHT_M  # marker lies on the top plate
WHEEL_CLEARANCE_M = 0.01  # obstacles taller than this stop a TurtleBot3 wheel
WHEEL_Y_M = 0.08  # wheel contact points at (0, +-0.08) in base_link


@dataclass(frozen=True)
class Surface:
    """What a geometry in the scene is: its kind, and which object (obstacle index, UGV name)."""

    kind: int
    name: str = ""
    index: int = -1


@dataclass
class RayHits:
    """Per-ray results of :meth:`World.cast`; `surface` indexes `World.surfaces` (-1: no hit)."""

    t_hit: np.ndarray  # (N,) float32 [m along the unit ray]; inf when nothing was hit
    surface: np.ndarray  # (N,) int32
    normal: np.ndarray  # (N, 3) float32 unit normals in map

    def kinds(self, world: "World") -> np.ndarray:
        table = np.array([s.kind for s in world.surfaces] + [-1], dtype=np.int32)
        return table[self.surface]


def _tmesh(mesh: o3d.geometry.TriangleMesh) -> o3d.t.geometry.TriangleMesh:
    return o3d.t.geometry.TriangleMesh.from_legacy(mesh)


def _tmesh_from_arrays(vertices: np.ndarray, triangles: np.ndarray) -> o3d.t.geometry.TriangleMesh:
    m = o3d.t.geometry.TriangleMesh()
    m.vertex.positions = o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32))
    m.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.int32))
    return m


def _box(sx: float, sy: float, sz: float, T: np.ndarray) -> o3d.geometry.TriangleMesh:
    """Box of size (sx, sy, sz) centred on x, y with its base at z = 0, then moved by T."""
    m = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
    m.translate((-sx / 2, -sy / 2, 0.0))
    return m.transform(T)


def _cylinder(radius: float, height: float, T: np.ndarray) -> o3d.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=height, resolution=48, split=1)
    m.translate((0.0, 0.0, height / 2))
    return m.transform(T)


def ugv_mesh() -> o3d.geometry.TriangleMesh:
    """TurtleBot3-Burger-like body in base_link (footprint radius ~0.105 m, 0.192 m tall)."""
    body = o3d.geometry.TriangleMesh()
    body += _box(0.14, 0.14, 0.02, pose2d(-0.03, 0.0, 0.0, z=0.01))  # bottom plate
    for z in (0.07, 0.12, 0.17):  # stacked waffle plates
        body += _cylinder(0.09, 0.008, pose2d(-0.02, 0.0, 0.0, z=z))
    body += _box(0.10, 0.10, 0.17, pose2d(-0.02, 0.0, 0.0, z=0.02))  # electronics stack
    body += _cylinder(0.085, 0.012, pose2d(-0.02, 0.0, 0.0, z=UGV_HEIGHT_M - 0.012))  # top plate
    for side in (-1, 1):  # wheels
        w = o3d.geometry.TriangleMesh.create_cylinder(radius=0.033, height=0.018, resolution=24)
        w.rotate(o3d.geometry.get_rotation_matrix_from_xyz((math.pi / 2, 0, 0)), center=(0, 0, 0))
        body += w.translate((0.0, side * WHEEL_Y_M, 0.033))
    body += _cylinder(0.035, 0.03, pose2d(-0.032, 0.0, 0.0, z=UGV_HEIGHT_M - 0.03))  # LDS-01, over base_scan
    # The marker sits on a thin board on top, its centre MARKER_OFFSET_M behind base_link, so that
    # the thesis's eq. 3.2 (centre = marker + offset along the marker's x) holds.
    body += _box(BOARD_SIZE_M, BOARD_SIZE_M, 0.003,
                 pose2d(-MARKER_OFFSET_M, 0.0, 0.0, z=MARKER_PLATE_Z_M))
    return body


class World:
    """Geometry of one scenario, the UGVs' true poses, and ground-truth queries."""

    def __init__(self, scenario: Scenario, *, marker_size_m: dict[str, float] | None = None):
        """`marker_size_m`: each UGV's printed marker side (app/sim/realism.py); absent: MARKER_SIZE_M."""
        self.scenario = scenario
        self.arena = scenario.arena
        self.surfaces: list[Surface] = []
        self._static = o3d.t.geometry.RaycastingScene()
        self._static_ids: dict[int, int] = {}
        self._phase = np.random.default_rng(scenario.seed).uniform(0, 2 * np.pi, size=2)
        self._build_static()
        self._ugv_body = _tmesh(ugv_mesh())
        # the UGVs in the World now (all of the scenario's, unless one was taken out: remove_ugv)
        self.ugv_poses: dict[str, tuple[float, float, float]] = {
            u.name: (u.pose[0], u.pose[1], math.radians(u.pose[2])) for u in scenario.ugvs}
        self.marker_ids = {u.name: u.marker_id for u in scenario.ugvs}
        self.marker_size_m = {u.name: (marker_size_m or {}).get(u.name, MARKER_SIZE_M) for u in scenario.ugvs}
        self._ugv_surface = {}
        for u in scenario.ugvs:
            self._ugv_surface[u.name] = self._add_surface(Surface(UGV, u.name))
        self._marker_surface = {}
        for u in scenario.ugvs:
            self._marker_surface[u.name] = self._add_surface(Surface(MARKER, u.name, u.marker_id))
        self._dynamic: o3d.t.geometry.RaycastingScene | None = None
        self.revision = 0  # counts the changes of what a ray can hit (a UGV moved, taken out or back)
        self._dynamic_ids: dict[int, int] = {}
        self._contacts: dict | None = None  # ugv_contacts' geometry arrays, built on first use
        self.cast_threads = 0  # Open3D's threads per cast (0: its choice, every core); a render worker takes 1

    # --- building -----------------------------------------------------------------------------

    def _add_surface(self, s: Surface) -> int:
        self.surfaces.append(s)
        return len(self.surfaces) - 1

    def _add_static(self, mesh: o3d.t.geometry.TriangleMesh, surface: Surface) -> None:
        gid = self._static.add_triangles(mesh)
        self._static_ids[gid] = self._add_surface(surface)

    def terrain_height(self, xy: np.ndarray) -> np.ndarray:
        """Floor surface height [m] ignoring holes, at (N, 2) points in map."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        if self.arena.terrain == "flat":
            return np.zeros(len(xy))
        k = 2 * np.pi / self.arena.wavelength_m
        return self.arena.amplitude_m * np.sin(k * xy[:, 0] + self._phase[0]) * np.sin(k * xy[:, 1] + self._phase[1])

    def hole_mask(self, xy: np.ndarray, grow: float = 0.0) -> np.ndarray:
        """(N,) index of the hole containing each point (grown by `grow` m), -1 for none."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        out = np.full(len(xy), -1, dtype=np.int64)
        for i, o in enumerate(self.scenario.obstacles):
            if o.kind == "hole":
                out[o.contains(xy, grow) & (out < 0)] = i
        return out

    def floor_height(self, xy: np.ndarray) -> np.ndarray:
        """Height [m] of the walkable surface at (N, 2) points: pit bottoms inside holes."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        z = self.terrain_height(xy)
        holes = self.hole_mask(xy)
        for i in np.unique(holes[holes >= 0]):
            z[holes == i] -= self.scenario.obstacles[i].size[2]
        return z

    def _floor_resolution(self) -> float:
        area = self.arena.size[0] * self.arena.size[1]
        return 0.01 if area <= 16 else 0.02 if area <= 64 else 0.05

    def _build_static(self) -> None:
        sx, sy = self.arena.size
        holes = [o for o in self.scenario.obstacles if o.kind == "hole"]
        margin = 0.5  # floor beyond the walls, so oblique rays near the edge still land somewhere
        if self.arena.terrain == "flat" and not holes:
            v = np.array([[-margin, -margin, 0], [sx + margin, -margin, 0],
                          [sx + margin, sy + margin, 0], [-margin, sy + margin, 0]], float)
            self._add_static(_tmesh_from_arrays(v, np.array([[0, 1, 2], [0, 2, 3]])), Surface(FLOOR))
        else:
            self._build_floor_grid(margin, holes)
        for i, o in enumerate(self.scenario.obstacles):
            if o.kind != "hole":
                self._add_static(_tmesh(self._obstacle_mesh(o)), Surface(OBSTACLE, o.kind, i))
        h = self.arena.wall_height
        t = WALL_THICKNESS_M
        perimeter = [((0, 0), (sx, 0)), ((sx, 0), (sx, sy)), ((sx, sy), (0, sy)), ((0, sy), (0, 0))]
        for j, (p, q) in enumerate(perimeter + list(self.arena.walls)):
            L = math.dist(p, q)
            yaw = math.atan2(q[1] - p[1], q[0] - p[0])
            T = pose2d((p[0] + q[0]) / 2, (p[1] + q[1]) / 2, yaw, z=-0.05)
            self._add_static(_tmesh(_box(L + t, t, h + 0.05, T)), Surface(WALL, "wall", j))
        self._static_count = len(self.surfaces)

    def _build_floor_grid(self, margin: float, holes: list[ObstacleSpec]) -> None:
        """A height-field floor with the cells inside holes cut out and pits (walls, bottom) added."""
        r = self._floor_resolution()
        sx, sy = self.arena.size
        grid = GridMap.covering((-margin, -margin), (sx + margin, sy + margin), r)
        H, W = grid.shape
        xs = grid.origin[0] + np.arange(W + 1) * r
        ys = grid.origin[1] + np.arange(H + 1) * r
        X, Y = np.meshgrid(xs, ys)
        Z = self.terrain_height(np.stack([X.ravel(), Y.ravel()], 1)).reshape(X.shape)
        verts = np.stack([X, Y, Z], -1).reshape(-1, 3)
        centres = grid.cell_centers().reshape(-1, 2)
        hole_of = self.hole_mask(centres).reshape(H, W)
        keep = hole_of < 0
        rr, cc = np.nonzero(keep)
        v00 = rr * (W + 1) + cc
        v01, v10, v11 = v00 + 1, v00 + (W + 1), v00 + (W + 2)
        tris = np.concatenate([np.stack([v00, v01, v11], 1), np.stack([v00, v11, v10], 1)])
        self._add_static(_tmesh_from_arrays(verts, tris), Surface(FLOOR))
        for i, o in enumerate(self.scenario.obstacles):
            if o.kind != "hole":
                continue
            cut = hole_of == i
            if not cut.any():
                continue
            self._add_static(self._pit_mesh(grid, cut, Z, o.size[2]), Surface(PIT, "hole", i))

    @staticmethod
    def _pit_mesh(grid: GridMap, cut: np.ndarray, Z: np.ndarray, depth: float) -> o3d.t.geometry.TriangleMesh:
        """Bottom quads under the cut cells and vertical walls along the cut's boundary edges."""
        r = grid.resolution
        ox, oy = grid.origin
        bottom = float(Z[cut.nonzero()[0].min(), cut.nonzero()[1].min()]) - depth
        verts, tris = [], []

        def quad(p0, p1, p2, p3):
            n = len(verts)
            verts.extend([p0, p1, p2, p3])
            tris.extend([(n, n + 1, n + 2), (n, n + 2, n + 3)])

        for row, col in zip(*np.nonzero(cut)):
            x0, y0 = ox + col * r, oy + row * r
            x1, y1 = x0 + r, y0 + r
            quad((x0, y0, bottom), (x1, y0, bottom), (x1, y1, bottom), (x0, y1, bottom))
            # walls where a neighbour is kept floor: from the floor's edge height down to the bottom
            if not cut[row - 1, col]:
                quad((x0, y0, Z[row, col]), (x1, y0, Z[row, col + 1]), (x1, y0, bottom), (x0, y0, bottom))
            if not cut[row + 1, col]:
                quad((x0, y1, Z[row + 1, col]), (x1, y1, Z[row + 1, col + 1]), (x1, y1, bottom), (x0, y1, bottom))
            if not cut[row, col - 1]:
                quad((x0, y0, Z[row, col]), (x0, y1, Z[row + 1, col]), (x0, y1, bottom), (x0, y0, bottom))
            if not cut[row, col + 1]:
                quad((x1, y0, Z[row, col + 1]), (x1, y1, Z[row + 1, col + 1]), (x1, y1, bottom), (x1, y0, bottom))
        return _tmesh_from_arrays(np.array(verts), np.array(tris))

    def _obstacle_mesh(self, o: ObstacleSpec) -> o3d.geometry.TriangleMesh:
        base = float(self.terrain_height(np.array([o.center]))[0])
        # sunk 1 cm so that on uneven ground no gap opens under an edge
        T = pose2d(o.center[0], o.center[1], math.radians(o.yaw_deg), z=base - 0.01)
        if o.kind == "box":
            return _box(o.size[0], o.size[1], o.size[2] + 0.01, T)
        if o.kind == "cylinder":
            return _cylinder(o.size[0] / 2, o.size[2] + 0.01, T)
        mesh = o3d.io.read_triangle_mesh(o.mesh)
        if not mesh.has_triangles():
            raise ValueError(f"obstacle mesh {o.mesh!r} has no triangles")
        mesh.scale(o.scale, center=(0, 0, 0))
        lo, hi = mesh.get_min_bound(), mesh.get_max_bound()
        mesh.translate((-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]))
        return mesh.transform(pose2d(o.center[0], o.center[1], math.radians(o.yaw_deg), z=base))

    # --- UGVs ---------------------------------------------------------------------------------

    def set_ugv_pose(self, name: str, x: float, y: float, yaw: float) -> None:
        """Move a UGV (true pose in map: [m], [m], [rad]); one taken out (remove_ugv) is back."""
        old = self.ugv_poses.get(name)
        if old is None or abs(old[0] - x) + abs(old[1] - y) + abs(old[2] - yaw) > 1e-6:
            self.ugv_poses[name] = (x, y, yaw)
            self._dynamic = None
            self.revision += 1

    def remove_ugv(self, name: str) -> None:
        """Take a UGV out of the World (nothing sees or touches it) until set_ugv_pose places it."""
        if self.ugv_poses.pop(name, None) is not None:
            self._dynamic = None
            self.revision += 1

    def T_map_base(self, name: str) -> np.ndarray:
        x, y, yaw = self.ugv_poses[name]
        return pose2d(x, y, yaw, z=float(self.terrain_height(np.array([[x, y]]))[0]))

    def T_map_marker(self, name: str) -> np.ndarray:
        """Marker frame (OpenCV ArUco convention: x right, y up on the printed image, z out of
        the marker): x along the robot's x, z up, origin at the marker centre, which is
        MARKER_OFFSET_M behind base_link (thesis eq. 3.2: UGV = marker + 0.10 m along yaw)."""
        return self.T_map_base(name) @ pose2d(-MARKER_OFFSET_M, 0.0, 0.0, z=MARKER_PLATE_Z_M + 0.0031)

    def _dynamic_scene(self) -> o3d.t.geometry.RaycastingScene:
        if self._dynamic is None:
            scene = o3d.t.geometry.RaycastingScene()
            self._dynamic_ids = {}
            for name in self.ugv_poses:
                T = self.T_map_base(name)
                body = self._ugv_body.clone().transform(o3d.core.Tensor(T))
                self._dynamic_ids[scene.add_triangles(body)] = self._ugv_surface[name]
                s = self.marker_size_m[name] / 2
                corners = np.array([[-s, -s, 0, 1], [s, -s, 0, 1], [s, s, 0, 1], [-s, s, 0, 1]]) @ self.T_map_marker(name).T
                quad = _tmesh_from_arrays(corners[:, :3], np.array([[0, 1, 2], [0, 2, 3]]))
                self._dynamic_ids[scene.add_triangles(quad)] = self._marker_surface[name]
            self._dynamic = scene
        return self._dynamic

    # --- ray casting --------------------------------------------------------------------------

    def cast(self, rays: np.ndarray) -> RayHits:
        """Cast (N, 6) float32 rays [ox, oy, oz, dx, dy, dz] in map (unit directions)."""
        rays_t = o3d.core.Tensor(np.ascontiguousarray(rays, dtype=np.float32))
        a = self._static.cast_rays(rays_t, nthreads=self.cast_threads)
        b = self._dynamic_scene().cast_rays(rays_t, nthreads=self.cast_threads)
        ta, tb = a["t_hit"].numpy(), b["t_hit"].numpy()
        ga, gb = a["geometry_ids"].numpy(), b["geometry_ids"].numpy()
        use_b = tb < ta
        t = np.where(use_b, tb, ta)
        lut_a = _lut(self._static_ids)
        lut_b = _lut(self._dynamic_ids)
        sa = lut_a[np.minimum(ga, len(lut_a) - 1)]
        sb = lut_b[np.minimum(gb, len(lut_b) - 1)]
        surface = np.where(use_b, sb, sa).astype(np.int32)
        surface[~np.isfinite(t)] = -1
        normal = np.where(use_b[:, None], b["primitive_normals"].numpy(), a["primitive_normals"].numpy())
        return RayHits(t, surface, normal)

    # --- ground truth -------------------------------------------------------------------------

    def truth_grid(self, resolution: float = 0.05) -> tuple[GridMap, np.ndarray, np.ndarray]:
        """Ground truth on a grid over the arena: (grid, occupied, free_reachable).

        occupied: walls and obstacles (any height) and holes; free_reachable: the other cells in
        the wall-bounded regions that hold a UGV's start (what the UGVs can possibly map).
        """
        grid = GridMap.covering((0.0, 0.0), self.arena.size, resolution)
        c = grid.cell_centers().reshape(-1, 2)
        occupied = np.zeros(len(c), bool)
        half = WALL_THICKNESS_M / 2 + resolution / 2
        for p, q in self._all_walls():
            occupied |= segment_distance(c, p, q) <= half
        for o in self.scenario.obstacles:
            occupied |= o.contains(c, resolution / 2)
        occupied = occupied.reshape(grid.shape)
        labels, _ = ndimage.label(~occupied)
        starts = grid.world_to_cell(np.array([u.pose[:2] for u in self.scenario.ugvs]))
        keep = {int(labels[r, col]) for r, col in starts if grid.contains(np.array([[r, col]]))[0]}
        keep.discard(0)
        free = np.isin(labels, list(keep))
        return grid, occupied, free

    def _all_walls(self):
        sx, sy = self.arena.size
        return [((0, 0), (sx, 0)), ((sx, 0), (sx, sy)), ((sx, sy), (0, sy)), ((0, sy), (0, 0))] + list(self.arena.walls)

    def ugv_contacts(self, name: str) -> tuple[list[int], list[int], bool]:
        """What the UGV's footprint touches now: (obstacle indices taller than the wheel
        clearance, hole indices under a wheel, wall contact)."""
        x, y, yaw = self.ugv_poses[name]
        g = self._contact_geometry()
        # Called every tick for every moving UGV: one vectorised pass over arrays built once.
        dx, dy = x - g["centre"][:, 0], y - g["centre"][:, 1]
        lx, ly = np.abs(g["cos"] * dx + g["sin"] * dy), np.abs(-g["sin"] * dx + g["cos"] * dy)
        rect = np.hypot(np.maximum(lx - g["half"][:, 0], 0), np.maximum(ly - g["half"][:, 1], 0))
        dist = np.where(g["disc"], np.maximum(np.hypot(lx, ly) - g["half"][:, 0], 0.0), rect)
        hits = g["index"][g["solid"] & (dist < UGV_RADIUS_M)].tolist()
        holes = []
        if g["hole"].any():
            s = np.array([-WHEEL_Y_M, WHEEL_Y_M])
            wx, wy = x - math.sin(yaw) * s, y + math.cos(yaw) * s  # (2,) wheel contact points
            ddx, ddy = wx[None] - g["centre"][:, 0, None], wy[None] - g["centre"][:, 1, None]
            wlx = np.abs(g["cos"][:, None] * ddx + g["sin"][:, None] * ddy)
            wly = np.abs(-g["sin"][:, None] * ddx + g["cos"][:, None] * ddy)
            under = (wlx <= g["half"][:, 0, None]) & (wly <= g["half"][:, 1, None])
            holes = g["index"][g["hole"] & under.any(axis=1)].tolist()
        a, d = g["wall_a"], g["wall_d"]
        t = np.clip(((x - a[:, 0]) * d[:, 0] + (y - a[:, 1]) * d[:, 1]) * g["wall_inv"], 0.0, 1.0)
        wall_d = np.hypot(x - a[:, 0] - t * d[:, 0], y - a[:, 1] - t * d[:, 1])
        wall = bool((wall_d < UGV_RADIUS_M + WALL_THICKNESS_M / 2).any())
        return hits, holes, wall

    def _contact_geometry(self) -> dict:
        """Obstacle footprints and wall segments as arrays, for ugv_contacts."""
        if self._contacts is None:
            obs = self.scenario.obstacles
            yaw = np.radians([o.yaw_deg for o in obs])
            walls = np.array(self._all_walls(), dtype=float).reshape(-1, 2, 2)
            d = walls[:, 1] - walls[:, 0]
            self._contacts = {
                "index": np.arange(len(obs)),
                "centre": np.array([o.center for o in obs], float).reshape(-1, 2),
                "half": np.array([o.size[:2] for o in obs], float).reshape(-1, 2) / 2,
                "cos": np.cos(yaw), "sin": np.sin(yaw),
                "disc": np.array([o.kind == "cylinder" for o in obs], bool),
                "solid": np.array([o.kind != "hole" and o.size[2] > WHEEL_CLEARANCE_M for o in obs], bool),
                "hole": np.array([o.kind == "hole" for o in obs], bool),
                "wall_a": walls[:, 0], "wall_d": d, "wall_inv": 1.0 / (d * d).sum(axis=1)}
        return self._contacts


def _lut(ids: dict[int, int]) -> np.ndarray:
    lut = np.full(max(ids, default=0) + 2, -1, dtype=np.int64)
    for g, s in ids.items():
        lut[g] = s
    return lut
