"""The UAV's downward D435i-like camera: colour and depth images ray cast from the World.

Both cameras are pinholes (no distortion) with square pixels, principal point at the image centre
((W-1)/2, (H-1)/2: OpenCV's pixel-centre convention) and an optical frame z forward, x right,
y down, mounted looking straight down (`R_BODY_DOWNCAM`). The depth optical centre sits at
`camera.mount_xyz_m` in uav/base_link; the colour one `camera.color_offset_m` from it along the
image x, like the D435i's RGB sensor beside its left imager.

Rendering is exact and cheap at full resolution (see `cast_image`): the corners of a grid of
tiles are ray cast, a tile whose corners lie on one plane of one surface is filled from that
plane's equation (exact for a pinhole), and only the other tiles (edges, curved or small things)
are cast pixel by pixel. On the survey scenes that casts 7 to 10 % of the rays and renders 10 to
20 times faster than casting every pixel (bench/sim.py). Things narrower than one tile's footprint
(`render_tile_px * Z / f`: 1.1 cm at 1.25 m for depth) could fall between the corners; set
`render_tile_px = 1` to cast every pixel.

Colour: albedo by surface kind and a Lambert term, ArUco markers textured from
`cv2.aruco.generateImageMarker` (white quiet zone on the marker board), then optical blur,
exposure jitter, shot and read noise; uint8 grayscale (or BGR).

Depth: Z along the optical axis in metres, float32, 0 = invalid (like a RealSense depth frame
scaled by its depth unit). Noise after DESIGN section 4: RMS `Z^2 s / (f_px B)`, a share of its
variance spatially correlated (a smooth random field per frame), 1 mm quantisation; invalid pixels
from random dropout, depth edges, oblique surfaces and the range limits.

Every frame carries its capture stamp and the time it reaches the ground station (`delivered_s`,
from a seeded latency model): the thesis's localization error comes mostly from processing a
frame with the UAV pose of its arrival instead of its capture.
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from app.config import CameraConfig, SimCameraConfig
from app.site import camera_mounts
from app.sim.realism import CameraErrors
from app.sim.world import BOARD_SIZE_M, FLOOR, MARKER, MARKER_SIZE_M, OBSTACLE, PIT, UGV, WALL, World
from pipeline.frames import invert, transform

log = logging.getLogger(__name__)

# Light for the Lambert term, in map: from above, a little oblique so box sides differ from tops.
LIGHT_MAP = np.array([0.35, 0.2, 1.0]) / np.linalg.norm([0.35, 0.2, 1.0])
AMBIENT = 0.35
PLANE_TOL_M = 5e-4  # tile corners within this of one plane: the tile is filled from the plane
TEXELS_PER_BIT = 8

# Albedo (B, G, R in 0..1) by surface kind: grey floor, dark pits, light ribbon walls, white
# obstacles (the thesis's boxes), dark TurtleBot3 plates; markers are textured.
ALBEDO_BGR = {FLOOR: (0.50, 0.52, 0.55), PIT: (0.12, 0.12, 0.12), WALL: (0.80, 0.82, 0.82),
              OBSTACLE: (0.90, 0.90, 0.90), UGV: (0.16, 0.16, 0.17), MARKER: (1.0, 1.0, 1.0)}
MISS_ALBEDO = 0.0


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """3x3 pinhole K for square pixels and the principal point at the image centre."""
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """A cv2.aruco predefined dictionary by name (config `localization.dictionary`)."""
    if not hasattr(cv2.aruco, name):
        raise ValueError(f"unknown ArUco dictionary {name!r}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


@dataclass
class ImageHits:
    """Per-pixel results of :meth:`PinholeRays.cast_image`, all (H, W).

    Cast with `depth=False` (colour), `z` and `lambert` are only filled on the pixels cast one by
    one (`cast_pixels`) and `cos_incidence` is None: colour shades plane-filled tiles per tile.
    """

    z: np.ndarray  # float32 [m] depth along the optical axis; inf where nothing was hit
    surface: np.ndarray  # int32 index into World.surfaces, -1 for no hit
    cos_incidence: np.ndarray | None  # float32 |n . ray| (1: seen head-on)
    lambert: np.ndarray  # float32 max(0, n . LIGHT_MAP) with n facing the camera
    cast_fraction: float = 1.0  # share of the pixels that were ray cast one by one
    rays: "PinholeRays | None" = None
    # tiled casts: per tile (ntr, ntc) the surface and Lambert term of the plane-filled tiles,
    # and the (rows, cols) of the pixels cast one by one
    tile_surface: np.ndarray | None = None
    tile_lambert: np.ndarray | None = None
    cast_pixels: tuple[np.ndarray, np.ndarray] | None = None


class PinholeRays:
    """Pixel rays of a pinhole camera and exact tiled ray casting of a World through them.

    Tiles are `tile` x `tile` pixels; tile (i, j) holds pixels [i t, i t + t) x [j t, j t + t)
    and its corners are the pixels (i t, j t) .. (min(i t + t, H - 1), min(j t + t, W - 1)).
    """

    def __init__(self, K: np.ndarray, width: int, height: int, *, tile: int):
        self.K, self.width, self.height, self.tile = K, width, height, max(int(tile), 1)
        self.xn = ((np.arange(width) - K[0, 2]) / K[0, 0]).astype(np.float32)  # (W,) x/z
        self.yn = ((np.arange(height) - K[1, 2]) / K[1, 1]).astype(np.float32)  # (H,) y/z
        t = self.tile
        self.ntr, self.ntc = -(-height // t), -(-width // t)
        self.rows = np.minimum(np.arange(self.ntr + 1) * t, height - 1)
        self.cols = np.minimum(np.arange(self.ntc + 1) * t, width - 1)
        self.tile_of_row = np.arange(height) // t
        self.tile_of_col = np.arange(width) // t
        self.norm = np.sqrt(self.xn[None, :] ** 2 + self.yn[:, None] ** 2 + 1.0).astype(np.float32)
        self._last: tuple[tuple, World, ImageHits] | None = None  # cast_image's last (key, world, hits)

    def _expand(self, a: np.ndarray) -> np.ndarray:
        """Per-tile (ntr, ntc) values to per-pixel (H, W)."""
        return a.take(self.tile_of_row, 0).take(self.tile_of_col, 1)

    def _tile_pixels(self, ti: np.ndarray, tj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of every pixel in tiles (ti, tj)."""
        t = self.tile
        dr, dc = np.divmod(np.arange(t * t), t)
        r = (ti[:, None] * t + dr[None, :]).ravel()
        c = (tj[:, None] * t + dc[None, :]).ravel()
        keep = (r < self.height) & (c < self.width)
        return r[keep], c[keep]

    def _cast(self, world: World, T_map_camera: np.ndarray, r: np.ndarray, c: np.ndarray):
        """Cast the rays of pixels (r, c): Z, surface, map normals facing the camera, cos_inc."""
        d = np.stack([self.xn[c], self.yn[r], np.ones(len(r), np.float32)], 1)
        d /= self.norm[r, c][:, None]
        R, o = T_map_camera[:3, :3].astype(np.float32), T_map_camera[:3, 3]
        dm = d @ R.T
        rays = np.empty((len(r), 6), np.float32)
        rays[:, :3], rays[:, 3:] = o, dm
        hits = world.cast(rays)
        z = hits.t_hit * d[:, 2]
        n = hits.normal
        nd = np.einsum("ij,ij->i", n, dm)
        n = n * np.where(nd > 0, -1.0, 1.0).astype(np.float32)[:, None]
        return z, hits.surface, n, np.abs(nd)

    def cast_image(self, world: World, T_map_camera: np.ndarray, *, depth: bool = True) -> ImageHits:
        """Ray cast every pixel from the camera pose `T_map_camera` (optical frame, in map).

        `depth=False` leaves Z, Lambert and incidence of plane-filled pixels uncomputed (see
        ImageHits): colour shades whole tiles at once. The same pose in the same World as the
        last cast (a landed UAV, whose frames keep the preflight's camera check alive while the
        console idles) gets that cast again, read-only: the same hits, none of the work.
        """
        key = (np.asarray(T_map_camera, float).tobytes(), depth, world.revision)
        if self._last is not None and self._last[0] == key and self._last[1] is world:
            return self._last[2]
        hits = self._cast_image(world, T_map_camera, depth=depth)
        for a in (hits.z, hits.surface, hits.cos_incidence, hits.lambert, hits.tile_surface, hits.tile_lambert):
            if a is not None:
                a.flags.writeable = False
        self._last = (key, world, hits)
        return hits

    def _cast_image(self, world: World, T_map_camera: np.ndarray, *, depth: bool) -> ImageHits:
        H, W = self.height, self.width
        light = LIGHT_MAP.astype(np.float32)
        if self.tile == 1:
            r, c = np.divmod(np.arange(H * W), W)
            z, s, n, ci = self._cast(world, T_map_camera, r, c)
            lam = np.maximum(n @ light, 0.0)
            return ImageHits(z.reshape(H, W), s.reshape(H, W), ci.reshape(H, W), lam.reshape(H, W), rays=self)
        rr, cc = np.meshgrid(self.rows, self.cols, indexing="ij")
        zc, sc, nc, _ = self._cast(world, T_map_camera, rr.ravel(), cc.ravel())
        hr, wc = rr.shape
        zc, sc, nc = zc.reshape(hr, wc), sc.reshape(hr, wc), nc.reshape(hr, wc, 3)
        # corner hit points in the camera frame; each tile's plane n . p = h from its first corner
        zf = np.where(sc >= 0, zc, 0.0).astype(np.float32)
        pc = np.stack([self.xn[cc] * zf, self.yn[rr] * zf, zf], -1)
        n_cam = nc @ T_map_camera[:3, :3].astype(np.float32)  # R^T n
        n0, s0 = n_cam[:-1, :-1], sc[:-1, :-1]
        h0 = np.einsum("ijk,ijk->ij", n0, pc[:-1, :-1])
        uniform = np.ones(s0.shape, bool)
        for dr, dc in ((0, 1), (1, 0), (1, 1)):
            sk = sc[dr:hr - 1 + dr, dc:wc - 1 + dc]
            off = np.abs(np.einsum("ijk,ijk->ij", n0, pc[dr:hr - 1 + dr, dc:wc - 1 + dc]) - h0)
            uniform &= (sk == s0) & ((s0 < 0) | (off < PLANE_TOL_M))
        h0 = np.where(s0 >= 0, h0, np.inf).astype(np.float32)  # a miss: Z = inf / 1
        n0 = np.where((s0 >= 0)[..., None], n0, np.float32([0.0, 0.0, 1.0]))
        surface = self._expand(s0)
        lam0 = np.maximum(nc[:-1, :-1] @ light, 0.0)
        if depth:
            lam = self._expand(lam0)
            # the plane through the pixel ray p = Z (xn, yn, 1)
            with np.errstate(divide="ignore", invalid="ignore"):
                denom = (self._expand(n0[..., 0]) * self.xn[None, :] + self._expand(n0[..., 1]) * self.yn[:, None]
                         + self._expand(n0[..., 2]))
                hp = self._expand(h0)
                z = hp / denom
                ci = np.abs(hp) / (z * self.norm)
            z[np.isnan(z)] = np.inf
            ci[~np.isfinite(ci)] = 0.0
        else:
            z = np.empty((H, W), np.float32)
            lam = np.empty((H, W), np.float32)
            ci = None
        ti, tj = np.nonzero(~uniform)
        r, c = self._tile_pixels(ti, tj)
        if len(r):
            zk, sk, nk, cik = self._cast(world, T_map_camera, r, c)
            z[r, c], surface[r, c], lam[r, c] = zk, sk, np.maximum(nk @ light, 0.0)
            if ci is not None:
                ci[r, c] = cik
        return ImageHits(z, surface, ci, lam, cast_fraction=(len(r) + hr * wc) / (H * W), rays=self,
                         tile_surface=s0, tile_lambert=lam0, cast_pixels=(r, c))

    def project(self, T_camera_x: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) points in frame x to (N, 2) pixel coordinates (u right, v down) and (N,) Z [m]."""
        p = points @ T_camera_x[:3, :3].T + T_camera_x[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = p[:, :2] / p[:, 2:3] * np.diag(self.K)[:2] + self.K[:2, 2]
        return uv, p[:, 2]


def mount_transforms(config: CameraConfig, error_deg: tuple[float, float, float] | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(T_uav_color, T_uav_depth): the optical frames in uav/base_link, looking straight down.

    Nominal (what the frames report and a ground station assumes), or the true ones, turned by the
    mount's misalignment `error_deg` (`sim.camera.mount_error_deg`: roll, pitch, yaw about the body axes)."""
    T_uav_color, T_uav_depth = camera_mounts(config)
    if error_deg is None:
        return T_uav_color, T_uav_depth
    # the misalignment turns the mount about uav/base_link's axes at the mount point
    R_err = transform(Rotation.from_euler("xyz", error_deg, degrees=True).as_matrix(), (0.0, 0.0, 0.0))
    T_err = transform(np.eye(3), config.mount_xyz_m) @ R_err @ transform(np.eye(3), -np.asarray(config.mount_xyz_m))
    return T_err @ T_uav_color, T_err @ T_uav_depth


