"""Frames, rigid transforms and the one grid geometry every map uses.

Conventions (REP-103/105): metres, radians, ENU, right-handed. Transforms are 4x4 float64
matrices named `T_parent_child` (maps child coordinates into parent), composed right to left:
`T_map_camera = T_map_uav @ T_uav_camera`. Quaternions are scipy's scalar-last (x, y, z, w).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

# Optical frames: z forward, x right, y down. A camera looking straight down from a body whose x
# points forward has optical x = body -y, optical y = body -x, optical z = body -z.
R_BODY_DOWNCAM = np.array([[0.0, -1.0, 0.0],
                           [-1.0, 0.0, 0.0],
                           [0.0, 0.0, -1.0]])


# copied, not np.eye(4) built anew: a transform is made several times a tick (the simulated
# PX4's estimate, the link's poses, the true pose) and np.eye took 1 % of a headless mission
_IDENTITY = np.eye(4)


def transform(rotation: Rotation | np.ndarray, translation) -> np.ndarray:
    """4x4 transform from a scipy Rotation (or 3x3 matrix) and a translation [m]."""
    T = _IDENTITY.copy()
    T[:3, :3] = rotation.as_matrix() if isinstance(rotation, Rotation) else np.asarray(rotation)
    T[:3, 3] = np.asarray(translation, dtype=float)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    out = _IDENTITY.copy()
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, 3) in the child frame to the parent frame."""
    return points @ T[:3, :3].T + T[:3, 3]


def pose2d(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    """4x4 transform of a planar pose: position [m], yaw [rad] about +z."""
    c, s = np.cos(yaw), np.sin(yaw)  # direct: scipy's Rotation costs ~100 us per call on hot paths
    return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]], dtype=float)


def yaw_of(T: np.ndarray) -> float:
    """Heading [rad] of a transform's x axis projected on the xy plane."""
    return float(np.arctan2(T[1, 0], T[0, 0]))


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class GridMap:
    """Geometry of a row-major grid whose cell (0, 0) has its lower-left corner at `origin`.

    nav_msgs/OccupancyGrid layout: `data[row, col]`, row along +y, col along +x.
    """

    origin: tuple[float, float]  # [m] lower-left corner of cell (0, 0) in the grid's frame
    resolution: float  # [m/cell]
    width: int  # cells along x
    height: int  # cells along y

    @classmethod
    def covering(cls, lo: tuple[float, float], hi: tuple[float, float], resolution: float) -> "GridMap":
        """The smallest grid at `resolution` covering the box [lo, hi]."""
        w = int(np.ceil((hi[0] - lo[0]) / resolution - 1e-9))
        h = int(np.ceil((hi[1] - lo[1]) / resolution - 1e-9))
        return cls((float(lo[0]), float(lo[1])), float(resolution), max(w, 1), max(h, 1))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) positions [m] to (N, 2) integer (row, col); may fall outside the grid."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        col = np.floor((xy[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        row = np.floor((xy[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        return np.stack([row, col], axis=1)

    def cell_to_world(self, rc: np.ndarray) -> np.ndarray:
        """(N, 2) (row, col) to (N, 2) cell-centre positions [m]."""
        rc = np.asarray(rc).reshape(-1, 2)
        x = self.origin[0] + (rc[:, 1] + 0.5) * self.resolution
        y = self.origin[1] + (rc[:, 0] + 0.5) * self.resolution
        return np.stack([x, y], axis=1)

    def contains(self, rc: np.ndarray) -> np.ndarray:
        rc = np.asarray(rc).reshape(-1, 2)
        return (rc[:, 0] >= 0) & (rc[:, 0] < self.height) & (rc[:, 1] >= 0) & (rc[:, 1] < self.width)

    def cell_centers(self) -> np.ndarray:
        """(height, width, 2) cell-centre positions [m]."""
        xs = self.origin[0] + (np.arange(self.width) + 0.5) * self.resolution
        ys = self.origin[1] + (np.arange(self.height) + 0.5) * self.resolution
        X, Y = np.meshgrid(xs, ys)
        return np.stack([X, Y], axis=-1)


