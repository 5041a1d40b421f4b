"""The latest depth frame kept with what placed it, and its segmentation re-run with other
parameters: the console's live preview of a threshold change (issue 15, "tuning you can see").

The mission keeps one `LatestDepth` per processed depth frame (a reference to arrays it has
already, no copy, no work in its step). When the operator changes a segmentation parameter,
`preview` segments that frame again with the new values, with the pose and UGV footprints the
mission used, so the effect shows at once, also when the UAV has landed and no frame comes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.frames import PoseBuffer
from pipeline.obstacles import DepthFrame, ObstacleParams, ObstacleResult, UgvFootprint, segment

# the parameters that change one frame's segmentation (the fusion ones act over frames only)
SEGMENTATION_KEYS = tuple(k for k in ObstacleParams.__dataclass_fields__
                          if not k.startswith(("fusion_", "thesis_erase")))


@dataclass(frozen=True, eq=False)
class LatestDepth:
    """One processed depth frame: the frame, its result, and what that result was computed with.

    now_s: processing time (the thesis's pose lookup); ugvs: the footprints removed;
    params: the parameters of `result`; seq: the mission's count of processed frames.
    """
    frame: DepthFrame
    result: ObstacleResult
    ugvs: tuple[UgvFootprint, ...]
    params: ObstacleParams
    now_s: float
    seq: int

    @property
    def T_map_uav(self) -> np.ndarray:
        """(4, 4) the UAV pose the result was placed with (`map` <- `uav/base_link`)."""
        return self.result.T_map_camera @ np.linalg.inv(np.asarray(self.frame.T_uav_camera, dtype=float))


def same_segmentation(a: ObstacleParams, b: ObstacleParams) -> bool:
    """True when `a` and `b` segment a frame alike (they may differ in fusion parameters)."""
    return all(getattr(a, k) == getattr(b, k) for k in SEGMENTATION_KEYS)


def preview(latest: LatestDepth, params: ObstacleParams, *, seed: int | None = None) -> ObstacleResult:
    """`latest`'s frame segmented with `params`: its own result when they segment alike, else a
    fresh run with the same pose (at the frame's stamp, also the thesis's 'latest' one: the pose
    it was placed with) and the same UGV footprints (`seed` as in obstacles.segment). Never
    raises NoPose."""
    if same_segmentation(latest.params, params):
        return latest.result
    poses = PoseBuffer(max_age_s=float("inf"))
    poses.insert(latest.frame.stamp_s, latest.T_map_uav)
    return segment(latest.frame, poses, now_s=max(latest.now_s, latest.frame.stamp_s), ugvs=latest.ugvs,
                   params=params, seed=seed)