class Latency:
    """Capture-to-delivery delay [s]: a mean, a slow wander and a per-frame jitter.

    delay(t) = mean * exp(w g(t) - w^2 / 2) + jitter * N(0, 1), clipped at zero, where g is a
    unit-variance sum of three sinusoids with periods of 20 to 120 s and phases drawn once from
    `seed`: the link's delay changes over a flight (log-normal: it spikes up, never to zero), so
    runs differ, yet a frame's delay depends only on its capture time and its own draw (skipping
    frames changes nothing).
    """

    def __init__(self, mean_s: float, jitter_s: float, wander: float, seed: int | tuple[int, ...]):
        g = np.random.default_rng(seed)
        self.mean_s, self.jitter_s, self.wander = mean_s, jitter_s, wander
        self._omega = 2 * np.pi / g.uniform(20.0, 120.0, 3)
        self._phase = g.uniform(0, 2 * np.pi, 3)

    def slow(self, t_s: float) -> float:
        """The delay [s] at time t_s without the per-frame jitter."""
        g = math.sqrt(2 / 3) * float(np.sin(self._omega * t_s + self._phase).sum())
        return self.mean_s * math.exp(self.wander * g - self.wander ** 2 / 2)

    def __call__(self, t_s: float, rng: np.random.Generator) -> float:
        return max(0.0, self.slow(t_s) + self.jitter_s * float(rng.standard_normal()))


