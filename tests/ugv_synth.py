"""A tiny 2D world for the UGV mapping, planning and exploration tests: walls as segments, an
exact ray-cast LiDAR (LDS-01 geometry) and ground-truth rasterisation on a GridMap."""

from __future__ import annotations

import numpy as np

from pipeline.frames import GridMap

ANGLES = np.radians(np.arange(360.0))  # LDS-01: 360 beams, 1 deg
RANGE_MIN, RANGE_MAX = 0.12, 3.5


def box_segments(lo, hi) -> list:
    (x0, y0), (x1, y1) = lo, hi
    return [((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))]


def arena(width: float, height: float, walls=()) -> np.ndarray:
    """(S, 2, 2) segments: the arena's boundary plus interior walls."""
    return np.array(box_segments((0.0, 0.0), (width, height)) + list(walls), dtype=float)


def lidar(segments: np.ndarray, x: float, y: float, yaw: float, *, noise_m: float = 0.0,
          rng: np.random.Generator | None = None) -> np.ndarray:
    """(360,) ranges [m] from the pose (x, y, yaw); inf for no return within RANGE_MAX."""
    a = ANGLES + yaw
    d = np.stack([np.cos(a), np.sin(a)], axis=1)  # (R, 2)
    p, q = segments[:, 0], segments[:, 1]  # (S, 2)
    e = q - p
    w = p - np.array([x, y])
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / den
        u = (w[None, :, 0] * d[:, None, 1] - w[None, :, 1] * d[:, None, 0]) / den
    ok = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    r = np.where(ok, t, np.inf).min(axis=1)
    if noise_m and rng is not None:
        r = r + rng.normal(0.0, noise_m, r.shape)
    r[(r < RANGE_MIN) | (r > RANGE_MAX)] = np.inf
    return r


def rasterize(segments: np.ndarray, grid: GridMap) -> np.ndarray:
    """(height, width) bool: cells a segment passes through (sampled at a tenth of a cell)."""
    out = np.zeros(grid.shape, dtype=bool)
    for p, q in segments:
        n = int(np.ceil(np.hypot(*(q - p)) / grid.resolution * 10)) + 1
        pts = p + np.linspace(0, 1, n)[:, None] * (q - p)
        rc = grid.world_to_cell(pts)
        rc = rc[grid.contains(rc)]
        out[rc[:, 0], rc[:, 1]] = True
    return out


def clearance(segments: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(N,) distance [m] from points (N, 2) to the nearest segment."""
    p, q = segments[:, 0], segments[:, 1]
    e = q - p
    t = np.clip(((xy[:, None] - p[None]) * e[None]).sum(-1) / (e * e).sum(-1)[None], 0, 1)
    closest = p[None] + t[..., None] * e[None]
    return np.hypot(*(xy[:, None] - closest).transpose(2, 0, 1)).min(axis=1)
