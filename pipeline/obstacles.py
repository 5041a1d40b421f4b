"""Obstacle isolation from the UAV depth cloud (thesis section 5.3); owned by the obstacle issue.

Two pipelines turn one depth frame into obstacle points in `map`:

- `thesis` (DESIGN section 7, thesis Algorithms 2 and 3): deproject every pixel, move the cloud
  to `map` with the *latest* UAV pose at processing time, drop points above `max_height_m`,
  voxel grid, Open3D RANSAC plane, DBSCAN, clusters under `min_cluster_points` dropped, and the
  cluster nearest each UGV deleted (KNN, no distance gate).
- `default`: the pose *at the frame's capture stamp*; the depth image block-averaged
  (`pixel_stride`) before deprojection, then averaged again per `voxel_m` column of a
  `GridMap` (the 2.5D height map a nadir camera really measures: ~13 pixels per 1 cm cell at
  1.25 m, so the per-cell noise is a third of the per-pixel noise); ground = an Open3D RANSAC
  plane fitted only to cells near z = 0 (the prior), corrected per `ground_cell_m` cell where
  the floor is not flat (`floor`: auto, flat, uneven); cells farther than `plane_threshold_m`
  from the ground are obstacles (above) or holes (below); DBSCAN on those cells; clusters backed by fewer than
  `min_cluster_points` depth pixels dropped; UGVs removed by their footprint with a distance
  gate. Cells seen within half the threshold of the ground are reported as free floor, so
  `pipeline.obstacle_map` can fuse hits and misses over frames.

Why the cell grid instead of Open3D's voxel filter (bench/obstacles.py, "stage costs", measures
both on one frame): block mean + per-column mean are a resize and a `np.bincount`, ~2 ms for
the frame, against ~40-75 ms for `voxel_down_sample` of its 400k points, and the columns are
what the costmap consumes anyway. Open3D still does what it is good at here: RANSAC and DBSCAN
on the few thousand cells left (its DBSCAN is ~10x faster than scikit-learn's weighted one on
them, hence the approximate core test in `_dbscan_cells`).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
import open3d as o3d

from pipeline.frames import GridMap, PoseBuffer
from pipeline.params import param

log = logging.getLogger(__name__)

Timer = Callable[[], float]  # seconds, for timing stages: pipeline/ reads no clock itself


def _no_timer() -> float:
    return 0.0

MAX_RANGE_M = 10.0  # depth beyond this is not a D435i measurement
GROUND_MAX_TILT_RAD = math.radians(15.0)  # a fitted "floor" steeper than this is rejected
_STRIP_PX = 64  # depth rows per pass of _block_mean (848-pixel rows: ~200 kB per temporary)


@dataclass(frozen=True)
class ObstacleParams:
    mode: str = param("default", choices=("default", "thesis"), doc="segmentation pipeline")
    voxel_m: float = param(0.01, unit="m", lo=0.002, hi=0.1,
                           doc="voxel grid (thesis) / height-map cell and fusion column (default)")
    plane_threshold_m: float = param(0.02, unit="m", lo=0.002, hi=0.1,
                                     doc="distance to the ground beyond which a point is an obstacle")
    ransac_n: int = param(3, lo=3, hi=10, doc="points per RANSAC sample")
    ransac_iterations: int = param(100, lo=1, hi=10000, doc="RANSAC iterations")
    ransac_probability: float = param(1.0, lo=0.5, hi=1.0,
                                      doc="thesis: RANSAC stops early once this sure of its plane (Open3D's "
                                          "default 0.99999999); 1 runs every iteration")
    max_height_m: float = param(0.2, unit="m", lo=0.01, hi=5.0, doc="points above are dropped")
    dbscan_eps_m: float = param(0.03, unit="m", lo=0.002, hi=0.5, doc="DBSCAN neighbourhood")
    dbscan_min_points: int = param(10, lo=1, hi=1000,
                                   doc="DBSCAN core point count (default: in depth pixels)")
    min_cluster_points: int = param(50, lo=1, hi=100000,
                                    doc="smaller clusters are noise (thesis: voxels; default: depth pixels)")
    # default pipeline
    pixel_stride: int = param(2, lo=1, hi=8, doc="default: depth block-averaged over stride x stride pixels")
    edge_std_m: float = param(0.02, unit="m", lo=0.001, hi=1.0,
                              doc="default: a depth block spreading more than this x Z^2 [m] straddles "
                                  "an edge and is dropped (no flying pixels)")
    ground_prior_m: float = param(0.06, unit="m", lo=0.005, hi=1.0,
                                  doc="default: the floor is sought within this of z = 0 in map")
    ground_ransac_iterations: int = param(30, lo=1, hi=10000,
                                          doc="default: RANSAC iterations (the prior leaves few outliers)")
    floor: str = param("auto", choices=("auto", "flat", "uneven"),
                       doc="default: one ground plane, a local ground height per ground cell, or "
                           "auto (local only where the floor is not flat)")
    ground_cell_m: float = param(0.10, unit="m", lo=0.02, hi=2.0,
                                 doc="default, uneven floor: cell of the local ground height map")
    ugv_margin_m: float = param(0.03, unit="m", lo=0.0, hi=0.5,
                                doc="default: grown UGV footprint whose points are removed")
    ugv_gate_m: float = param(0.05, unit="m", lo=0.0, hi=0.5,
                              doc="default: a cluster touching the grown UGV footprint and wholly within "
                                  "this beyond it is the UGV's rim (pose error, edge pixels) and is removed")
    ugv_radius_m: float = param(0.105, unit="m", lo=0.01, hi=2.0, doc="UGV footprint radius (TurtleBot3 Burger)")
    # fusion (pipeline/obstacle_map.py)
    fusion_hit: float = param(0.85, lo=0.01, hi=10.0, doc="default store: log-odds added per hit")
    fusion_miss: float = param(0.4, lo=0.0, hi=10.0, doc="default store: log-odds removed per free view")
    fusion_threshold: float = param(2.0, lo=0.0, hi=20.0, doc="default store: log-odds of an obstacle column")
    fusion_max: float = param(3.5, lo=0.1, hi=50.0, doc="default store: log-odds clamp (how fast it can clear)")
    fusion_max_voxels: int = param(200000, lo=100, hi=10000000,
                                   doc="default store: cap on stored columns (weakest, then oldest evicted)")
    thesis_erase_radius_m: float = param(0.4, unit="m", lo=0.0, hi=5.0,
                                         doc="thesis store: stored points this close to a UGV are erased")


@dataclass(frozen=True)
class DepthFrame:
    """One depth image with what is needed to put it in `map`.

    depth: (H, W) float32 [m] or uint16 [mm]; 0, NaN, inf and negatives are invalid.
    K: (3, 3) pinhole intrinsics [px]. T_uav_camera: (4, 4) `uav/base_link` <- optical frame.
    stamp_s: capture time on the UAV pose buffer's clock.
    """
    depth: np.ndarray
    K: np.ndarray
    T_uav_camera: np.ndarray
    stamp_s: float


@dataclass(frozen=True)
class UgvFootprint:
    """A UGV's estimated centre in `map` [m] and its footprint radius [m]."""
    name: str
    x: float
    y: float
    radius_m: float | None = None  # None: ObstacleParams.ugv_radius_m