@dataclass
class ColorFrame:
    """A colour image as the ground station receives it (frame `uav/camera_color_optical`)."""

    stamp_s: float  # capture time [s] on the simulation clock
    image: np.ndarray  # (H, W) uint8 grayscale, or (H, W, 3) uint8 BGR
    K: np.ndarray  # (3, 3) intrinsics; no distortion
    T_uav_camera: np.ndarray  # (4, 4) optical frame in uav/base_link
    delivered_s: float  # arrival at the ground station [s]
    index: int = 0  # frame counter of this camera (skipped frames count)
    truth_T_map_uav: np.ndarray | None = None  # true UAV pose at capture: for evaluation only
    frame_id: str = "uav/camera_color_optical"

    @property
    def dist_coeffs(self) -> np.ndarray:
        return np.zeros(5)


@dataclass
class DepthFrame:
    """A depth image as the ground station receives it (frame `uav/camera_depth_optical`)."""

    stamp_s: float  # capture time [s]
    depth: np.ndarray  # (H, W) float32 Z along the optical axis [m]; 0 = invalid
    K: np.ndarray  # (3, 3)
    T_uav_camera: np.ndarray  # (4, 4)
    delivered_s: float  # arrival at the ground station [s]
    index: int = 0
    truth_T_map_uav: np.ndarray | None = None  # true UAV pose at capture: for evaluation only
    frame_id: str = "uav/camera_depth_optical"