class PoseBuffer:
    """Time-stamped poses of one frame pair, like a tf buffer: look up at a time or take the latest.

    Poses are 4x4 transforms stamped in seconds on the producer's clock; lookups interpolate the
    translation linearly and the rotation by slerp. The buffer keeps at most `max_age_s` of history.
    """

    def __init__(self, *, max_age_s: float = 30.0):
        self.max_age_s = max_age_s
        self._t: list[float] = []
        self._T: list[np.ndarray] = []
        # the last pose interpolated, (stamp, pose): a colour frame asks for its stamp's pose
        # three times (the pose history's check, the localizer, the re-look's coverage) and
        # scipy's slerp took 1.3 ms of each (3 % of a headless mission); forgotten at each insert
        self._last: tuple[float, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self._t)

    def insert(self, stamp: float, T: np.ndarray) -> None:
        """Add a pose; stamps must not go back in time (an older one is ignored)."""
        if self._t and stamp <= self._t[-1]:
            return
        self._t.append(float(stamp))
        self._T.append(np.asarray(T, dtype=float))
        self._last = None
        cut = 0
        while cut < len(self._t) and self._t[cut] < stamp - self.max_age_s:
            cut += 1
        if cut:
            del self._t[:cut], self._T[:cut]

    def latest(self, now: float | None = None) -> tuple[float, np.ndarray]:
        """Newest pose with a stamp at or before `now` (all of them when None)."""
        if not self._t:
            raise LookupError("pose buffer is empty")
        if now is None:
            return self._t[-1], self._T[-1]
        i = bisect.bisect_right(self._t, now) - 1  # np.searchsorted would copy the list first
        if i < 0:
            raise LookupError(f"no pose at or before t={now:.3f} s")
        return self._t[i], self._T[i]

    def at(self, stamp: float, *, max_gap_s: float = 0.5) -> np.ndarray:
        """Pose interpolated at `stamp`; LookupError outside the history or across a gap."""
        if not self._t or stamp < self._t[0] or stamp > self._t[-1]:
            raise LookupError(f"t={stamp:.3f} s outside the pose history")
        i = bisect.bisect_left(self._t, stamp)
        if self._t[i] == stamp:
            return self._T[i]
        t0, t1 = self._t[i - 1], self._t[i]
        if t1 - t0 > max_gap_s:
            raise LookupError(f"pose history has a {t1 - t0:.2f} s gap at t={stamp:.3f} s")
        if self._last is None or self._last[0] != stamp:
            self._last = (stamp, interpolate_pose(t0, self._T[i - 1], t1, self._T[i], stamp))
        return self._last[1]


def interpolate_pose(t0: float, T0: np.ndarray, t1: float, T1: np.ndarray, t: float) -> np.ndarray:
    """The pose at `t` between `T0` stamped `t0` and `T1` stamped `t1` (4x4 transforms), as tf2
    looks a transform up between two stamps: translation linear, rotation by slerp. `t` outside
    [t0, t1] is extrapolated at the same rates (the caller bounds how far); t0 == t1 gives T1."""
    if t1 == t0:
        return np.asarray(T1, dtype=float)
    a = (t - t0) / (t1 - t0)
    T0, T1 = np.asarray(T0, dtype=float), np.asarray(T1, dtype=float)
    if a == 0.0:
        return T0
    if a == 1.0:
        return T1
    # slerp's own extrapolation: the relative rotation scaled by a
    R0 = Rotation.from_matrix(T0[:3, :3])
    R = R0 * Rotation.from_rotvec(a * (R0.inv() * Rotation.from_matrix(T1[:3, :3])).as_rotvec())
    return transform(R, (1 - a) * T0[:3, 3] + a * T1[:3, 3])


def planar_covariance_6x6(cov_xy_yaw: np.ndarray) -> np.ndarray:
    """(6, 6) covariance over (x, y, z, roll, pitch, yaw), as geometry_msgs has it, from a (3, 3) one
    over (x, y, yaw); the other axes 0."""
    out = np.zeros((6, 6))
    out[np.ix_([0, 1, 5], [0, 1, 5])] = cov_xy_yaw
    return out
