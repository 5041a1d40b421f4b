"""Synthetic depth frames for the obstacle tests and bench (until app/sim/camera.py renders them).

A downward D435i-like depth camera over a floor heightfield (flat or uneven, holes cut in it) with
boxes on it, ray cast with Open3D `RaycastingScene`, then the DESIGN section 4 noise:
RMS `Z^2 * s / (f_px * B)` per pixel, a spatially correlated component, 1 mm quantisation and
invalid (zero) pixels. Everything is seeded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from pipeline.frames import R_BODY_DOWNCAM, PoseBuffer, transform

BASELINE_M = 0.05


@dataclass(frozen=True)
class Thing:
    """A box (height > 0) or a hole (height < 0: its depth) with a rectangular footprint."""
    center: tuple[float, float]
    size: tuple[float, float]  # [m] along its x, y
    height: float  # [m]; negative: a hole of that depth
    yaw_deg: float = 0.0

    def corners(self, grow: float = 0.0) -> np.ndarray:
        hx, hy = self.size[0] / 2 + grow, self.size[1] / 2 + grow
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        local = np.array([(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)])
        return local @ np.array([[c, s], [-s, c]]) + np.asarray(self.center)


@dataclass
class Scene:
    size: tuple[float, float] = (2.0, 2.0)
    things: list[Thing] = field(default_factory=list)
    uneven_amplitude_m: float = 0.0
    uneven_wavelength_m: float = 1.2
    ugvs: list[tuple[float, float]] = field(default_factory=list)  # centres, TurtleBot3-like
    ugv_radius_m: float = 0.105
    ugv_height_m: float = 0.192

    def terrain(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if self.uneven_amplitude_m <= 0:
            return np.zeros_like(x)
        k = 2 * np.pi / self.uneven_wavelength_m
        return self.uneven_amplitude_m * np.sin(k * x + 0.3) * np.cos(0.8 * k * y + 1.1)


def _inside(things: list[Thing], x: np.ndarray, y: np.ndarray) -> np.ndarray:
    out = np.full(x.shape, -1)
    for i, t in enumerate(things):
        c, s = math.cos(math.radians(t.yaw_deg)), math.sin(math.radians(t.yaw_deg))
        dx, dy = x - t.center[0], y - t.center[1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        out[(np.abs(lx) <= t.size[0] / 2) & (np.abs(ly) <= t.size[1] / 2)] = i
    return out


def build_raycaster(scene: Scene, *, res: float = 0.005) -> o3d.t.geometry.RaycastingScene:
    """Floor as a heightfield with holes and boxes raised on it; UGVs as cylinders."""
    nx, ny = int(round(scene.size[0] / res)) + 1, int(round(scene.size[1] / res)) + 1
    xs, ys = np.linspace(0, scene.size[0], nx), np.linspace(0, scene.size[1], ny)
    X, Y = np.meshgrid(xs, ys)
    Z = scene.terrain(X, Y)
    idx = _inside(scene.things, X, Y)
    for i, t in enumerate(scene.things):
        m = idx == i
        if m.any():
            base = Z[m].max() if t.height > 0 else Z[m].min()
            Z[m] = base + t.height
    verts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    g = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = g[:-1, :-1].ravel(), g[:-1, 1:].ravel(), g[1:, 1:].ravel(), g[1:, :-1].ravel()
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
    for (ux, uy) in scene.ugvs:
        cyl = o3d.geometry.TriangleMesh.create_cylinder(scene.ugv_radius_m, scene.ugv_height_m, 32)
        cyl.translate((ux, uy, scene.ugv_height_m / 2))
        rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(cyl))
    return rs


def intrinsics(width: int = 848, height: int = 480, hfov_deg: float = 87.0) -> np.ndarray:
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


T_UAV_CAMERA = transform(R_BODY_DOWNCAM, (0.05, 0.0, -0.03))


def uav_pose(x: float, y: float, z: float = 1.25, yaw: float = 0.0,
             roll: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    return transform(Rotation.from_euler("xyz", (roll, pitch, yaw)), (x, y, z))


def render_depth(rs: o3d.t.geometry.RaycastingScene, T_map_uav: np.ndarray, K: np.ndarray,
                 shape: tuple[int, int] = (480, 848), *, rng: np.random.Generator,
                 s: float = 0.10, correlated: float = 0.3, invalid: float = 0.01) -> np.ndarray:
    """uint16 depth [mm] (H, W), zeros invalid, from the camera at T_map_uav @ T_UAV_CAMERA."""
    H, W = shape
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    T = T_map_uav @ T_UAV_CAMERA
    d_map = d_cam.reshape(-1, 3) @ T[:3, :3].T
    rays = np.concatenate([np.broadcast_to(T[:3, 3], d_map.shape), d_map], 1).astype(np.float32)
    z = rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(H, W).astype(np.float64)
    hit = np.isfinite(z)
    z = np.where(hit, z, 0.0)
    sigma = z ** 2 * s / (K[0, 0] * BASELINE_M)
    # the correlated part: a smooth field of unit RMS scaled by the local sigma
    coarse = rng.normal(size=(max(H // 40, 2), max(W // 40, 2))).astype(np.float32)
    smooth = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC)
    smooth /= max(float(smooth.std()), 1e-9)
    z = z + sigma * (math.sqrt(1 - correlated ** 2) * rng.normal(size=z.shape) + correlated * smooth)
    mm = np.round(z * 1000.0)
    mm[~hit | (rng.random(z.shape) < invalid) | (mm <= 0)] = 0
    return mm.astype(np.uint16)


def straight_poses(start: tuple[float, float], end: tuple[float, float], *, speed: float = 0.10,
                   z: float = 1.25, rate_hz: float = 100.0, tilt_rad: float = 0.0) -> tuple[PoseBuffer, float]:
    """A UAV pose buffer along a straight line at `speed` [m/s]; returns (buffer, duration [s])."""
    dist = math.dist(start, end)
    T = dist / speed
    buf = PoseBuffer(max_age_s=1e6)
    n = int(T * rate_hz) + 1
    for k in range(n + 1):
        t = k / rate_hz
        a = min(t / T, 1.0) if T > 0 else 1.0
        x = start[0] + a * (end[0] - start[0])
        y = start[1] + a * (end[1] - start[1])
        buf.insert(t, uav_pose(x, y, z, pitch=tilt_rad))
    return buf, T
