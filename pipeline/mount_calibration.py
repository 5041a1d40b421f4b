"""The camera mount's tilt, calibrated from the survey's own depth frames (issue 24).

The ground projection of a marker sees the camera's tilt in `map` as the product of the mount's
rotation in uav/base_link and the vehicle's attitude estimate; at 1.25 m, 0.5 deg of either moves
a marker 1.1 cm. The floor gives that product away: each depth frame's fitted floor
(pipeline/obstacles.py `ObstacleResult.ground_plane`, z = a x + b y + c in map) should be level
(the map's z = 0 is the site's floor), so its normal, taken back into the body frame through the
same estimated attitude, shows the error there: observed up `m_k` = C * estimated up `g_k`, one
constant body-frame rotation C = (attitude bias) * (mount error), to first order. Flown over
lanes at different positions and headings, the fit averages the frame noise, the zero-mean
attitude noise and an uneven floor out (a soft-L1 loss keeps the odd bad fit from pulling it).

Only roll and pitch are observable: a rotation about the vertical leaves a level floor level.
The calibrated mount is C^T applied to the nominal mount's rotation (about the camera's optical
centre: the lever arm's share of the pivot is below a millimetre).

The obstacles fused from the same frames moved with the tilt too: a point seen from the camera at
c through the estimated attitude R lands at c + R C (p - c) (in R's body frame), off by
(R theta) x (p - c) to first order. `FloorTilts.replaced` takes that out of the fused cloud as if
each point were seen from straight above, at the frames' mean camera height and mean attitude
(their offsets to the side average out over the views of a lane).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class MountTilt:
    """The body-frame tilt C of the camera's view of the floor: roll and pitch [deg] with their
    1-sigma [deg] (from the fit's residuals, frames taken as independent), the frames used and the
    residual tilt per frame after the fit (RMS, deg)."""

    roll_deg: float
    pitch_deg: float
    roll_sigma_deg: float
    pitch_sigma_deg: float
    frames: int
    residual_deg: float

    @property
    def rotation(self) -> Rotation:
        return Rotation.from_rotvec(np.radians([self.roll_deg, self.pitch_deg, 0.0]))

    def as_dict(self) -> dict[str, float | int]:
        return {"roll_deg": round(self.roll_deg, 4), "pitch_deg": round(self.pitch_deg, 4),
                "roll_sigma_deg": round(self.roll_sigma_deg, 4), "pitch_sigma_deg": round(self.pitch_sigma_deg, 4),
                "frames": self.frames, "residual_deg": round(self.residual_deg, 4)}


def floor_observation(T_map_uav: np.ndarray, plane: tuple[float, float, float]) -> np.ndarray:
    """(2, 3): the estimated up and the observed floor normal, both in the body frame, for a frame
    whose UAV pose was `T_map_uav` (as the vehicle estimated it) and whose floor fitted `plane`."""
    a, b, _ = plane
    n = np.array([-a, -b, 1.0])
    R = np.asarray(T_map_uav, float)[:3, :3]
    return np.stack([R.T @ UP, R.T @ (n / np.linalg.norm(n))])


def estimate_tilt(observations: np.ndarray, *, loss_scale_deg: float = 0.5) -> MountTilt:
    """The tilt C with m_k = C g_k from (N, 2, 3) `floor_observation`s; ValueError below 3 frames."""
    obs = np.asarray(observations, float).reshape(-1, 2, 3)
    if len(obs) < 3:
        raise ValueError(f"{len(obs)} floor observations: the tilt needs at least 3")
    g, m = obs[:, 0], obs[:, 1]

    def residuals(d: np.ndarray) -> np.ndarray:
        return (m - Rotation.from_rotvec([d[0], d[1], 0.0]).apply(g)).ravel()

    fit = least_squares(residuals, np.zeros(2), loss="soft_l1", f_scale=math.radians(loss_scale_deg))
    r = fit.fun.reshape(-1, 3)
    dof = max(1, r.size - 2)
    s2 = float((r ** 2).sum()) / dof
    J = fit.jac
    try:
        cov = np.linalg.inv(J.T @ J) * s2
        sigma = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:
        sigma = np.full(2, np.inf)
    return MountTilt(math.degrees(fit.x[0]), math.degrees(fit.x[1]), math.degrees(sigma[0]), math.degrees(sigma[1]),
                     len(obs), math.degrees(math.sqrt(float((r ** 2).sum(axis=1).mean()))))


def calibrated_mount(T_uav_camera: np.ndarray, tilt: MountTilt) -> np.ndarray:
    """The camera's pose in uav/base_link with the tilt taken out (C^T on its rotation)."""
    T = np.array(T_uav_camera, float)
    T[:3, :3] = tilt.rotation.inv().as_matrix() @ T[:3, :3]
    return T


class FloorTilts:
    """The survey's floor observations, in the order taken: the first `MAX` are kept (a survey's
    depth frames at its rate are a few thousand)."""

    MAX = 20000

    def __init__(self) -> None:
        self._obs: list[np.ndarray] = []
        self._R_sum = np.zeros((3, 3))  # of the attitudes kept, and of the camera heights
        self._z_sum = 0.0

    def __len__(self) -> int:
        return len(self._obs)

    def add(self, T_map_uav: np.ndarray, plane: tuple[float, float, float], *, camera_z_m: float | None = None) -> None:
        """One frame's floor; `camera_z_m`: its optical centre's height in map (default the UAV's)."""
        if len(self._obs) < self.MAX:
            T = np.asarray(T_map_uav, float)
            self._obs.append(floor_observation(T, plane))
            self._R_sum += T[:3, :3]
            self._z_sum += float(T[2, 3]) if camera_z_m is None else float(camera_z_m)

    def tilt(self) -> MountTilt:
        return estimate_tilt(np.asarray(self._obs))

    def replaced(self, points: np.ndarray, tilt: MountTilt) -> np.ndarray:
        """(N, 3) map points fused from these frames, placed again through the mount `tilt`
        calibrates (module docstring: to first order, each seen from straight above)."""
        P = np.array(points, float).reshape(-1, 3)
        if not self._obs or not len(P):
            return P
        theta = (self._R_sum / len(self._obs)) @ tilt.rotation.as_rotvec()  # the tilt in map, mean attitude
        below = np.zeros_like(P)
        below[:, 2] = P[:, 2] - self._z_sum / len(self._obs)  # p - c, the camera above the point
        return P - np.cross(theta, below)
