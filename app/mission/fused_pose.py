"""One UGV's fused pose beside its scan-matched one: the EKF, its keyframes, and re-anchoring.

Beside each robot's scan-matched pose runs an EKF (pipeline/pose_fusion.py, robot_localization's
fusion of an absolute pose): predicted by the scan-matched increments, it changes nothing until an
absolute fix (a UAV sighting) comes. A fix that corrects the pose significantly re-anchors the
robot: its trajectory since the last anchor is bent onto the fix by a keyframe pose graph and its
map rebuilt from its keyframes at their corrected poses (the map is not shifted as a whole: only
the part since the last anchor bends), and its scan matcher continues from there.

The Fleet (app/mission/fleet.py) owns the robots; this module owns what their fusion keeps and
decides, and hands a re-anchor's new map and pose back for the Fleet to apply.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from app.interfaces import LaserScan
from pipeline.frames import interpolate_pose, invert, pose2d, yaw_of
from pipeline.occupancy import LogOddsGrid, MappingParams
from pipeline.pose_fusion import (STAMP_EPS_S, FixOutcome, FusionParams, PoseEKF, PoseFix, between, compose,
                                  correct_trajectory)


def xyt(T: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of a 4x4 planar transform."""
    return np.array([T[0, 3], T[1, 3], yaw_of(T)])


@dataclass(frozen=True)
class Keyframe:
    """A scan kept to rebuild the robot's map from a corrected trajectory: its stamp [s], the
    scan itself (ranges, angles, T_base_scan) and its scan-matched pose in the robot's odom frame."""

    stamp_s: float
    scan: LaserScan
    T_odom_base: np.ndarray


@dataclass(frozen=True)
class Reanchor:
    """What a re-anchor hands back to the robot: its map rebuilt from the bent keyframes, its
    scan-matched pose now, and the correction its scan matcher applies to the raw odometry."""

    grid: LogOddsGrid
    T_odom_base: np.ndarray
    T_fix: np.ndarray