@dataclass(frozen=True)
class ObstacleCluster:
    """One obstacle (height_m > 0) or hole (height_m < 0) in `map`.

    center: (x, y) planar mean of the cluster's points [m]; bbox: (xmin, ymin, xmax, ymax) [m];
    height_m: height above the ground (90th percentile of its points), or depth below it
    (negative, 10th percentile) [m]; n_points:
    points (thesis) or columns (default) in it; xy: (M, 2) its points' planar positions [m].
    """
    label: int
    center: tuple[float, float]
    bbox: tuple[float, float, float, float]
    height_m: float
    n_points: int
    xy: np.ndarray = field(repr=False)

    @functools.cached_property
    def footprint(self) -> np.ndarray:
        """(K, 2) convex hull of the points [m], counter-clockwise (the bbox if degenerate)."""
        from scipy.spatial import ConvexHull, QhullError

        if len(self.xy) >= 3:
            try:
                return self.xy[ConvexHull(self.xy).vertices]
            except QhullError:  # collinear or duplicate points
                pass
        x0, y0, x1, y1 = self.bbox
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


@dataclass(frozen=True)
class FloorObservation:
    """Where one frame saw floor: `free[row, col]` on `grid` (a `map` GridMap); `seen` any data."""
    grid: GridMap
    free: np.ndarray
    seen: np.ndarray


LAYERS = ("ground", "kept", "too_small", "on_ugv", "above_cap")  # SegmentationLayers' fields, in drawing order


@dataclass(frozen=True)
class SegmentationLayers:
    """What one frame's segmentation made of its points, each layer (N, 3) float32 in `map` [m].

    The same run that feeds fusion fills it, so drawing it costs no second segmentation.
    ground: plane inliers (thesis: voxels; default: cells within `plane_threshold_m` of the
    local ground); kept: the obstacle and hole points that go to fusion (`ObstacleResult.points`);
    too_small: off the ground but dropped by DBSCAN (noise) or under `min_cluster_points`;
    on_ugv: off the ground but dropped as a UGV (its footprint, its gated rim, or the thesis's
    nearest cluster); above_cap: higher than `max_height_m` (default: per depth block, before
    the height map; thesis: per depth pixel, subsampled to at most `ABOVE_CAP_MAX` points).
    ground_height: (len(ground),) float32 signed height of each ground point above the ground
    (default: the local ground; thesis: the RANSAC plane) [m]: how near it came to the threshold.
    """
    ground: np.ndarray
    kept: np.ndarray
    too_small: np.ndarray
    on_ugv: np.ndarray
    above_cap: np.ndarray
    ground_height: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

    def sizes(self) -> dict[str, int]:
        """Points per layer, in `LAYERS` order."""
        return {name: len(getattr(self, name)) for name in LAYERS}


