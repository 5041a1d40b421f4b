"""UGV initial poses in `map` from ArUco readings taken during the survey (thesis section 3.4).

Each reading follows the chain of eq. 3.1, map <- UAV <- camera <- marker:
`T_map_marker = T_map_uav @ T_uav_camera @ T_camera_marker`. Two estimators share one
interface (`make_estimator`): feed them every processed frame with `add`, ask `ready` and
`result` per marker id.

- `thesis` (Algorithm 1 and the public code, DESIGN section 7): the UAV pose looked up at
  "latest" when the frame is processed; a reading kept only if it differs from the previous one;
  the gate opens when `length > min_readings` (Algorithm 1 line 7; the text says "at least ten")
  and more than `min_seconds` have passed since the first reading; then the component-wise mean
  of x, y, z and of the raw quaternion components (scalar-last, w >= 0, no sign alignment), yaw
  of that mean quaternion, and eq. 3.2: UGV = mean + offset * (cos yaw, sin yaw). Frozen once
  published.
- `default`: the UAV pose interpolated at the frame's capture stamp; of the two IPPE solutions
  the one whose normal is nearer map +z (the marker lies flat on the UGV); readings weighted by
  the view (near nadir, near the image centre, low reprojection error, near); outliers rejected
  by median/MAD on position and yaw; weighted mean position, chordal L2 rotation mean
  (scipy `Rotation.mean`), yaw wrapped properly at +-180 deg. Gate: at least `min_readings`
  readings spanning at least `min_seconds` of capture time. Keeps refining after it opens.

Marker mounting (both estimators, eq. 3.2): the marker's +x is the UGV's +x and the UGV centre
lies `marker_offset_m` along the marker's +x from the marker centre, i.e. the marker is mounted
at base_link x = -marker_offset_m.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Iterable, cast

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.frames import PoseBuffer, wrap_angle, pose2d
from pipeline.localization_params import LocalizationParams
from pipeline.markers import FrameDetections, MarkerDetection

log = logging.getLogger(__name__)


class NotLocalized(LookupError):
    """A UGV without an initial pose yet, and why (never seen, too few readings, too short)."""

    def __init__(self, marker_id: int, reason: str):
        self.marker_id = marker_id
        self.reason = reason
        super().__init__(f"marker {marker_id}: {reason}")


@dataclass(frozen=True)
class UgvPoseEstimate:
    """Initial pose of one UGV (its base_link centre) in `map`.

    `covariance` is that of the estimate (not of one reading) over (x [m], y [m], yaw [rad]).
    """

    marker_id: int
    x: float  # [m]
    y: float  # [m]
    yaw: float  # [rad] in [-pi, pi)
    covariance: np.ndarray  # (3, 3)
    readings: int  # readings averaged
    outliers: int  # readings rejected as outliers
    first_stamp_s: float
    last_stamp_s: float
    estimator: str
    marker_position: tuple[float, float, float]  # mean marker centre in map [m]

    @property
    def pose(self) -> np.ndarray:
        """[x, y, yaw] in map ([m], [m], [rad])."""
        return np.array([self.x, self.y, self.yaw])

    @property
    def T_map_base(self) -> np.ndarray:
        """4x4 pose of the UGV's base_link in map (also its odom frame's initial pose)."""
        return pose2d(self.x, self.y, self.yaw)


@dataclass(frozen=True)
class LocalizationStatus:
    """Where one UGV's localization stands: `state` is never_seen, collecting or localized."""

    marker_id: int
    state: str
    readings: int
    seconds: float  # since the first reading (the gate's clock)
    reason: str


