"""ArUco marker detection and one pose per marker (thesis section 3.3.1, `aruco_detect`).

`MarkerDetector.detect(image)` runs OpenCV's `cv2.aruco.ArucoDetector`, refines the corners and
solves each marker's pose with `cv2.solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)`, which returns
both solutions of the planar ambiguity. The lower reprojection error wins; a detection whose
two solutions fit almost equally well *and* disagree in tilt is rejected, as are detections
touching the image border, too oblique views and poor fits. Unknown ids are ignored and
duplicate ids (one id twice in an image) are not used; both are reported, and logged once.

Corner refinement (`corner_refinement`, compared in bench/localization.py): `edges` (default)
fits a line to the black-to-white step of each side at full resolution and intersects them;
cornerSubPix (`subpix`) is pulled by whatever else lies in its window, such as the dark robot
beyond a thin white margin (2.7 px off on the simulator's camera against 0.06 px), and
OpenCV's `apriltag` is accurate but ~100x slower.

Marker frame (OpenCV's IPPE_SQUARE convention, also `aruco_detect`'s): origin at the marker
centre, +x towards the marker image's right edge (increasing column of
`cv2.aruco.generateImageMarker`), +y towards its top edge (row 0), +z out of the printed face.
Corners come in the detector's order: top-left, top-right, bottom-right, bottom-left.

Speed: candidates are searched on an image downscaled by `detect_scale` (a 0.10 m marker spans
~90 px at 1.25 m, plenty at half size); the corners are then refined at full resolution.
~2 ms of CPU per 1280x720 frame with one marker.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Iterable, cast

import cv2
import numpy as np

from pipeline.localization_params import LocalizationParams

log = logging.getLogger(__name__)

# Refinements OpenCV runs inside the detector (on the scaled image); the others run here.
_DETECTOR_REFINE = {"contour": cv2.aruco.CORNER_REFINE_CONTOUR, "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG}
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)
# Half width of an edge's derivative centroid: a fifth of a cell, at least 1 px. Wider takes in
# a thin white margin's far side; measured on the simulator's camera at 1.25 and 2.5 m.
EDGE_WINDOW_CELLS, EDGE_WINDOW_MIN_PX = 0.2, 1.0
WINDOW_CELLS = 0.65  # of a cell; measured on rendered markers 40..90 px wide (0.8 breaks)


def camera_matrix(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """3x3 pinhole intrinsics K of an image `width` x `height` [px] with a horizontal FOV [deg].

    Square pixels, principal point at the image centre (pixel centres at integer coordinates).
    """
    fx = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
    return np.array([[fx, 0.0, (width - 1) / 2.0], [0.0, fx, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def marker_object_points(size_m: float) -> np.ndarray:
    """(4, 3) corners of a marker of side `size_m` [m] in its own frame, IPPE_SQUARE order."""
    h = size_m / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def dictionary(name: str) -> cv2.aruco.Dictionary:
    """A predefined cv2.aruco dictionary by its OpenCV name (e.g. "DICT_5X5_1000")."""
    try:
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    except AttributeError:
        raise ValueError(f"dictionary = {name!r}: not a cv2.aruco predefined dictionary") from None


@dataclass(frozen=True)
class MarkerDetection:
    """One marker seen in one image, with its chosen pose.

    `T_camera_marker` maps marker coordinates [m] into the camera's optical frame (z forward,
    x right, y down). `T_camera_marker_alt` is the other IPPE solution, kept so that a caller
    with a prior (e.g. "markers lie flat") can choose; errors are RMS over the 4 corners [px].
    """

    marker_id: int
    corners: np.ndarray  # (4, 2) [px] TL, TR, BR, BL
    T_camera_marker: np.ndarray  # (4, 4)
    reprojection_error_px: float
    T_camera_marker_alt: np.ndarray  # (4, 4)
    alt_reprojection_error_px: float
    view_angle_rad: float  # between the marker's +z and the line of sight back to the camera
    distance_m: float  # camera centre to marker centre
    image_radius: float  # marker centre's distance from the principal point / half diagonal, 0..1
    side_px: float  # mean side length in the image

    @property
    def ambiguity_ratio(self) -> float:
        """Alternative / chosen reprojection error (>= 1; large means unambiguous)."""
        return self.alt_reprojection_error_px / max(self.reprojection_error_px, 1e-9)


@dataclass(frozen=True)
class Rejection:
    """A decoded marker that gives no pose, and why (`border`, `oblique`, `ambiguous`, ...)."""

    marker_id: int
    reason: str
    corners: np.ndarray  # (4, 2) [px]


@dataclass(frozen=True)
class FrameDetections:
    """Everything one image gave: usable detections, rejected ones, unknown and duplicate ids."""

    detections: tuple[MarkerDetection, ...] = ()
    rejected: tuple[Rejection, ...] = ()
    unknown_ids: tuple[int, ...] = ()
    duplicate_ids: tuple[int, ...] = ()  # seen more than once in the image: none of them is used

    def by_id(self) -> dict[int, MarkerDetection]:
        return {d.marker_id: d for d in self.detections}


def _to_T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, dtype=float).reshape(3)
    return T


def _refine_window(corners: np.ndarray, cells: int) -> int:
    """Half window of cornerSubPix [px]: WINDOW_CELLS of a marker cell, so that it sees the
    corner's black border cell and the white outside but not the code's inner corners."""
    side = float(np.mean(np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1)))
    return int(np.clip(round(WINDOW_CELLS * side / cells), 2, 12))


def _edge_points(gray: np.ndarray, c: np.ndarray, *, reach: float, samples: int,
                 window: float) -> list[np.ndarray]:
    """Sub-pixel points (N_i, 2) of the dark-to-bright step across each side i (c_i -> c_i+1).

    Profiles along each side's outward normal are read with bilinear interpolation; the step is
    the largest positive derivative (black border -> white margin), located by the centroid of
    the derivative within `window` px of it. A dark surround beyond a thin white margin gives a *negative*
    step, so it is never taken for the marker's edge.
    """
    a, b = c, np.roll(c, -1, axis=0)
    d = (b - a) / np.maximum(np.linalg.norm(b - a, axis=1, keepdims=True), 1e-9)
    n = np.column_stack([d[:, 1], -d[:, 0]])
    n *= np.sign(np.sum(n * ((a + b) / 2 - c.mean(axis=0)), axis=1, keepdims=True))  # outward
    t = np.linspace(0.12, 0.88, samples)
    base = (a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]).reshape(-1, 2)
    normal = np.repeat(n, samples, axis=0)
    step = 0.5
    s = np.arange(-reach, reach + 1e-9, step)
    xy = (base[:, None, :] + s[None, :, None] * normal[:, None, :]).astype(np.float32)
    prof = cv2.remap(gray, xy[..., 0], xy[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    g = np.diff(prof, axis=1)  # derivative between samples k and k+1, at s_k + step/2
    k = np.argmax(g, axis=1)
    rows = np.arange(len(k))
    g1 = g[rows, k]
    # Centroid of the positive derivative within +-window of its peak: a 3-point parabola on a
    # bilinearly read profile is biased by the pixel phase (+-0.3 px on near-axis-aligned sides).
    h = max(int(round(window / step)), 1)
    idx = np.clip(k[:, None] + np.arange(-h, h + 1)[None, :], 0, g.shape[1] - 1)
    wgt = np.maximum(g[rows[:, None], idx], 0.0)
    off = (wgt * (s[idx] + step / 2)).sum(axis=1) / np.maximum(wgt.sum(axis=1), 1e-9)
    pts = base + off[:, None] * normal
    strong = (g1 > 0.4 * g1.mean()).reshape(4, samples)  # a weak step: occluded, or another edge
    pts = pts.reshape(4, samples, 2)
    return [pts[i][strong[i]] for i in range(4)]


def refine_corners_edges(gray: np.ndarray, corners: np.ndarray, *, cells: int, passes: int = 2) -> np.ndarray:
    """Corners (4, 2) [px] as the intersections of lines fitted to each side's sub-pixel edge.

    Unlike cornerSubPix, which is pulled by anything in its window (a thin white margin, the
    robot's dark plate beyond it), this only uses the black-to-white step of each side. The
    reach along the normal is half a cell on the first pass (the search runs on a scaled
    image), then 1.5 px. Falls back to the given corners when the edges are not clear.
    """
    c0 = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    side = float(np.mean(np.linalg.norm(c0 - np.roll(c0, 1, axis=0), axis=1)))
    cell = side / cells
    reach0 = max(0.45 * cell, 2.0)
    # Work on a float crop around the marker: bilinear reads keep their sub-grey-level precision.
    pad = reach0 + 3.0
    x0, y0 = np.maximum(np.floor(c0.min(axis=0) - pad).astype(int), 0)
    x1 = min(int(np.ceil(c0[:, 0].max() + pad)) + 1, gray.shape[1])
    y1 = min(int(np.ceil(c0[:, 1].max() + pad)) + 1, gray.shape[0])
    roi = gray[y0:y1, x0:x1].astype(np.float32)
    origin = np.array([x0, y0], dtype=np.float64)
    c = c0 - origin
    samples = int(np.clip(side / 2, 8, 40))
    window = max(EDGE_WINDOW_CELLS * cell, EDGE_WINDOW_MIN_PX)
    for it in range(passes):
        reach = reach0 if it == 0 else max(1.5, window + 0.5)
        sides = _edge_points(roi, c, reach=reach, samples=samples, window=window)
        if min(len(p) for p in sides) < 4:
            return np.asarray(corners, dtype=np.float32)
        # Huber-weighted line per side (direction vx, vy and a point x, y), then corner i is
        # where side i-1 meets side i.
        L = np.array([cv2.fitLine(p.astype(np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01).ravel() for p in sides])
        d1, p1 = L[:, :2], L[:, 2:]
        d0, p0 = np.roll(d1, 1, axis=0), np.roll(p1, 1, axis=0)
        den = d0[:, 0] * d1[:, 1] - d0[:, 1] * d1[:, 0]
        if np.abs(den).min() < 1e-6:
            return np.asarray(corners, dtype=np.float32)
        q = p1 - p0
        u = (q[:, 0] * d1[:, 1] - q[:, 1] * d1[:, 0]) / den
        new = p0 + u[:, None] * d0
        if np.abs(new - c).max() > 0.5 * cell + 2.0:
            return np.asarray(corners, dtype=np.float32)  # the fit ran off: keep the detector's corners
        c = new
    return (c + origin).astype(np.float32)


def _normal_angle(Ta: np.ndarray, Tb: np.ndarray) -> float:
    """Angle [rad] between the marker normals (+z) of two poses."""
    return float(np.arccos(np.clip(Ta[:3, 2] @ Tb[:3, 2], -1.0, 1.0)))


def solve_marker_pose(marker_id: int, corners: np.ndarray, *, K: np.ndarray, dist: np.ndarray | None,
                      params: LocalizationParams, image_size: tuple[int, int]) -> "MarkerDetection | Rejection":
    """Pose of one marker from its (4, 2) corners [px] in an image of `image_size` (width, height).

    IPPE_SQUARE gives the two solutions of the planar ambiguity; the lower reprojection error
    wins. Both explain the image, so they share the in-image heading and nearly the position,
    and differ in tilt: the detection is rejected as `ambiguous` only when the errors are within
    `min_ambiguity_ratio` and the normals differ by more than `ambiguity_normal_deg`.
    """
    p = params
    c = np.asarray(corners, dtype=float).reshape(4, 2)
    w, h = image_size
    m = p.border_margin_px
    if c[:, 0].min() < m or c[:, 1].min() < m or c[:, 0].max() > w - 1 - m or c[:, 1].max() > h - 1 - m:
        return Rejection(marker_id, "border", c)
    dist = np.zeros(5) if dist is None else dist
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(marker_object_points(p.marker_size_m), c, K, dist,
                                                flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if n < 1:
        return Rejection(marker_id, "no pose", c)
    errs = np.asarray(errs, dtype=float).reshape(-1)
    order = np.argsort(errs)
    best, alt = order[0], order[min(1, n - 1)]
    T, T_alt = _to_T(rvecs[best], tvecs[best]), _to_T(rvecs[alt], tvecs[alt])
    err, err_alt = float(errs[best]), float(errs[alt])
    if err > p.max_reprojection_error_px:
        return Rejection(marker_id, "reprojection", c)
    if (err_alt < p.min_ambiguity_ratio * max(err, 1e-9)
            and _normal_angle(T, T_alt) > np.radians(p.ambiguity_normal_deg)):
        return Rejection(marker_id, "ambiguous", c)
    t = T[:3, 3]
    distance = float(np.linalg.norm(t))
    view = float(np.arccos(np.clip(T[:3, 2] @ (-t / distance), -1.0, 1.0)))
    if view > np.radians(p.max_view_angle_deg):
        return Rejection(marker_id, "oblique", c)
    radius = float(np.linalg.norm(c.mean(axis=0) - K[:2, 2]) / (0.5 * np.hypot(w, h)))
    side = float(np.mean(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
    return MarkerDetection(marker_id, c, T, err, T_alt, err_alt, view, distance, radius, side)


@dataclass
class MarkerDetector:
    """Detect markers of `params.dictionary` and estimate their poses with intrinsics `K`.

    `expected_ids`: the marker ids of the UGVs in this mission; any other decoded id is ignored
    with a warning (logged once per id). None accepts every id.
    """

    params: LocalizationParams
    K: np.ndarray  # (3, 3)
    dist: np.ndarray | None = None  # OpenCV distortion coefficients, None for a pinhole
    expected_ids: Iterable[int] | None = None
    _warned: set = field(default_factory=set, init=False, repr=False)

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=float)
        if self.K.shape != (3, 3):
            raise ValueError(f"K has shape {self.K.shape}: must be (3, 3)")
        self.dist = np.zeros(5) if self.dist is None else np.asarray(self.dist, dtype=float)
        self.expected_ids = None if self.expected_ids is None else frozenset(int(i) for i in self.expected_ids)
        p = self.params
        dp = cv2.aruco.DetectorParameters()
        dp.cornerRefinementMethod = _DETECTOR_REFINE.get(p.corner_refinement, cv2.aruco.CORNER_REFINE_NONE)
        d = dictionary(p.dictionary)
        self._cells = d.markerSize + 2
        self._detector = cv2.aruco.ArucoDetector(d, dp)

    def detect(self, image: np.ndarray) -> FrameDetections:
        """Markers in a grey (H, W) uint8 or BGR (H, W, 3) uint8 image."""
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if gray.dtype != np.uint8:
            raise ValueError(f"image dtype {gray.dtype}: must be uint8")
        p = self.params
        s = p.detect_scale
        small = gray if s >= 1.0 else cv2.resize(gray, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        corners, found, _ = self._detector.detectMarkers(small)
        if found is None or len(found) == 0:
            return FrameDetections()
        ids = [int(i) for i in found.reshape(-1)]
        counts: dict[int, int] = {}
        for i in ids:
            counts[i] = counts.get(i, 0) + 1
        unknown = sorted({i for i in ids if self.expected_ids is not None and i not in self.expected_ids})
        duplicates = sorted({i for i in ids if counts[i] > 1 and i not in unknown})
        for i in unknown:
            self._warn_once(i, f"marker id {i} is not one of the expected ids "
                                f"{sorted(cast(frozenset[int], self.expected_ids))}: ignored")
        for i in duplicates:
            self._warn_once(i, f"marker id {i} seen {counts[i]} times in one image: not used")
        h, w = gray.shape
        dets: list[MarkerDetection] = []
        rejected: list[Rejection] = []
        for mid, c in zip(ids, corners):
            if mid in unknown or mid in duplicates:
                continue
            c = c.reshape(4, 2).astype(np.float32)
            if s < 1.0:
                c = (c + 0.5) / s - 0.5  # pixel centres sit at integer coordinates at both scales
            c = self._refine(gray, c)
            result = solve_marker_pose(mid, c, K=self.K, dist=self.dist, params=p, image_size=(w, h))
            if isinstance(result, MarkerDetection):
                dets.append(result)
            else:
                rejected.append(result)
        return FrameDetections(tuple(dets), tuple(rejected), tuple(unknown), tuple(duplicates))

    def _refine(self, gray: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Corners at full resolution: the edge fit, or cornerSubPix (also after a scaled search)."""
        method = self.params.corner_refinement
        if method == "edges":
            return refine_corners_edges(gray, c, cells=self._cells)
        if method == "subpix" or self.params.detect_scale < 1.0:
            cv2.cornerSubPix(gray, c, (_refine_window(c, self._cells),) * 2, (-1, -1), _SUBPIX_CRITERIA)
        return c

    def _warn_once(self, key: int, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(message)


def marker_texture(dictionary_name: str, marker_id: int, *, cell_px: int = 10,
                   quiet_cells: float = 1.0) -> np.ndarray:
    """The printed marker as a uint8 image: black-bordered code plus a white quiet zone.

    The marker proper (the black square of side `marker_size_m`) spans the central
    `(bits + 2) * cell_px` pixels; `quiet_cells` white cells surround it.
    """
    d = dictionary(dictionary_name)
    side = (d.markerSize + 2) * cell_px
    img = cv2.aruco.generateImageMarker(d, int(marker_id), side, borderBits=1)
    q = int(round(quiet_cells * cell_px))
    return cv2.copyMakeBorder(img, q, q, q, q, cv2.BORDER_CONSTANT, value=255)


def render_markers(K: np.ndarray, size: tuple[int, int], markers: Iterable[tuple[int, np.ndarray]], *,
                   dictionary_name: str, marker_size_m: float, background: np.ndarray | int = 110,
                   quiet_cells: float = 1.0) -> np.ndarray:
    """A pinhole view (H, W) uint8 of flat markers, for tests and benchmarks without the simulator.

    `markers`: (marker_id, T_camera_marker) pairs; each marker is drawn by a homography from its
    texture, with `quiet_cells` of white around it. `size` is (width, height) [px]. Only the
    geometry is modelled: add blur and noise to taste.
    """
    w, h = size
    out = (np.full((h, w), background, np.uint8) if np.isscalar(background)
           else np.array(background, dtype=np.uint8, copy=True))
    d = dictionary(dictionary_name)
    cells = d.markerSize + 2
    for mid, T in markers:
        T = np.asarray(T, dtype=float)
        # Texture resolution near one texel per image pixel keeps the resampling honest.
        f = K[0, 0]
        side_px = f * marker_size_m / max(T[2, 3], 1e-3)
        cell_px = int(np.clip(np.ceil(side_px / cells), 2, 40))
        tex = marker_texture(dictionary_name, mid, cell_px=cell_px, quiet_cells=quiet_cells)
        n = tex.shape[0]
        half = marker_size_m / 2.0 * n / (cells * cell_px)  # the plate, quiet zone included
        plate = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0.0]])
        cam = plate @ T[:3, :3].T + T[:3, 3]
        if np.any(cam[:, 2] <= 1e-3):
            continue
        uv = cam @ K.T
        uv = (uv[:, :2] / uv[:, 2:3]).astype(np.float32)
        src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], np.float32)
        H = cv2.getPerspectiveTransform(src, uv)
        cv2.warpPerspective(tex, H, (w, h), dst=out, flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_TRANSPARENT)
    return out