ABOVE_CAP_MAX = 20000  # thesis: above-cap pixels kept for display (every k-th)


def _xyz(*cols: np.ndarray) -> np.ndarray:
    return np.stack(cols, axis=1).astype(np.float32, copy=False) if len(cols[0]) else np.zeros((0, 3), np.float32)


def _f32(points: np.ndarray) -> np.ndarray:
    return np.asarray(points, dtype=np.float32).reshape(-1, 3)


NO_LAYERS = SegmentationLayers(*(np.zeros((0, 3), np.float32) for _ in LAYERS))


@dataclass(frozen=True)
class ObstacleResult:
    """One frame's obstacles in `map`.

    points: (N, 3) [m]; labels: (N,) cluster label per point (index into `clusters`);
    heights: (N,) signed height above the local ground [m] (negative in holes);
    weights: (N,) depth pixels behind each point; floor: free-floor cells (default mode only);
    timings: stage -> seconds of processing; layers: every point of the frame by what became
    of it (ground, kept, dropped and why), for display.
    """
    mode: str
    stamp_s: float
    T_map_camera: np.ndarray
    points: np.ndarray
    labels: np.ndarray
    heights: np.ndarray
    weights: np.ndarray
    clusters: tuple[ObstacleCluster, ...]
    floor: FloorObservation | None
    timings: dict[str, float]
    layers: SegmentationLayers = NO_LAYERS
    ground_plane: tuple[float, float, float] | None = None  # the frame's floor z = a x + b y + c in map (default mode)


class NoPose(LookupError):
    """The UAV pose buffer cannot place this frame (empty, or the stamp outside its history)."""


# --- shared steps ----------------------------------------------------------------------------

def _depth_image(depth: np.ndarray) -> np.ndarray:
    """`depth` as an (H, W) uint16 [mm] or float [m] array, or ValueError."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be an (H, W) image, got shape {depth.shape}")
    if depth.dtype != np.uint16 and not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth dtype {depth.dtype}: must be uint16 [mm] or float [m]")
    return depth


def depth_to_metres(depth: np.ndarray) -> np.ndarray:
    """(H, W) uint16 [mm] or float [m] -> float32 [m] with every invalid pixel set to 0."""
    return _metres(_depth_image(depth))


def _metres(depth: np.ndarray) -> np.ndarray:
    """depth_to_metres of an image `_depth_image` accepted."""
    if depth.dtype == np.uint16:
        m: np.ndarray = depth.astype(np.float32)
        m *= np.float32(0.001)
        return m
    if depth.size == 0:  # OpenCV rejects some empty shapes
        return np.zeros(depth.shape, dtype=np.float32)
    # OpenCV thresholds in place: one image written instead of a numpy mask per comparison
    m = cv2.threshold(depth.astype(np.float32, copy=False), MAX_RANGE_M, 0.0, cv2.THRESH_TOZERO_INV)[1]
    cv2.patchNaNs(m, 0.0)  # NaN compares False, so the range test above leaves it
    return cv2.threshold(m, 0.0, 0.0, cv2.THRESH_TOZERO, dst=m)[1]


def _check_frame(frame: DepthFrame) -> None:
    K = np.asarray(frame.K)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K must be a finite (3, 3) pinhole matrix with fx, fy > 0, got {K!r}")
    if np.asarray(frame.T_uav_camera).shape != (4, 4):
        raise ValueError(f"T_uav_camera must be (4, 4), got {np.asarray(frame.T_uav_camera).shape}")


def deproject(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) depth [m] (0 invalid) -> (N, 3) points in the optical frame of the valid pixels."""
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u].astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)


def cluster_summaries(points: np.ndarray, labels: np.ndarray, heights: np.ndarray) -> tuple[ObstacleCluster, ...]:
    """Per-label summaries of (N, 3) `points` in map; labels < 0 are skipped."""
    if len(points) == 0:
        return ()
    # all clusters at once (a numpy call per cluster costs more than the few points in it)
    order = np.argsort(labels, kind="stable")
    lab = labels[order]
    cuts = np.flatnonzero(lab[1:] != lab[:-1]) + 1
    first, last = np.concatenate(([0], cuts)), np.concatenate((cuts, [len(lab)])) - 1
    xy = points[order, :2]
    lo, hi = np.minimum.reduceat(xy, first).tolist(), np.maximum.reduceat(xy, first).tolist()
    h = np.asarray(heights, dtype=float)
    srt = h[np.lexsort((h, labels))]  # each cluster's heights sorted, clusters in the same order
    # 90th percentile of the extreme side: the maximum of many noisy columns is biased up
    height = _percentile_sorted(srt, first, last, np.where(srt[last] >= -srt[first], 0.9, 0.1)).tolist()
    out = []
    for i, (k, a, b) in enumerate(zip(lab[first].tolist(), first.tolist(), (last + 1).tolist())):
        if k < 0:
            continue
        c = np.add.reduce(xy[a:b]) / (b - a)  # xy[a:b].mean(axis=0) without its Python layer
        out.append(ObstacleCluster(label=k, center=(float(c[0]), float(c[1])), bbox=(*lo[i], *hi[i]),
                                   height_m=height[i], n_points=b - a, xy=xy[a:b]))
    return tuple(out)