@dataclass
class _Track:
    """Readings of one marker id."""

    stamps: list = field(default_factory=list)  # capture stamps [s]
    clock: list = field(default_factory=list)  # the gate's clock at each reading [s]
    T_map_marker: list = field(default_factory=list)  # (4, 4) each
    T_map_camera: list = field(default_factory=list)  # (4, 4) the camera's pose each reading was taken through
    weights: list = field(default_factory=list)
    seen: set = field(default_factory=set)  # capture stamps taken
    first_clock: float = float("inf")  # oldest gate clock of a reading
    last_clock: float | None = None  # newest gate clock seen by `add`
    published: UgvPoseEstimate | None = None
    cache: tuple[int, UgvPoseEstimate | None] = (-1, None)

    def append(self, stamp_s: float, clock: float, T_map_marker: np.ndarray, T_map_camera: np.ndarray,
               weight: float) -> None:
        self.seen.add(stamp_s)
        self.stamps.append(stamp_s)
        self.clock.append(clock)
        self.first_clock = min(self.first_clock, clock)
        self.T_map_marker.append(T_map_marker)
        self.T_map_camera.append(T_map_camera)
        self.weights.append(weight)

    @property
    def seconds(self) -> float:
        """Gate clock elapsed since the first reading [s]."""
        return 0.0 if not self.stamps else float(cast(float, self.last_clock) - self.first_clock)


def _marker_yaw(T: np.ndarray) -> float:
    return float(np.arctan2(T[1, 0], T[0, 0]))