class _NoiseBank:
    """Pre-drawn standard normals; a frame takes a random slice with a random sign.

    Drawing a million normals costs ~10 ms on the target machine, more than the ray cast; a
    slice at a random offset of a bank four frames long is iid within the frame and costs 0.3 ms.
    """

    def __init__(self, n: int, seed: int):
        self._n = n
        self._bank = np.random.default_rng(seed).standard_normal(4 * n, dtype=np.float32)

    def draw(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        normals, sign = self.slice(rng, shape)
        return normals * np.float32(sign)

    def slice(self, rng: np.random.Generator, shape: tuple[int, ...]) -> tuple[np.ndarray, float]:
        """A read-only view of the bank and the sign to apply (the same draws as `draw`, no copy)."""
        start = int(rng.integers(0, len(self._bank) - self._n + 1))
        sign = 1.0 if rng.random() < 0.5 else -1.0
        return self._bank[start:start + self._n].reshape(shape), sign


class _Camera(ABC):
    """`errors`: the run's mount and intrinsics errors (app/sim/realism.py); None: the fixed
    `model.mount_error_deg` alone."""

    def __init__(self, world: World, config: CameraConfig, model: SimCameraConfig, width: int, height: int,
                 hfov_deg: float, mount_index: int, noise_seed: int, latency: Latency, errors: CameraErrors | None):
        self.world = world
        self.model = model  # the sensor's imperfections; `config` only places and sizes it
        errors = errors or CameraErrors(mount_deg=model.mount_error_deg)
        self.K = intrinsics(width, height, hfov_deg)  # nominal: the camera_info frames report
        self.K_true = (errors.color if mount_index == 0 else errors.depth).applied(self.K)  # what renders
        self.width, self.height = width, height
        # mount_index: 0 colour, 1 depth (see mount_transforms)
        self.T_uav_camera = mount_transforms(config)[mount_index]  # nominal: what frames report
        self.T_uav_camera_true = mount_transforms(config, errors.mount_deg)[mount_index]  # what renders
        self.rays = PinholeRays(self.K_true, width, height, tile=model.render_tile_px)
        self._noise = _NoiseBank(width * height, noise_seed)
        self.latency = latency

    def T_map_camera(self, T_map_uav: np.ndarray) -> np.ndarray:
        """True optical frame pose in map for a UAV pose (with the mount misalignment)."""
        return T_map_uav @ self.T_uav_camera_true

    def frame(self, stamp_s: float, T_map_uav: np.ndarray, rng: np.random.Generator, *,
              index: int = 0) -> "ColorFrame | DepthFrame":
        """Render at the true UAV pose `T_map_uav` captured at `stamp_s`, with its delivery time."""
        return self.expose(stamp_s, T_map_uav, rng, index=index, delivered_s=stamp_s + self.latency(stamp_s, rng))

    @abstractmethod
    def expose(self, stamp_s: float, T_map_uav: np.ndarray, rng: np.random.Generator, *, index: int,
               delivered_s: float) -> "ColorFrame | DepthFrame":
        """The frame captured at `stamp_s` from the true UAV pose, its delivery time already drawn:
        `rng` is the frame's stream after that draw (`frame` draws it first), so the simulator can
        schedule the delivery at capture and render later, elsewhere (app/sim/render.py)."""


class ColorCamera(_Camera):
    """D435i RGB: renders what the world looks like, markers textured on, with sensor effects."""

    def __init__(self, world: World, config: CameraConfig, model: SimCameraConfig = SimCameraConfig(), *,
                 dictionary: str = "DICT_5X5_1000", noise_seed: int = 0, errors: CameraErrors | None = None):
        super().__init__(world, config, model, config.color_width, config.color_height, config.color_hfov_deg,
                         0, noise_seed, Latency(model.color_latency_s, model.color_latency_jitter_s,
                                                model.color_latency_wander, (noise_seed, 1)), errors)
        k = model.color_shading_scale
        wl, hl = -(-self.width // k), -(-self.height // k)
        K = self.K_true
        Kl = K.copy()  # same rays, fewer of them: cv2.resize's pixel-centre convention
        Kl[0, 0], Kl[1, 1] = K[0, 0] * wl / self.width, K[1, 1] * hl / self.height
        Kl[0, 2], Kl[1, 2] = (K[0, 2] + 0.5) * wl / self.width - 0.5, (K[1, 2] + 0.5) * hl / self.height - 0.5
        self._shading_rays = self.rays if k == 1 else PinholeRays(Kl, wl, hl, tile=model.render_tile_px)
        d = aruco_dictionary(dictionary)
        bits = d.markerSize + 2
        self._textures = {}
        for name, mid in world.marker_ids.items():
            tex = cv2.aruco.generateImageMarker(d, mid, bits * TEXELS_PER_BIT)
            self._textures[name] = tex.astype(np.float32) / 255.0
        kinds = np.array([s.kind for s in world.surfaces])
        self._albedo = np.array([ALBEDO_BGR[k] for k in kinds] + [(MISS_ALBEDO,) * 3], np.float32)
        self._grey = self._albedo @ np.array([0.114, 0.587, 0.299], np.float32)
        self._marker_surf = {s.name: i for i, s in enumerate(world.surfaces) if s.kind == MARKER}
        self._ugv_surf = {s.name: i for i, s in enumerate(world.surfaces) if s.kind == UGV}

    def markers_in_view(self, T_map_camera: np.ndarray, *, margin_px: float = 0.0) -> list[str]:
        """UGV names whose whole marker projects inside the image (ignores occlusion): a cheap
        test for skipping frames that cannot contain a detection."""
        T_cam_map = invert(T_map_camera)
        s = MARKER_SIZE_M / 2
        quad = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]])
        out = []
        for name in self.world.ugv_poses:  # the robots in the World now
            uv, z = self.rays.project(T_cam_map @ self.world.T_map_marker(name), quad)
            if (z > 0).all() and (uv >= -margin_px).all() and (uv[:, 0] <= self.width - 1 + margin_px).all() \
                    and (uv[:, 1] <= self.height - 1 + margin_px).all():
                out.append(name)
        return out

    def render(self, T_map_camera: np.ndarray, rng: np.random.Generator, *, bgr: bool | None = None) -> np.ndarray:
        """The image seen from the optical frame pose `T_map_camera`: (H, W) or (H, W, 3) uint8."""
        bgr = self.model.color_bgr if bgr is None else bgr
        albedo = self._albedo if bgr else self._grey
        img = self._radiance(self._shading_rays.cast_image(self.world, T_map_camera, depth=False), albedo)
        if img.shape[:2] != (self.height, self.width):
            img = cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_LINEAR)
        T_cam_map = invert(T_map_camera)
        for name in [n for n in self._textures if n in self.world.ugv_poses]:  # one out of the World shows nothing
            self._paint_marker(img, name, T_map_camera, T_cam_map, albedo)
        return self._sensor(img, rng)

    def _radiance(self, hits: ImageHits, albedo: np.ndarray) -> np.ndarray:
        """Albedo times Lambert shading: per tile where the tile is one plane, else per pixel."""
        if hits.tile_surface is None:
            return _shaded(albedo, hits.surface, hits.lambert)
        img = hits.rays._expand(_shaded(albedo, hits.tile_surface, hits.tile_lambert).astype(np.float32))
        r, c = hits.cast_pixels
        img[r, c] = _shaded(albedo, hits.surface[r, c], hits.lambert[r, c])
        return img

    def _paint_marker(self, img: np.ndarray, name: str, T_map_camera: np.ndarray, T_cam_map: np.ndarray,
                      albedo: np.ndarray) -> None:
        """Render the window around a marker's board at full resolution, marker textured on.

        Every pixel of the window is ray cast, so occlusion is exact: only pixels whose ray hits
        the marker, or its robot's board top, show the texture or the white quiet zone.
        """
        half_b = BOARD_SIZE_M / 2
        board = np.array([[-half_b, -half_b, 0], [half_b, -half_b, 0], [half_b, half_b, 0], [-half_b, half_b, 0]])
        T_map_marker = self.world.T_map_marker(name)
        uv, zb = self.rays.project(T_cam_map @ T_map_marker, board)
        if (zb <= 0).any():
            return
        c0, r0 = np.maximum(np.floor(uv.min(0)).astype(int) - 2, 0)
        c1 = min(int(np.ceil(uv[:, 0].max())) + 3, self.width)
        r1 = min(int(np.ceil(uv[:, 1].max())) + 3, self.height)
        if c0 >= c1 or r0 >= r1:
            return
        rr, cc = np.mgrid[r0:r1, c0:c1]
        r, c = rr.ravel(), cc.ravel()
        z, surface, n, _ = self.rays._cast(self.world, T_map_camera, r, c)
        lam = np.maximum(n @ LIGHT_MAP.astype(np.float32), 0.0)
        val = _shaded(albedo, surface, lam)
        mine = np.flatnonzero((surface == self._marker_surf[name]) | (surface == self._ugv_surf[name]))
        zm = z[mine].astype(np.float64)
        p_cam = np.stack([self.rays.xn[c[mine]] * zm, self.rays.yn[r[mine]] * zm, zm, np.ones_like(zm)], 1)
        lx, ly, lz = (p_cam @ (invert(T_map_marker) @ T_map_camera)[:3].T).T
        on_board = (np.abs(lx) <= half_b) & (np.abs(ly) <= half_b) & (np.abs(lz) < 0.002)
        k, lx, ly = mine[on_board], lx[on_board], ly[on_board]
        if len(k) == 0:  # the robot is in the window but none of its board is visible
            return
        tex = self._textures[name]
        m = tex.shape[0]
        # texel centres at (i + 0.5) / m of the marker side; up on the printed image is +y;
        # outside the marker the border value 1.0 is the white board
        side = self.world.marker_size_m[name]  # as printed, not as the mission assumes
        paper = _sample(tex, (lx / side + 0.5) * m - 0.5, (0.5 - ly / side) * m - 0.5, outside=1.0)
        paper *= AMBIENT + (1 - AMBIENT) * lam[k]
        val[k] = paper[:, None] if val.ndim == 2 else paper
        img[r0:r1, c0:c1] = val.reshape((r1 - r0, c1 - c0) + img.shape[2:])

    def _sensor(self, radiance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Optics and sensor: blur, exposure, shot and read noise, 8-bit clipping (cv2 for speed)."""
        cfg = self.model
        img = radiance.astype(np.float32, copy=False)
        if cfg.color_blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), cfg.color_blur_px)
        gain = 255.0 * cfg.color_exposure * (1.0 + cfg.color_exposure_sd * float(rng.standard_normal()))
        # noise sigma [DN] = sqrt(read^2 + shot * signal), signal = gain * img >= 0; one cv2 pass
        # per step (a numpy expression here cost as much as the ray cast)
        sigma = cv2.sqrt(cv2.addWeighted(img, cfg.color_shot_noise * gain, img, 0.0, cfg.color_read_noise ** 2))
        planes = cv2.split(sigma) if img.ndim == 3 else [sigma]
        noise = []
        for p in planes:
            normals, sign = self._noise.slice(rng, img.shape[:2])
            noise.append(cv2.multiply(p, normals, scale=sign))
        noise = cv2.merge(noise) if img.ndim == 3 else noise[0]
        out = cv2.scaleAdd(img, gain, noise)
        return cv2.convertScaleAbs(cv2.max(out, 0.0))

    def expose(self, stamp_s: float, T_map_uav: np.ndarray, rng: np.random.Generator, *, index: int,
               delivered_s: float) -> ColorFrame:
        image = self.render(self.T_map_camera(T_map_uav), rng)
        return ColorFrame(stamp_s, image, self.K.copy(), self.T_uav_camera.copy(), delivered_s, index,
                          np.array(T_map_uav, float))


class DepthCamera(_Camera):
    """D435i depth: Z image with the stereo noise model and invalid pixels."""

    def __init__(self, world: World, config: CameraConfig, model: SimCameraConfig = SimCameraConfig(), *,
                 noise_seed: int = 1, errors: CameraErrors | None = None):
        super().__init__(world, config, model, config.depth_width, config.depth_height, config.depth_hfov_deg,
                         1, noise_seed, Latency(model.depth_latency_s, model.depth_latency_jitter_s,
                                                model.depth_latency_wander, (noise_seed, 1)), errors)

    @property
    def f_px(self) -> float:
        """The true focal length [px]: the stereo noise is the sensor's, whatever camera_info says."""
        return float(self.K_true[0, 0])

    def noise_rms(self, z: np.ndarray | float) -> np.ndarray | float:
        """Depth RMS error [m] at depth z [m]: Z^2 s / (f_px B)."""
        cfg = self.model
        return np.square(z) * cfg.depth_subpixel / (self.f_px * cfg.depth_baseline_m)

    def render_true(self, T_map_camera: np.ndarray) -> ImageHits:
        """The noiseless ray cast (ground truth for tests)."""
        return self.rays.cast_image(self.world, T_map_camera)

    def render(self, T_map_camera: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(H, W) float32 depth [m] from the optical frame pose `T_map_camera`; 0 = invalid."""
        cfg = self.model
        hits = self.rays.cast_image(self.world, T_map_camera)
        z = hits.z
        H, W = z.shape
        noise = self._noise.draw(rng, (H, W)) * np.float32(math.sqrt(1.0 - cfg.depth_correlated))
        if cfg.depth_outlier > 0:  # poor stereo matches: rare, independent, large
            noise.reshape(-1)[rng.integers(0, H * W, rng.binomial(H * W, cfg.depth_outlier))] *= \
                np.float32(cfg.depth_outlier_scale)
        if cfg.depth_correlated > 0:
            gh = max(2, int(math.ceil(H / cfg.depth_correlated_px)) + 1)
            gw = max(2, int(math.ceil(W / cfg.depth_correlated_px)) + 1)
            coarse = rng.standard_normal((gh, gw), dtype=np.float32)
            field = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC)
            field *= np.float32(math.sqrt(cfg.depth_correlated)) / max(float(field.std()), 1e-6)
            noise += field
        finite = np.isfinite(z)
        zf = np.where(finite, z, 0.0).astype(np.float32)
        if cfg.depth_window_px > 1:
            # stereo matching aggregates disparity over its window: relief under one disparity
            # step (Z^2 / (f B), 7 cm at 1.25 m) is smoothed, a larger depth edge is kept
            valid = zf[finite]
            step = float(np.median(valid)) ** 2 / (self.f_px * cfg.depth_baseline_m) if len(valid) else 1.0
            zf = cv2.bilateralFilter(zf, cfg.depth_window_px, step, cfg.depth_window_px)
        out = zf + noise * self.noise_rms(zf).astype(np.float32)
        if cfg.depth_quantum_m > 0:
            out = np.round(out / cfg.depth_quantum_m) * np.float32(cfg.depth_quantum_m)
        invalid = ~finite | (z < cfg.depth_min_m) | (z > cfg.depth_max_m)
        invalid |= hits.cos_incidence < math.cos(math.radians(cfg.depth_max_incidence_deg))
        out[invalid] = 0.0
        flat = out.reshape(-1)  # a view: dropouts written through it
        flat[rng.integers(0, H * W, rng.binomial(H * W, cfg.depth_dropout))] = 0.0
        if cfg.depth_edge_dropout > 0:
            edge = np.flatnonzero(_depth_edges(zf, cfg.depth_edge_m))
            flat[edge[rng.random(len(edge)) < cfg.depth_edge_dropout]] = 0.0
        return out

    def expose(self, stamp_s: float, T_map_uav: np.ndarray, rng: np.random.Generator, *, index: int,
               delivered_s: float) -> DepthFrame:
        depth = self.render(self.T_map_camera(T_map_uav), rng)
        return DepthFrame(stamp_s, depth, self.K.copy(), self.T_uav_camera.copy(), delivered_s, index,
                          np.array(T_map_uav, float))


def _shaded(albedo: np.ndarray, surface: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Radiance (0..1) of surfaces: albedo (per surface, grey or BGR) times ambient + Lambert."""
    shade = AMBIENT + (1 - AMBIENT) * lam
    return albedo[surface] * (shade[..., None] if albedo.ndim == 2 else shade)


def _sample(tex: np.ndarray, u: np.ndarray, v: np.ndarray, *, outside: float) -> np.ndarray:
    """Bilinear samples of a (n, n) texture at texel coordinates (u, v) (cv2.remap, whose maps
    must stay under 32767 per side: the samples go in rows of 1024)."""
    m = len(u)
    if not m:
        return np.zeros(0, np.float32)
    rows = -(-m // 1024)
    pad = rows * 1024 - m
    mu = np.pad(u.astype(np.float32), (0, pad)).reshape(rows, 1024)
    mv = np.pad(v.astype(np.float32), (0, pad)).reshape(rows, 1024)
    out = cv2.remap(tex, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=outside)
    return out.ravel()[:m]


def _depth_edges(z: np.ndarray, jump: float) -> np.ndarray:
    """Pixels whose depth differs from a 4-neighbour's by more than `jump` [m]."""
    edge = np.zeros(z.shape, bool)
    dv = np.abs(np.diff(z, axis=0)) > jump
    dh = np.abs(np.diff(z, axis=1)) > jump
    edge[1:] |= dv
    edge[:-1] |= dv
    edge[:, 1:] |= dh
    edge[:, :-1] |= dh
    return edge


def deproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) points in the optical frame from the valid pixels of a depth image."""
    r, c = np.nonzero(depth > 0)
    z = depth[r, c].astype(np.float64)
    return np.stack([(c - K[0, 2]) / K[0, 0] * z, (r - K[1, 2]) / K[1, 1] * z, z], 1)