def _percentile_sorted(srt: np.ndarray, first: np.ndarray, last: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Per run srt[first:last + 1] (each sorted), its quantile q: np.percentile's default
    ("linear") arithmetic step for step, so the result is the same to the bit."""
    n = last - first + 1
    virtual = (n - 1) * q
    prev = np.floor(virtual)
    top = virtual >= n - 1  # numpy takes the last value and, from its index -1, gamma 1 + virtual
    prev[top] = -1
    gamma = virtual - prev
    a = srt[np.where(top, last, first + prev.astype(np.intp))]
    b = srt[np.where(top, last, first + prev.astype(np.intp) + 1)]
    diff = b - a
    return np.where(gamma >= 0.5, b - diff * (1 - gamma), a + diff * gamma)


def _empty(mode: str, stamp: float, T: np.ndarray, timings: dict, floor=None,
           layers: SegmentationLayers = NO_LAYERS) -> ObstacleResult:
    return ObstacleResult(mode=mode, stamp_s=stamp, T_map_camera=T, points=np.zeros((0, 3)),
                          labels=np.zeros(0, dtype=np.int64), heights=np.zeros(0), weights=np.zeros(0),
                          clusters=(), floor=floor, timings=timings, layers=layers)


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


# --- thesis ----------------------------------------------------------------------------------

def segment_thesis(frame: DepthFrame, poses: PoseBuffer, *, now_s: float,
                   ugvs: tuple[UgvFootprint, ...] = (), params: ObstacleParams = ObstacleParams(),
                   timer: Timer | None = None) -> ObstacleResult:
    """Thesis section 5.3 as published: latest transform, voxel, RANSAC, DBSCAN, KNN UGV removal."""
    _check_frame(frame)
    clock = timer or _no_timer
    t0 = clock()
    timings: dict[str, float] = {}
    try:
        _, T_map_uav = poses.latest(now_s)
    except LookupError as exc:
        raise NoPose(str(exc)) from None
    T = T_map_uav @ np.asarray(frame.T_uav_camera, dtype=float)
    pts = deproject(depth_to_metres(frame.depth), np.asarray(frame.K, dtype=float))
    pts = pts @ T[:3, :3].T + T[:3, 3]
    high = pts[:, 2] > params.max_height_m
    above = pts[high]
    above = _f32(above[::max(1, -(-len(above) // ABOVE_CAP_MAX))])
    pts = pts[~high]
    timings["deproject"] = clock() - t0
    if len(pts) < params.ransac_n:
        timings["total"] = clock() - t0
        return _empty("thesis", frame.stamp_s, T, timings, layers=dataclasses.replace(NO_LAYERS, above_cap=above))

    t = clock()
    pcd = _cloud(pts).voxel_down_sample(params.voxel_m)
    timings["voxel"] = clock() - t
    t = clock()
    ground, ground_h = np.zeros((0, 3)), np.zeros(0)
    if len(pcd.points) >= params.ransac_n:
        # probability 1: all `ransac_iterations` run, as the thesis states. With Open3D's default
        # (>= 0.16) it stops after ~7 samples on a floor-filled cloud and may keep a plane 2 cm
        # off at the image corners (bench/obstacles.py reports that variant too)
        plane, inliers = pcd.segment_plane(distance_threshold=params.plane_threshold_m,
                                       ransac_n=params.ransac_n, num_iterations=params.ransac_iterations,
                                       probability=params.ransac_probability)
        ground = np.asarray(pcd.points)[np.asarray(inliers, dtype=np.intp)]
        ground_h = (ground @ np.asarray(plane[:3]) + plane[3]) / np.linalg.norm(plane[:3])
        ground_h *= 1.0 if plane[2] >= 0 else -1.0  # up is up, whichever way Open3D's normal points
        pcd = pcd.select_by_index(inliers, invert=True)
    timings["plane"] = clock() - t

    t = clock()
    obst = np.asarray(pcd.points)
    labels = np.asarray(pcd.cluster_dbscan(eps=params.dbscan_eps_m, min_points=params.dbscan_min_points)) \
        if len(obst) else np.zeros(0, dtype=np.int64)
    keep = labels >= 0
    if keep.any():
        sizes = np.bincount(labels[keep])
        keep &= sizes[np.maximum(labels, 0)] >= params.min_cluster_points
    small = obst[~keep]
    obst, labels = obst[keep], labels[keep]
    timings["dbscan"] = clock() - t

    t = clock()
    on_ugv = np.zeros((0, 3))
    if len(obst) and ugvs:
        tree = o3d.geometry.KDTreeFlann(_cloud(obst))
        drop = set()
        for u in ugvs:
            _, idx, _ = tree.search_knn_vector_3d(np.array([u.x, u.y, 0.0]), 1)
            drop.add(int(labels[idx[0]]))
        keep = ~np.isin(labels, list(drop))
        on_ugv = obst[~keep]
        obst, labels = obst[keep], labels[keep]
    timings["ugv_removal"] = clock() - t
    _, labels = np.unique(labels, return_inverse=True)
    heights = obst[:, 2].copy()
    clusters = cluster_summaries(obst, labels, heights)
    layers = SegmentationLayers(ground=_f32(ground), kept=_f32(obst), too_small=_f32(small), on_ugv=_f32(on_ugv),
                                above_cap=above, ground_height=ground_h.astype(np.float32))
    timings["total"] = clock() - t0
    return ObstacleResult(mode="thesis", stamp_s=frame.stamp_s, T_map_camera=T, points=obst,
                          labels=labels.astype(np.int64), heights=heights, weights=np.ones(len(obst)),
                          clusters=clusters, floor=None, timings=timings, layers=layers)


# --- default ---------------------------------------------------------------------------------

def _block_mean(depth: np.ndarray, stride: int, edge_std_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean depth [m] of the valid pixels of each stride x stride block, and their count (0: no
    data); `depth` as in DepthFrame.

    A block whose depths spread more than `edge_std_m * Z^2` (Z in m: the stereo noise grows
    like Z^2) straddles a depth edge: its mean would be a "flying pixel" floating between the
    two surfaces, displaced along its ray, so it is dropped. At 1.25 m that is a jump of over
    ~6 cm (a box rim, a wall top, a UGV), far above the noise."""
    if stride == 1:
        d = depth_to_metres(depth)
        return d, (d > 0).astype(np.float32)
    depth = _depth_image(depth)
    H, W = depth.shape
    h, w = H // stride, W // stride
    if h == 0 or w == 0:
        return np.zeros((h, w), dtype=np.float32), np.zeros((h, w), dtype=np.float32)
    mean, frac, m2 = (np.empty((h, w), dtype=np.float32) for _ in range(3))
    # strips of the frame, so that the full-resolution temporaries stay in the cache (twice as
    # fast as whole images on one core); the blocks do not straddle strips, nothing changes
    step = max(1, _STRIP_PX // stride)
    for r0 in range(0, h, step):
        r1 = min(h, r0 + step)
        d = _metres(depth[r0 * stride:r1 * stride, :w * stride])
        full = cv2.threshold(d, 0.0, 1.0, cv2.THRESH_BINARY)[1]  # the valid mask, then the squares
        cv2.resize(full, (w, r1 - r0), dst=frac[r0:r1], interpolation=cv2.INTER_AREA)
        cv2.resize(np.multiply(d, d, out=full), (w, r1 - r0), dst=m2[r0:r1], interpolation=cv2.INTER_AREA)
        cv2.resize(d, (w, r1 - r0), dst=mean[r0:r1], interpolation=cv2.INTER_AREA)
    with np.errstate(divide="ignore", invalid="ignore"):
        mean /= frac
        m2 /= frac
        m2 -= mean * mean  # the variance
    ok = frac >= 0.5
    ok &= m2 <= np.square(np.float32(edge_std_m) * mean * mean)
    frac *= stride
    frac *= stride
    bad = ~ok
    mean[bad] = 0.0
    frac[bad] = 0.0
    return mean, frac


def _fit_ground_plane(cx: np.ndarray, cy: np.ndarray, cz: np.ndarray, params: ObstacleParams
                      ) -> np.ndarray | None:
    """Ground z = a x + b y + c from cells near z = 0: Open3D RANSAC, then least squares on inliers;
    None where no plane fits (too few cells, or too tilted: the caller takes z = 0).

    cx, cy, cz: the cells' centres and heights [m], in arrays of one shape (broadcast views
    welcome: only the sample is read); a NaN height is no data."""
    near = np.flatnonzero(np.abs(cz) < params.ground_prior_m)
    if len(near) < max(params.ransac_n, 10):
        log.debug("too few cells near z = 0 (%d): ground taken as z = 0", len(near))
        return None
    near = near[::max(1, len(near) // 1500)]  # RANSAC needs a sample, not the whole frame
    P = np.stack([np.take(cx, near), np.take(cy, near), np.take(cz, near)], axis=1)
    _, inl = _cloud(P).segment_plane(distance_threshold=params.plane_threshold_m / 2,
                                     ransac_n=params.ransac_n, num_iterations=params.ground_ransac_iterations,
                                     probability=1.0)
    A = P[np.asarray(inl)]
    if len(A) < 10:
        return None
    z = A[:, 2].copy()
    A[:, 2] = 1.0  # rows (x, y, 1)
    abc = np.linalg.lstsq(A, z, rcond=None)[0]
    if math.atan(math.hypot(abc[0], abc[1])) > GROUND_MAX_TILT_RAD:
        log.debug("fitted ground tilted %.1f deg: ground taken as z = 0",
                  math.degrees(math.atan(math.hypot(abc[0], abc[1]))))
        return None
    return abc


def _local_ground(resid: np.ndarray, params: ObstacleParams) -> np.ndarray | None:
    """Uneven floor: the ground height (h, w) of each column above the plane [m], or None when
    `floor = auto` finds the floor flat.

    resid: (h, w) column heights above the plane, NaN without data. A first estimate marks the
    columns off the ground by more than `plane_threshold_m`; those and their surroundings (one
    ground cell) are left out of the second, so an obstacle wider than a ground cell does not
    lift the ground under itself. `auto` keeps the plane when the ground cells' robust spread
    (1.4826 MAD) is under a quarter of the threshold: one plane is then exact for any obstacle
    size, while the local ground absorbs low obstacles wider than about two ground cells."""
    g = max(2, int(round(params.ground_cell_m / params.voxel_m)))
    cells = _ground_medians(resid, g, params)
    if params.floor == "auto":
        c = np.sort(cells[np.isfinite(cells)])
        if len(c) < 4:
            return None
        mad = np.sort(np.abs(c - _median_sorted(c)))
        if 1.4826 * _median_sorted(mad) < params.plane_threshold_m / 4:
            return None
    first = _ground_surface(cells, resid.shape, g, params)
    off = (np.abs(resid - first) > params.plane_threshold_m).astype(np.uint8)
    off = cv2.dilate(off, np.ones((2 * g + 1, 2 * g + 1), np.uint8)).astype(bool)
    return _ground_surface(_ground_medians(np.where(off, np.nan, resid), g, params), resid.shape, g, params)


def _median_sorted(a: np.ndarray) -> np.floating:
    """np.median of a sorted 1-D array, to the bit, without its generic machinery."""
    n = len(a)
    return (a[(n - 1) // 2] + a[n // 2]) / 2 if n % 2 == 0 else a[n // 2]


def _nanmedian_last(a: np.ndarray) -> np.ndarray:
    """Median over the last axis ignoring NaN (NaN where all are): np.nanmedian goes through
    masked arrays on small inputs, ~10x slower than a sort."""
    srt = np.sort(a, axis=-1).reshape(-1, a.shape[-1])  # NaN sort last
    n = srt.shape[1] - np.isnan(srt).sum(axis=1)
    rows = np.arange(len(srt))
    return (0.5 * (srt[rows, (n - 1) // 2] + srt[rows, n // 2])).reshape(a.shape[:-1])  # all NaN: NaN


def _ground_medians(resid: np.ndarray, g: int, params: ObstacleParams) -> np.ndarray:
    """Per g x g columns of the (h, w) `resid`, the median height of the near-ground columns
    (NaN where there are none)."""
    h, w = resid.shape
    hb, wb = -(-h // g), -(-w // g)
    pad = np.full((hb * g, wb * g), np.nan, dtype=np.float32)
    np.copyto(pad[:h, :w], resid, where=np.abs(resid) < params.ground_prior_m)
    s = max(1, g // 8)  # a median of ~64 columns per cell is plenty
    blocks = pad.reshape(hb, g, wb, g)[:, ::s, :, ::s].transpose(0, 2, 1, 3).reshape(hb, wb, -1)
    return _nanmedian_last(blocks)


def _ground_surface(coarse: np.ndarray, shape: tuple[int, int], g: int, params: ObstacleParams) -> np.ndarray:
    """The (h, w) ground from the cell medians: a cell off its neighbours' median by over half the
    threshold (an obstacle filling it) or without data takes that median; bilinear between cell
    centres."""
    h, w = shape
    hb, wb = coarse.shape
    ring = np.lib.stride_tricks.sliding_window_view(np.pad(coarse, 1, mode="edge"), (3, 3))
    nb = _nanmedian_last(ring.reshape(hb, wb, 9))
    fixed = np.where(np.isnan(coarse) | (np.abs(coarse - nb) > params.plane_threshold_m / 2), nb, coarse)
    fixed = np.nan_to_num(fixed, nan=0.0).astype(np.float32)
    fine = cv2.resize(fixed, (wb * g, hb * g), interpolation=cv2.INTER_LINEAR)
    return fine[:h, :w]


def segment_default(frame: DepthFrame, poses: PoseBuffer, *, ugvs: tuple[UgvFootprint, ...] = (),
                    params: ObstacleParams = ObstacleParams(), timer: Timer | None = None) -> ObstacleResult:
    """Our pipeline (module docstring): pose at the capture stamp, 2.5D cells, ground prior."""
    _check_frame(frame)
    clock = timer or _no_timer
    t0 = clock()
    timings: dict[str, float] = {}
    try:
        T_map_uav = poses.at(frame.stamp_s)
    except LookupError as exc:
        raise NoPose(str(exc)) from None
    T = T_map_uav @ np.asarray(frame.T_uav_camera, dtype=float)
    K = np.asarray(frame.K, dtype=float)
    s = params.pixel_stride
    Z, wpx = _block_mean(frame.depth, s, params.edge_std_m)
    h, w = Z.shape
    # rays of the block centres, rotated to map once per frame: p = t + Z * (R @ [x/z, y/z, 1])
    rx = ((s * np.arange(w) + (s - 1) / 2 - K[0, 2]) / K[0, 0]).astype(np.float32)
    ry = ((s * np.arange(h) + (s - 1) / 2 - K[1, 2]) / K[1, 1]).astype(np.float32)
    R = T[:3, :3].astype(np.float32)

    def to_map(i: int) -> np.ndarray:  # coordinate i of p for every block, in place (frame-sized)
        out = np.add.outer(R[i, 1] * ry, R[i, 0] * rx)
        out += R[i, 2]
        out *= Z
        out += np.float32(T[i, 3])
        return out

    Zm = to_map(2)
    keep = wpx > 0
    high = keep & (Zm > params.max_height_m)
    keep &= ~high
    Xf, Yf = to_map(0), to_map(1)
    above = _xyz(Xf[high], Yf[high], Zm[high])  # for display only: the height map never sees them
    if not keep.any():
        timings["deproject"] = timings["total"] = clock() - t0
        return _empty("default", frame.stamp_s, T, timings, layers=dataclasses.replace(NO_LAYERS, above_cap=above))
    X, Y, Zm, wv = Xf[keep], Yf[keep], Zm[keep], wpx[keep]
    timings["deproject"] = clock() - t0

    # 2.5D height map: per voxel_m column, the pixel-weighted mean z
    t = clock()
    res = params.voxel_m
    ox, oy = math.floor(float(X.min()) / res) * res, math.floor(float(Y.min()) / res) * res
    X -= ox  # X and Y become the column and row indices
    X /= res
    Y -= oy
    Y /= res
    flat = Y.astype(np.intp)
    col = X.astype(np.intp)
    gw, gh = int(col.max()) + 1, int(flat.max()) + 1
    grid = GridMap((ox, oy), res, gw, gh)
    flat *= gw
    flat += col
    n = np.bincount(flat, weights=wv, minlength=gw * gh).reshape(gh, gw)
    Zm *= wv
    zsum = np.bincount(flat, weights=Zm, minlength=gw * gh).reshape(gh, gw)
    # from here on (gh, gw) images of the cells, NaN where no data: the frame's footprint fills
    # most of its bounding box, and image operations need no cell list
    seen = n > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        cz = zsum / n
    cx = ox + (np.arange(gw) + 0.5) * res  # cell centres as in GridMap.cell_to_world
    cy = oy + (np.arange(gh) + 0.5) * res
    timings["grid"] = clock() - t

    t = clock()
    plane = _fit_ground_plane(np.broadcast_to(cx, (gh, gw)), np.broadcast_to(cy[:, None], (gh, gw)), cz, params)
    a, b, c = np.zeros(3) if plane is None else plane
    r = np.add.outer(b * cy, a * cx)  # r = cz - (a x + b y + c), in that order
    r += c
    np.subtract(cz, r, out=r)
    if params.floor != "flat":
        local = _local_ground(r.astype(np.float32), params)
        if local is not None:
            r -= local
    timings["ground"] = clock() - t

    t = clock()
    thr = params.plane_threshold_m
    in_ugv = np.zeros((gh, gw), dtype=bool)
    for u in ugvs:
        grown = _radius(u, params) + params.ugv_margin_m
        # only the cells within reach, and one of slack
        r0, r1 = np.searchsorted(cy, (u.y - grown - res, u.y + grown + res))
        c0, c1 = np.searchsorted(cx, (u.x - grown - res, u.x + grown + res))
        in_ugv[r0:r1, c0:c1] |= np.hypot(cx[None, c0:c1] - u.x, cy[r0:r1, None] - u.y) <= grown
    rgrid = r
    absr = np.abs(r)  # NaN where no data: neither free nor a candidate
    free = (absr < thr / 2) & ~in_ugv
    off = absr > thr
    cand = np.flatnonzero(off & ~in_ugv)
    rows, cols = np.divmod(cand, gw)
    cxy = np.stack([cx[cols], cy[rows]], axis=1)
    czc = cz.ravel()[cand]
    r, weight = r.ravel()[cand], n.ravel()[cand]
    labels = _dbscan_cells(cxy, r, weight, params)
    keep = labels >= 0
    small = _xyz(cxy[~keep, 0], cxy[~keep, 1], czc[~keep])
    cxy, r, weight, czc, labels = cxy[keep], r[keep], weight[keep], czc[keep], labels[keep]
    gated = np.zeros((0, 3), np.float32)
    if len(labels) and ugvs:
        keep = _gate_ugv_remnants(cxy, labels, ugvs, params)
        gated = _xyz(cxy[~keep, 0], cxy[~keep, 1], czc[~keep])
        cxy, r, weight, czc, labels = cxy[keep], r[keep], weight[keep], czc[keep], labels[keep]
    labels = _compact(labels)
    timings["cluster"] = clock() - t

    pts = np.concatenate([cxy, czc[:, None]], axis=1)
    floor = FloorObservation(grid=grid, free=free, seen=seen)
    clusters = cluster_summaries(pts, labels, r)
    t = clock()
    on_ground = absr <= thr
    layers = SegmentationLayers(ground=_cells(on_ground, cx, cy, cz), kept=_f32(pts), too_small=small,
                                on_ugv=np.concatenate([_cells(off & in_ugv, cx, cy, cz), gated]),
                                above_cap=above, ground_height=rgrid[on_ground].astype(np.float32))
    timings["layers"] = clock() - t
    timings["total"] = clock() - t0
    return ObstacleResult(mode="default", stamp_s=frame.stamp_s, T_map_camera=T, points=pts,
                          labels=labels.astype(np.int64), heights=r, weights=weight, clusters=clusters,
                          floor=floor, timings=timings, layers=layers,
                          ground_plane=None if plane is None else (float(a), float(b), float(c)))


def _cells(mask: np.ndarray, cx: np.ndarray, cy: np.ndarray, cz: np.ndarray) -> np.ndarray:
    """(N, 3) float32 centres and heights of the (gh, gw) grid cells where `mask` holds."""
    rows, cols = np.nonzero(mask)
    return _xyz(cx[cols], cy[rows], cz[rows, cols])


def _dbscan_cells(xy: np.ndarray, r: np.ndarray, weight: np.ndarray, params: ObstacleParams) -> np.ndarray:
    """DBSCAN (Open3D) on candidate columns; counts are in depth pixels.

    Open3D's DBSCAN has no sample weights, so the core test uses the mean pixels per column of
    this frame; the cluster size test sums the real pixel counts. Columns are clustered in the
    plane (a tall box's side and top are one thing, however far apart their heights), obstacles
    and holes apart (a box beside a hole is two things).
    """
    labels = np.full(len(xy), -1, dtype=np.int64)
    if len(xy) == 0:
        return labels
    per_cell = float(weight.mean())
    min_pts = max(1, math.ceil(params.dbscan_min_points / per_cell))
    nxt = 0
    for sign in (1.0, -1.0):
        idx = np.flatnonzero(np.sign(r) == sign)
        if len(idx) == 0:
            continue
        P = np.concatenate([xy[idx], np.zeros((len(idx), 1))], axis=1)
        lab = np.asarray(_cloud(P).cluster_dbscan(eps=params.dbscan_eps_m, min_points=min_pts))
        ok = lab >= 0
        if ok.any():
            size = np.bincount(lab[ok], weights=weight[idx][ok])
            ok &= size[np.maximum(lab, 0)] >= params.min_cluster_points
        labels[idx[ok]] = lab[ok] + nxt
        nxt += int(lab.max()) + 1 if len(lab) else 0
    return labels


def _compact(labels: np.ndarray) -> np.ndarray:
    """Labels (>= 0) renumbered 0, 1, ... in their order, like np.unique's inverse."""
    if len(labels) == 0:
        return labels
    used = np.zeros(int(labels.max()) + 1, dtype=np.int64)
    used[labels] = 1
    return (np.cumsum(used) - 1)[labels]


def _radius(u: UgvFootprint, params: ObstacleParams) -> float:
    return params.ugv_radius_m if u.radius_m is None else u.radius_m


def _gate_ugv_remnants(xy: np.ndarray, labels: np.ndarray, ugvs: tuple[UgvFootprint, ...],
                       params: ObstacleParams) -> np.ndarray:
    """Keep mask: a cluster that touches a UGV's grown footprint (within `dbscan_eps_m`) and lies
    wholly within `ugv_gate_m` outside it is the rest of that UGV (its pose estimate was off, or
    depth edge pixels spread its rim); a cluster reaching farther is a real obstacle."""
    keep = np.ones(len(xy), dtype=bool)
    for u in ugvs:
        grown = _radius(u, params) + params.ugv_margin_m
        d = np.hypot(xy[:, 0] - u.x, xy[:, 1] - u.y)
        near = d <= grown + params.ugv_gate_m
        for k in np.unique(labels[near]):
            member = labels == k
            if np.all(near[member]) and d[member].min() <= grown + params.dbscan_eps_m:
                keep[member] = False
    return keep


def segment(frame: DepthFrame, poses: PoseBuffer, *, now_s: float, ugvs: tuple[UgvFootprint, ...] = (),
            params: ObstacleParams = ObstacleParams(), timer: Timer | None = None,
            seed: int | None = None) -> ObstacleResult:
    """One frame through the pipeline `params.mode` names; raises NoPose if it cannot be placed.

    now_s: processing time (the thesis looks its transform up then; default uses the stamp).
    timer: a clock [s] (e.g. time.perf_counter) for the result's per-stage `timings`; all 0 without.
    seed: Open3D's RANSAC draws from one process-wide generator; seeded here per frame, a frame's
    result does not depend on who drew from it before (the caller keeps other threads out meanwhile).
    Empty, all-NaN or all-invalid frames give an empty result, not an error.
    """
    if seed is not None:
        o3d.utility.random.seed(seed)
    if params.mode == "thesis":
        return segment_thesis(frame, poses, now_s=now_s, ugvs=ugvs, params=params, timer=timer)
    return segment_default(frame, poses, ugvs=ugvs, params=params, timer=timer)