class _Estimator:
    """Shared bookkeeping: tracks per expected id, the gate, statuses. Subclasses pick poses and average."""

    name = ""
    strict_gate = False  # the thesis's gate compares with > instead of >=

    def __init__(self, params: LocalizationParams, T_uav_camera: np.ndarray, expected_ids: Iterable[int]):
        self.params = params
        self.T_uav_camera = np.asarray(T_uav_camera, dtype=float)
        if self.T_uav_camera.shape != (4, 4):
            raise ValueError(f"T_uav_camera has shape {self.T_uav_camera.shape}: must be (4, 4)")
        self.expected_ids = tuple(int(i) for i in expected_ids)
        self._tracks = {i: _Track() for i in self.expected_ids}
        self.frames = 0
        self.frames_without_pose = 0

    # -- feeding -------------------------------------------------------------------------------
    def add(self, detections: FrameDetections | Iterable[MarkerDetection], *, stamp_s: float, now_s: float,
            poses: PoseBuffer) -> list[int]:
        """Take one processed frame; return the marker ids whose gate opened with it.

        `stamp_s`: the frame's capture time; `now_s`: when it is processed (same clock as the
        UAV pose stamps in `poses`, the history of T_map_uav). Call it for every frame, with or
        without markers: the gate's timer also advances on frames without a reading.
        """
        dets = detections.detections if isinstance(detections, FrameDetections) else tuple(detections)
        self.frames += 1
        clock = self._clock(stamp_s, now_s)
        T_map_uav = None
        if dets:
            try:
                T_map_uav = self._uav_pose(poses, stamp_s=stamp_s, now_s=now_s)
            except LookupError as e:
                self.frames_without_pose += 1
                log.debug("frame at t=%.3f s dropped: %s", stamp_s, e)
        seen = set()
        if T_map_uav is not None:
            T_map_camera = T_map_uav @ self.T_uav_camera
            for d in dets:
                track = self._tracks.get(d.marker_id)
                if track is None or d.marker_id in seen:
                    continue  # unknown or duplicate ids are reported by the detector
                seen.add(d.marker_id)
                self._take(track, d, T_map_camera, stamp_s=stamp_s, clock=clock)
        opened = []
        for mid, track in self._tracks.items():
            if track.stamps:
                track.last_clock = clock if track.last_clock is None else max(track.last_clock, clock)
            if track.published is None and all(self._gate(len(track.stamps), track.seconds)):
                track.published = self._estimate(mid, track)
                if track.published is not None:
                    opened.append(mid)
                    log.info("marker %d localized (%s): x=%.3f y=%.3f yaw=%.1f deg from %d readings",
                             mid, self.name, track.published.x, track.published.y,
                             np.degrees(track.published.yaw), track.published.readings)
        return opened

    def remount(self, T_uav_camera: np.ndarray) -> None:
        """The camera's mount as calibrated (pipeline/mount_calibration.py): every reading taken
        so far is placed again through it, and the published estimates are made anew from them
        (readings and gate unchanged: a calibration refines a pose, it does not localize)."""
        new = np.asarray(T_uav_camera, dtype=float)
        Q = np.linalg.inv(self.T_uav_camera) @ new  # old camera -> new camera, in the camera frame
        self.T_uav_camera = new
        for mid, t in self._tracks.items():
            placed = [(Tc @ Q, Tc @ Q @ np.linalg.inv(Tc) @ T) for Tc, T in zip(t.T_map_camera, t.T_map_marker)]
            t.T_map_camera = [c for c, _ in placed]
            t.T_map_marker = [m for _, m in placed]
            t.cache = (-1, None)
            if t.published is not None:  # from the readings it was published from (the thesis's stays frozen)
                n = t.published.readings + t.published.outliers
                t.published = self._estimate(mid, _Track(t.stamps[:n], t.clock[:n], t.T_map_marker[:n],
                                                         t.T_map_camera[:n], t.weights[:n])) or t.published

    # -- asking --------------------------------------------------------------------------------
    def ready(self, marker_id: int) -> bool:
        return self._track(marker_id).published is not None

    def result(self, marker_id: int) -> UgvPoseEstimate:
        """The UGV's initial pose; raises NotLocalized saying why when there is none."""
        st = self.status(marker_id)
        if st.state != "localized":
            raise NotLocalized(marker_id, st.reason)
        return self._current(marker_id)

    def results(self) -> dict[int, UgvPoseEstimate]:
        """Every localized marker id -> its estimate (asked twice a step: without result()'s
        status, whose reason is only wanted when there is no estimate)."""
        return {m: self._current(m) for m in self.expected_ids if self.ready(m)}

    def status(self, marker_id: int) -> LocalizationStatus:
        t = self._track(marker_id)
        n = len(t.stamps)
        secs = t.seconds
        p = self.params
        if t.published is not None:
            return LocalizationStatus(marker_id, "localized", n, secs, f"localized from {n} readings")
        if n == 0:
            why = f"marker {marker_id} never seen in {self.frames} frames"
            if self.frames_without_pose:
                why += f" ({self.frames_without_pose} frames had no UAV pose)"
            return LocalizationStatus(marker_id, "never_seen", 0, 0.0, why)
        enough, long_enough = self._gate(n, secs)
        cmp = "more than" if self.strict_gate else "at least"
        parts = []
        if not enough:
            parts.append(f"{n} readings, needs {cmp} {p.min_readings}")
        if not long_enough:
            parts.append(f"seen for {secs:.1f} s, needs {cmp} {p.min_seconds:.1f} s")
        reason = "; ".join(parts) or "all readings rejected as outliers"
        return LocalizationStatus(marker_id, "collecting", n, secs, f"marker {marker_id}: {reason}")

    def last_seen(self, marker_id: int) -> tuple[float, float] | None:
        """Where the newest reading put the marker [m] in map (None: never read): where to look
        again for a UGV short of readings."""
        t = self._track(marker_id)
        if not t.T_map_marker:
            return None
        T = t.T_map_marker[-1]
        return float(T[0, 3]), float(T[1, 3])

    def _gate(self, n: int, secs: float) -> tuple[bool, bool]:
        """(enough readings, long enough) for `n` readings over `secs` seconds of the gate's clock."""
        p = self.params
        if self.strict_gate:  # Algorithm 1 line 7: length > 10 and timeElapsed > 5 s
            return n > p.min_readings, secs > p.min_seconds
        return n >= p.min_readings, secs >= p.min_seconds

    def _track(self, marker_id: int) -> _Track:
        try:
            return self._tracks[int(marker_id)]
        except KeyError:
            raise NotLocalized(marker_id, f"marker {marker_id} is not one of the expected ids "
                                          f"{list(self.expected_ids)}") from None

    def _current(self, marker_id: int) -> UgvPoseEstimate:
        return cast(UgvPoseEstimate, self._track(marker_id).published)  # result() asks only once localized

    # -- hooks ---------------------------------------------------------------------------------
    def _clock(self, stamp_s: float, now_s: float) -> float:
        raise NotImplementedError

    def _uav_pose(self, poses: PoseBuffer, *, stamp_s: float, now_s: float) -> np.ndarray:
        raise NotImplementedError

    def _take(self, track: _Track, d: MarkerDetection, T_map_camera: np.ndarray, *, stamp_s: float,
              clock: float) -> None:
        raise NotImplementedError

    def _estimate(self, marker_id: int, track: _Track) -> UgvPoseEstimate | None:
        raise NotImplementedError