@dataclass
class Localization:
    """One robot's fused pose: the EKF, the keyframes since its start (the last re-anchor's among
    them), the recent scans a fix in the past goes back to, and counts."""

    ekf: PoseEKF
    R_map_odom: np.ndarray = field(default_factory=lambda: np.eye(2))  # the robot's odom frame in `map`
    keyframes: list[Keyframe] = field(default_factory=list)
    anchor_s: float | None = None  # stamp of the keyframe the next pose graph holds fixed
    recent: deque[Keyframe] = field(default_factory=deque)  # every scan of the EKF's history
    T_odom_last: np.ndarray = field(default_factory=lambda: np.eye(4))  # scan-matched pose of the last increment
    T_raw_last: np.ndarray = field(default_factory=lambda: np.eye(4))  # raw odometry of the last scan
    accepted: int = 0
    rejected: int = 0
    reanchors: int = 0

    @classmethod
    def starting(cls, T_map_odom: np.ndarray, t0: float, params: FusionParams) -> "Localization":
        """At the robot's initial pose `T_map_odom` (the UAV's estimate) at `t0`."""
        return cls(PoseEKF(t0, xyt(T_map_odom), params=params), np.array(T_map_odom[:2, :2], float),
                   recent=deque(maxlen=params.history_length))

    def set_params(self, params: FusionParams) -> None:
        if self.ekf.params != params:
            self.ekf.set_params(params)
            self.recent = deque(self.recent, maxlen=params.history_length)

    def counts(self) -> dict[str, int]:
        return {"accepted": self.accepted, "rejected": self.rejected, "reanchors": self.reanchors}

    def track(self, scan: LaserScan, T_odom_base: np.ndarray, T_raw: np.ndarray, *,
              degenerate_axis: np.ndarray | None = None, degenerate_var_per_m: float = 0.0) -> None:
        """The EKF predicted by the increment of the scan-matched pose `T_odom_base` since the last
        scan (`T_raw`: the raw odometry it was placed on); the scan kept as a keyframe after
        keyframe_distance_m or keyframe_angle_deg. A match that kept the odometry along
        `degenerate_axis` (odom frame, a featureless corridor's) adds `degenerate_var_per_m` per
        metre driven along it to the EKF's prediction there (its alphas' noise is the same in every
        direction, where the scan held the others down)."""
        p = self.ekf.params
        extra = None
        if degenerate_axis is not None:
            along = abs(float((T_odom_base[:2, 3] - self.T_odom_last[:2, 3]) @ degenerate_axis))
            u = self.R_map_odom @ degenerate_axis
            extra = np.zeros((3, 3))
            extra[:2, :2] = degenerate_var_per_m * along * np.outer(u, u)
        self.ekf.predict(scan.stamp_s, between(xyt(self.T_odom_last), xyt(T_odom_base)), extra)
        self.T_odom_last, self.T_raw_last = T_odom_base, T_raw
        kf = Keyframe(scan.stamp_s, scan, T_odom_base)
        self.recent.append(kf)
        if self.keyframes:
            d = between(xyt(self.keyframes[-1].T_odom_base), xyt(T_odom_base))
            if math.hypot(d[0], d[1]) < p.keyframe_distance_m and abs(math.degrees(d[2])) < p.keyframe_angle_deg:
                return
        self.keyframes.append(kf)
        if self.anchor_s is None:
            self.anchor_s = kf.stamp_s
        if len(self.keyframes) > p.keyframes_max:
            self._thin()

    def _thin(self) -> None:
        """Every other keyframe before the anchor dropped (those keep their poses for good; the
        ones since the anchor are the next pose graph's), or, with none before it, the oldest."""
        anchor_s = -math.inf if self.anchor_s is None else self.anchor_s
        before = [k for k in self.keyframes if k.stamp_s < anchor_s]
        if len(before) >= 2:
            drop = {id(k) for k in before[1::2]}
            self.keyframes = [k for k in self.keyframes if id(k) not in drop]
        else:
            self.keyframes.pop(0)
            self.anchor_s = self.keyframes[0].stamp_s

    def fuse(self, fix: PoseFix, T_map_odom: np.ndarray, T_odom_base: np.ndarray,
             raw_at: Callable[[float, np.ndarray], np.ndarray], mapping: MappingParams
             ) -> tuple[FixOutcome, Reanchor | None]:
        """The absolute pose `fix` (stamped at capture on the scans' clock) fused into the EKF of a
        robot now at `T_map_odom @ T_odom_base`. An accepted fix whose correction of the pose now is
        significant (fusion.reanchor_m or reanchor_deg, and reanchor_chi2 beyond the fix's own
        noise) re-anchors (the Reanchor to apply); a smaller one only updates the EKF. A fix older
        than the scans kept (fusion.history_length, or the fix that last re-anchored) is refused.
        `raw_at(t, default)`: the raw odometry at `t`, carrying a fix past the newest scan."""
        p = self.ekf.params
        if self.recent and fix.stamp_s < self.recent[0].stamp_s - STAMP_EPS_S:
            self.rejected += 1
            return FixOutcome(False, f"stamped {self.recent[0].stamp_s - fix.stamp_s:.2f} s before the oldest scan "
                                     f"kept (history_length {p.history_length}, or the last re-anchor)", 0.0, 0.0, False), None
        fix = self._at_scan(fix, raw_at)
        reason = self.ekf.update(fix)
        if reason:
            self.rejected += 1
            return FixOutcome(False, reason, 0.0, 0.0, False), None
        self.accepted += 1
        now = xyt(T_map_odom @ T_odom_base)
        fused = self.ekf.mean
        corr = between(now, fused)
        corr_m, corr_deg = math.hypot(corr[0], corr[1]), math.degrees(abs(corr[2]))
        e = fused - now
        e[2] = math.remainder(e[2], math.tau)
        d2 = float(e @ np.linalg.solve(fix.covariance, e))
        if (corr_m < p.reanchor_m and corr_deg < p.reanchor_deg) or d2 < p.reanchor_chi2 or not self.recent:
            return FixOutcome(True, f"correction {corr_m:.3f} m, {corr_deg:.1f} deg (Mahalanobis^2 {d2:.1f}): "
                                    "not significant, EKF only", corr_m, corr_deg, False), None
        return FixOutcome(True, "", corr_m, corr_deg, True), self._reanchor(fix, T_map_odom, mapping)

    def _at_scan(self, fix: PoseFix, raw_at: Callable[[float, np.ndarray], np.ndarray]) -> PoseFix:
        """`fix` carried back by the robot's own motion to the scan at or before its stamp, where the
        EKF and the keyframes have states: the motion between the scans either side of the stamp,
        interpolated, or, past the newest scan, the wheel odometry's since it."""
        before = [k for k in self.recent if k.stamp_s <= fix.stamp_s + STAMP_EPS_S]
        if not before:
            return fix
        k = before[-1]
        after = [q for q in self.recent if q.stamp_s > fix.stamp_s + STAMP_EPS_S]
        if after:
            T_at = interpolate_pose(k.stamp_s, k.T_odom_base, after[0].stamp_s, after[0].T_odom_base, fix.stamp_s)
        else:
            T_at = self.T_odom_last @ invert(self.T_raw_last) @ raw_at(fix.stamp_s, self.T_raw_last)
        back = between(xyt(T_at), xyt(k.T_odom_base))
        x, y, yaw = compose(fix.xyt, back)
        return PoseFix(k.stamp_s, float(x), float(y), float(yaw), fix.covariance)

    def _reanchor(self, fix: PoseFix, T_map_odom: np.ndarray, mapping: MappingParams) -> Reanchor:
        """The trajectory since the anchor bent onto `fix`; the map rebuilt from the keyframes."""
        at_fix = [k for k in self.recent if k.stamp_s <= fix.stamp_s + STAMP_EPS_S]
        fix_kf = at_fix[-1] if at_fix else self.recent[0]
        now_kf = self.recent[-1]
        anchor_s = -math.inf if self.anchor_s is None else self.anchor_s
        kept = [k for k in self.keyframes if k.stamp_s < anchor_s]
        nodes = {k.stamp_s: k for k in self.keyframes if k.stamp_s >= anchor_s}
        nodes.setdefault(fix_kf.stamp_s, fix_kf)
        nodes.setdefault(now_kf.stamp_s, now_kf)
        graph = [nodes[s] for s in sorted(nodes)]
        poses = np.array([xyt(T_map_odom @ k.T_odom_base) for k in graph])
        # by stamp: after a re-anchor the anchor's keyframe and its scan in `recent` are two copies
        # (a Keyframe's == compares arrays)
        fix_i = [k.stamp_s for k in graph].index(fix_kf.stamp_s)
        if fix_i == 0:
            # the fix is of the anchor's own instant (the first scan): nothing before it to hold,
            # the trajectory moves rigidly with it
            corrected = np.array([compose(fix.xyt, between(poses[fix_i], q)) for q in poses])
        else:
            corrected = correct_trajectory(poses, fix_i, fix, params=self.ekf.params)
        T_odom_map = invert(T_map_odom)
        bent = {k.stamp_s: Keyframe(k.stamp_s, k.scan, T_odom_map @ pose2d(*c)) for k, c in zip(graph, corrected)}
        was_keyframe = {k.stamp_s for k in self.keyframes} | {fix_kf.stamp_s}
        self.keyframes = kept + [bent[s] for s in sorted(bent) if s in was_keyframe]
        self.anchor_s = fix_kf.stamp_s
        grid = LogOddsGrid(params=mapping)
        for k in self.keyframes:
            grid.update(k.scan.ranges, k.scan.angles, k.T_odom_base, T_base_laser=k.scan.T_base_scan)
        # the scans since the fix follow it by their odometry: the fix node's correction moves them
        # rigidly, and a later fix of an instant among them still finds its state
        T_bend = bent[fix_kf.stamp_s].T_odom_base @ invert(fix_kf.T_odom_base)
        self.recent = deque([Keyframe(k.stamp_s, k.scan, T_bend @ k.T_odom_base) for k in self.recent
                             if k.stamp_s >= fix_kf.stamp_s], maxlen=self.recent.maxlen)
        T_now = self.recent[-1].T_odom_base
        self.T_odom_last = T_now
        self.ekf.rebase(fix_kf.stamp_s, xyt(T_map_odom @ bent[fix_kf.stamp_s].T_odom_base))
        self.reanchors += 1
        return Reanchor(grid, T_now, T_now @ invert(self.T_raw_last))
