"""The run's calibration errors: drawn once from its seed, the world's and never the mission's.

`[sim.camera]` and `[sim.px4]` give each error as a 1-sigma spread (the presets of
`sim.world.realism` fill them); here each is drawn from a stream of its own under the run's seed
(`stream`), so turning one source on changes no other draw and no sensor noise: at sigma 0 every
error is exactly zero and the simulator renders what it rendered before these existed.

The mission gets the nominal values (the camera_info's K, the nominal mount, the marker side of
`localization.marker_size_m`); the cameras render with the true ones.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from app.config import Px4Config, SimCameraConfig
from app.site import MARKER_SIZE_M


def sequence(seed: int, name: str, *index: int) -> np.random.SeedSequence:
    """The seed sequence `name` (CRC-32 keyed) under `seed`: one per sensor, per frame, per error."""
    return np.random.SeedSequence(seed, spawn_key=(zlib.crc32(name.encode()), *index))


def stream(seed: int, name: str, *index: int) -> np.random.Generator:
    """The random generator of `sequence(seed, name, *index)`."""
    return np.random.default_rng(sequence(seed, name, *index))


@dataclass(frozen=True)
class IntrinsicsError:
    """True intrinsics minus the reported ones: focal length (relative, both axes, square pixels
    kept) and principal point [px]."""

    focal_rel: float = 0.0
    principal_px: tuple[float, float] = (0.0, 0.0)

    def applied(self, K: np.ndarray) -> np.ndarray:
        """The true K of a camera whose camera_info says `K`."""
        out = np.array(K, float)
        out[0, 0] *= 1.0 + self.focal_rel
        out[1, 1] *= 1.0 + self.focal_rel
        out[0, 2] += self.principal_px[0]
        out[1, 2] += self.principal_px[1]
        return out


@dataclass(frozen=True)
class CameraErrors:
    """The camera's true mount error [deg, roll pitch yaw about uav/base_link] and intrinsics
    errors, and each marker's printed side [m]."""

    mount_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    color: IntrinsicsError = IntrinsicsError()
    depth: IntrinsicsError = IntrinsicsError()
    marker_size_m: dict[str, float] = field(default_factory=dict)  # by UGV name; absent: MARKER_SIZE_M

    @classmethod
    def drawn(cls, model: SimCameraConfig, seed: int, ugvs: list[str]) -> "CameraErrors":
        """The errors of run `seed`: the fixed `mount_error_deg` plus a draw of each spread."""
        mount = np.asarray(model.mount_error_deg, float) + model.mount_error_sigma_deg * \
            stream(seed, "error/mount").standard_normal(3)

        def intrinsics(kind: str) -> IntrinsicsError:
            g = stream(seed, f"error/intrinsics/{kind}")
            f, cx, cy = g.standard_normal(3)
            return IntrinsicsError(model.focal_error_pct / 100.0 * float(f),
                                   (model.principal_point_error_px * float(cx), model.principal_point_error_px * float(cy)))

        sizes = {name: MARKER_SIZE_M * (1.0 + model.marker_size_error_pct / 100.0
                                        * float(stream(seed, f"error/marker/{name}").standard_normal()))
                 for name in ugvs}
        return cls(tuple(float(v) for v in mount), intrinsics("color"), intrinsics("depth"), sizes)


@dataclass(frozen=True)
class EstimateBias:
    """The UAV pose estimate's constant error: position [m, map ENU] and attitude (a rotation
    applied in the body frame, like a mocap rigid body defined off the body axes)."""

    position_m: np.ndarray
    R_body: np.ndarray

    @classmethod
    def drawn(cls, cfg: Px4Config, seed: int) -> "EstimateBias":
        g = stream(seed, "error/px4")
        dp, da = g.standard_normal(3), g.standard_normal(3)
        rotvec = np.radians(np.asarray(cfg.est_att_bias_sigma_deg, float)) * da
        return cls(cfg.est_pos_bias_sigma_m * dp, Rotation.from_rotvec(rotvec).as_matrix())