def _estimate_covariance(xy: np.ndarray, yaw: np.ndarray, w: np.ndarray, centre: np.ndarray,
                         yaw0: float) -> np.ndarray:
    """Covariance (3, 3) of a weighted mean of per-reading (x, y, yaw), yaw residuals wrapped."""
    r = np.column_stack([xy - centre, wrap_angle(yaw - yaw0)])
    w = w / w.sum()
    n_eff = 1.0 / np.sum(w ** 2)
    cov = (r * w[:, None]).T @ r
    return cov / max(n_eff - 1.0, 1.0)


class ThesisEstimator(_Estimator):
    """Algorithm 1 as published (see the module docstring); the faithful baseline."""

    name = "thesis"
    strict_gate = True

    def _clock(self, stamp_s: float, now_s: float) -> float:
        return now_s  # the node's own clock, when it handles the reading

    def _uav_pose(self, poses: PoseBuffer, *, stamp_s: float, now_s: float) -> np.ndarray:
        return poses.latest(now_s)[1]  # tf lookup at time 0: "latest"

    def _take(self, track, d, T_map_camera, *, stamp_s, clock):
        T = T_map_camera @ d.T_camera_marker
        if track.T_map_marker and np.array_equal(T, track.T_map_marker[-1]):
            return  # "if currentArucoReading != prevArucoReading"
        track.append(stamp_s, clock, T, T_map_camera, 1.0)

    def _estimate(self, marker_id, track):
        T = np.stack(track.T_map_marker)
        # Scalar-last with w >= 0, as a matrix-to-quaternion conversion hands them out: the
        # sign flips when the yaw crosses +-180 deg, and the component mean has no defence.
        q = Rotation.from_matrix(T[:, :3, :3]).as_quat(canonical=True)
        mean_xyz = T[:, :3, 3].mean(axis=0)
        mean_q = q.mean(axis=0)
        if np.linalg.norm(mean_q) < 1e-9:
            yaw = 0.0  # tf's quaternion_matrix returns identity for a null quaternion
        else:
            yaw = float(Rotation.from_quat(mean_q).as_euler("ZYX")[0])
        off = self.params.marker_offset_m
        x = mean_xyz[0] + off * np.cos(yaw)
        y = mean_xyz[1] + off * np.sin(yaw)
        yaws = np.array([_marker_yaw(t) for t in T])
        centres = T[:, :2, 3] + off * np.column_stack([np.cos(yaws), np.sin(yaws)])
        cov = _estimate_covariance(centres, yaws, np.ones(len(T)), np.array([x, y]), yaw)
        return UgvPoseEstimate(marker_id, float(x), float(y), float(wrap_angle(yaw)), cov, len(T), 0,
                               track.stamps[0], track.stamps[-1], self.name, tuple(map(float, mean_xyz)))


def marker_in_map(d: MarkerDetection, T_map_camera: np.ndarray,
                  p: LocalizationParams) -> tuple[np.ndarray, float] | None:
    """One reading's marker pose in map and its reprojection error [px], or None when the marker
    looks tilted past `max_tilt_deg`. The marker lies flat: of the two IPPE solutions take the one
    nearer map +z, unless it fits much worse than the best (then the view, not the ambiguity, decides)."""
    up = []
    for Tc, err in ((d.T_camera_marker, d.reprojection_error_px),
                    (d.T_camera_marker_alt, d.alt_reprojection_error_px)):
        T = T_map_camera @ Tc
        up.append((T[2, 2], err, T))
    cos_tilt, err, T = max((u for u in up if u[1] <= p.max_reprojection_error_px), key=lambda u: u[0], default=up[0])
    if cos_tilt < np.cos(np.radians(p.max_tilt_deg)):
        return None
    return T, float(err)


def ugv_from_marker(T_map_marker: np.ndarray, p: LocalizationParams) -> tuple[float, float, float]:
    """The UGV's (x [m], y [m], yaw [rad]) in map from its marker's pose (`marker_offset_m` ahead of the marker)."""
    yaw = _marker_yaw(T_map_marker)
    off = p.marker_offset_m
    return (float(T_map_marker[0, 3] + off * np.cos(yaw)), float(T_map_marker[1, 3] + off * np.sin(yaw)),
            float(wrap_angle(yaw)))


