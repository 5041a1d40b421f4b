"""Merging the UGVs' occupancy grids into the shared `map` frame.

Known initial poses (the UAV's ArUco estimates): each robot's grid lives in its `robot_k/odom`
frame, whose origin is the robot's initial pose `T_map_odom_k`. Every map cell of the output
grid is pulled back through the full SE(2) transform and the source grid's own origin and
resolution (cv2.warpAffine, nearest neighbour), which avoids multirobot_map_merge's known-pose
pitfalls (grid origins assumed aligned, yaw ignored). Evidence from several robots is combined
as independent log-odds (known beats unknown; an occupied reading survives a neighbour's free
one when it is more certain), or by cell-wise maximum like m-explore (`rule="max"`).

Unknown poses: :func:`estimate_relative_pose` matches features (ORB or SIFT) between two map
images and fits a similarity with RANSAC (cv2.estimateAffinePartial2D), as m-explore's
feature-based merge does; it is the baseline the UAV-initialised merge is compared with.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.frames import GridMap, invert, pose2d, yaw_of
from pipeline.occupancy import UNKNOWN, OccupancyGrid

log = logging.getLogger(__name__)

_P_CLIP = 0.01  # 0 and 100 % would be infinite log-odds


class MergeFailed(RuntimeError):
    """The feature-based merge found too few consistent matches to estimate a transform."""


def as_transform(pose) -> np.ndarray:
    """A 4x4 transform from a 4x4 matrix or a planar pose (x [m], y [m], yaw [rad])."""
    pose = np.asarray(pose, dtype=float)
    if pose.shape == (4, 4):
        return pose
    if pose.shape == (3,):
        return pose2d(*pose)
    raise ValueError(f"a pose must be a 4x4 transform or (x, y, yaw), got shape {pose.shape}")


def resample(src: OccupancyGrid, T_out_src, out_grid: GridMap) -> np.ndarray:
    """`src` resampled onto `out_grid` (nearest cell), through T_out_src (4x4 or (x, y, yaw)).

    Returns (out_grid.height, out_grid.width) int8, -1 where `src` has no cell.
    """
    T = invert(as_transform(T_out_src))  # out frame -> src frame
    c, s = T[0, 0], T[1, 0]
    so, sr = src.grid.origin, src.grid.resolution
    oo, orr = out_grid.origin, out_grid.resolution
    # Pixel (col, row) of an out cell centre -> its position in src -> src pixel coordinates
    # (cv2 puts pixel centres on integers, hence the half-cell offsets).
    A = np.array([[c, -s], [s, c]]) * (orr / sr)
    x0 = oo[0] + 0.5 * orr
    y0 = oo[1] + 0.5 * orr
    b = (np.array([[c, -s], [s, c]]) @ np.array([x0, y0]) + T[:2, 3] - np.array(so)) / sr - 0.5
    M = np.hstack([A, b[:, None]])
    out = cv2.warpAffine(src.data.astype(np.int16), M, (out_grid.width, out_grid.height),
                         flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=UNKNOWN)
    return out.astype(np.int8)


def merge_maps(grids: Sequence[OccupancyGrid], initial_poses: Sequence, out_grid: GridMap, *,
               rule: str = "logodds", ignore_yaw: bool = False) -> OccupancyGrid:
    """Merge robot grids into one grid in `map`.

    grids: each robot's grid in its own odom frame (any origin and resolution).
    initial_poses: per robot, T_map_odom as a 4x4 transform or (x [m], y [m], yaw [rad]): the
        robot's starting pose in `map` (its odometry starts at identity there).
    out_grid: the merged grid's geometry in `map`.
    rule: "logodds" (sum of independent evidence) or "max" (m-explore's cell-wise maximum).
    ignore_yaw: force every yaw to 0, the thesis/m-explore known-pose fault (baseline only).
    """
    if len(grids) != len(initial_poses):
        raise ValueError(f"{len(grids)} grids but {len(initial_poses)} initial poses")
    if rule not in ("logodds", "max"):
        raise ValueError(f"rule = {rule!r}: must be 'logodds' or 'max'")
    warped = []
    for occ, pose in zip(grids, initial_poses):
        T = as_transform(pose)
        if ignore_yaw:
            T = pose2d(T[0, 3], T[1, 3], 0.0)
        warped.append(resample(occ, T, out_grid))
    if not warped:
        return OccupancyGrid(np.full(out_grid.shape, UNKNOWN, dtype=np.int8), out_grid)
    stack = np.stack(warped)
    known = stack >= 0
    if rule == "max":
        return OccupancyGrid(stack.max(axis=0).astype(np.int8), out_grid)
    p = np.clip(stack.astype(np.float32) / 100.0, _P_CLIP, 1 - _P_CLIP)
    lo = np.where(known, np.log(p / (1 - p)), 0.0).sum(axis=0)
    data = np.rint(100.0 / (1.0 + np.exp(-lo))).astype(np.int8)
    data[~known.any(axis=0)] = UNKNOWN
    return OccupancyGrid(data, out_grid)


def map_image(occ: OccupancyGrid) -> np.ndarray:
    """uint8 image of a grid for feature detection: occupied 0, unknown 128, free 255."""
    img = np.full(occ.data.shape, 128, dtype=np.uint8)
    img[occ.free()] = 255
    img[occ.occupied()] = 0
    return img


@dataclass(frozen=True)
class FeatureMatch:
    T_a_b: np.ndarray  # 4x4: b's frame into a's frame (planar)
    scale: float  # of the fitted similarity (1 when the grids agree in resolution)
    inliers: int
    matches: int


def estimate_relative_pose(a: OccupancyGrid, b: OccupancyGrid, *, detector: str = "orb",
                           upscale: int = 4, min_inliers: int = 8,
                           ransac_threshold_px: float = 6.0) -> FeatureMatch:
    """Transform between two grids from image features alone (unknown initial poses).

    The map images are upscaled `upscale` times so that corner detectors find structure in
    small grids, matched (brute force, ratio test) and fitted with a RANSAC similarity.
    Raises MergeFailed with fewer than `min_inliers` consistent matches.
    """
    if detector == "orb":
        feat, norm = cv2.ORB_create(nfeatures=2000, edgeThreshold=15, patchSize=15), cv2.NORM_HAMMING  # type: ignore[attr-defined]
    elif detector == "sift":  # OpenCV 5 moved AKAZE to contrib; SIFT is in the main module
        feat, norm = cv2.SIFT_create(), cv2.NORM_L2  # type: ignore[attr-defined]  # not in OpenCV 5's stubs
    else:
        raise ValueError(f"detector = {detector!r}: must be 'orb' or 'sift'")

    def detect(occ: OccupancyGrid):
        img = cv2.resize(map_image(occ), None, fx=upscale, fy=upscale, interpolation=cv2.INTER_NEAREST)
        img = cv2.GaussianBlur(img, (0, 0), upscale / 2)
        return feat.detectAndCompute(img, None)

    ka, da = detect(a)
    kb, db = detect(b)
    if da is None or db is None or len(ka) < 2 or len(kb) < 2:
        raise MergeFailed(f"too few features: {len(ka)} and {len(kb)}")
    pairs = cv2.BFMatcher(norm).knnMatch(db, da, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    if len(good) < min_inliers:
        raise MergeFailed(f"{len(good)} feature matches, need {min_inliers}")
    pb = np.array([kb[m.queryIdx].pt for m in good], dtype=np.float32)
    pa = np.array([ka[m.trainIdx].pt for m in good], dtype=np.float32)
    M, mask = cv2.estimateAffinePartial2D(pb, pa, method=cv2.RANSAC,
                                          ransacReprojThreshold=ransac_threshold_px,
                                          maxIters=5000, confidence=0.999)
    inliers = int(mask.sum()) if mask is not None else 0
    if M is None or inliers < min_inliers:
        raise MergeFailed(f"{inliers} RANSAC inliers of {len(good)} matches, need {min_inliers}")
    scale = float(np.hypot(M[0, 0], M[1, 0]))
    yaw = float(np.arctan2(M[1, 0], M[0, 0]))
    T_px = np.vstack([M, [0, 0, 1.0]])
    A = _pixel_to_metric(a.grid, upscale) @ T_px @ np.linalg.inv(_pixel_to_metric(b.grid, upscale))
    T = pose2d(A[0, 2], A[1, 2], yaw)
    log.info("feature merge: %d inliers of %d matches, yaw %.1f deg, scale %.3f",
             inliers, len(good), np.degrees(yaw_of(T)), scale)
    return FeatureMatch(T, scale, inliers, len(good))


def _pixel_to_metric(g: GridMap, upscale: int) -> np.ndarray:
    """3x3 affine from upscaled image coordinates (cv2: pixel centres on integers) to metres.

    Cell j spans upscaled pixels upscale*j .. upscale*j + upscale - 1, so its centre
    origin + (j + 0.5) * resolution sits at pixel coordinate upscale*j + (upscale - 1) / 2.
    """
    k = g.resolution / upscale
    return np.array([[k, 0, g.origin[0] + 0.5 * k], [0, k, g.origin[1] + 0.5 * k], [0, 0, 1.0]])