class DefaultEstimator(_Estimator):
    """Stamp-synchronised, weighted, robust estimator (see the module docstring)."""

    name = "default"

    def _clock(self, stamp_s: float, now_s: float) -> float:
        return stamp_s

    def _uav_pose(self, poses: PoseBuffer, *, stamp_s: float, now_s: float) -> np.ndarray:
        return poses.at(stamp_s)

    def _take(self, track, d, T_map_camera, *, stamp_s, clock):
        if stamp_s in track.seen:
            return  # the same frame again (frames may arrive out of order: any other is new)
        p = self.params
        taken = marker_in_map(d, T_map_camera, p)
        if taken is None:
            return
        T, err = taken
        w_centre = np.exp(-(d.image_radius / p.weight_centre_sigma) ** 2)
        w_err = 1.0 / (1.0 + (err / p.weight_reprojection_px) ** 2)
        w_view = np.cos(d.view_angle_rad) ** 2
        w_dist = 1.0 / max(d.distance_m, 0.05) ** 2
        track.append(stamp_s, clock, T, T_map_camera, float(w_centre * w_err * w_view * w_dist))

    def _current(self, marker_id):
        track = self._track(marker_id)
        n = len(track.stamps)
        if track.cache[0] != n:
            track.cache = (n, self._estimate(marker_id, track))
        return track.cache[1] or track.published

    def _estimate(self, marker_id, track):
        p = self.params
        T = np.stack(track.T_map_marker)
        w = np.asarray(track.weights)
        yaws = np.arctan2(T[:, 1, 0], T[:, 0, 0])
        off = p.marker_offset_m
        centres = T[:, :2, 3] + off * np.column_stack([np.cos(yaws), np.sin(yaws)])
        # Robust centre and spread: medians are immune to the odd bad frame.
        yaw_c = float(np.arctan2(np.sin(yaws).sum(), np.cos(yaws).sum()))
        dyaw = wrap_angle(yaws - yaw_c)
        yaw_med = yaw_c + float(np.median(dyaw))
        dyaw = wrap_angle(yaws - yaw_med)
        med = np.median(centres, axis=0)
        dist = np.linalg.norm(centres - med, axis=1)
        s_pos = max(1.4826 * float(np.median(dist)), p.outlier_floor_m)
        s_yaw = max(1.4826 * float(np.median(np.abs(dyaw))), np.radians(p.outlier_floor_deg))
        keep = (dist <= p.outlier_k * s_pos) & (np.abs(dyaw) <= p.outlier_k * s_yaw)
        if keep.sum() == 0:
            return None
        Tk, wk = T[keep], w[keep]
        R_mean = Rotation.from_matrix(Tk[:, :3, :3]).mean(weights=wk)
        yaw = float(wrap_angle(R_mean.as_euler("ZYX")[0]))
        marker = (Tk[:, :3, 3] * wk[:, None]).sum(axis=0) / wk.sum()
        xy = marker[:2] + off * np.array([np.cos(yaw), np.sin(yaw)])
        cov = _estimate_covariance(centres[keep], yaws[keep], wk, xy, yaw)
        stamps = np.asarray(track.stamps)[keep]
        return UgvPoseEstimate(marker_id, float(xy[0]), float(xy[1]), yaw, cov, int(keep.sum()),
                               int((~keep).sum()), float(stamps.min()), float(stamps.max()), self.name,
                               tuple(map(float, marker)))


def make_estimator(params: LocalizationParams, T_uav_camera: np.ndarray, expected_ids: Iterable[int]) -> _Estimator:
    """The estimator `params.estimator` names, for the UGV markers `expected_ids`.

    `T_uav_camera`: 4x4 pose of the colour camera's optical frame in the UAV body frame
    (e.g. `transform(R_BODY_DOWNCAM, lever_arm)`).
    """
    cls = {"thesis": ThesisEstimator, "default": DefaultEstimator}[params.estimator]
    return cls(params, T_uav_camera, expected_ids)
