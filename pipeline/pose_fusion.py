"""A UGV's pose fused from its scan-matched odometry and absolute fixes (the UAV's sightings).

:class:`PoseEKF` is robot_localization's ekf_node for one planar robot in `map`: the state
(x, y, yaw) is predicted by the body-frame increments of the scan-matched pose between
consecutive scans, with AMCL's odometry motion noise (variance growing with the distance driven
and the angle turned), and corrected by an absolute :class:`PoseFix` with its own covariance. A
fix is applied at its capture stamp: one older than the newest scan goes back into a bounded
history of states and the increments after it are re-applied (robot_localization's
smooth_lagged_data / history_length). A fix whose innovation fails a chi-square gate on the
Mahalanobis distance is rejected and the reason said.

:func:`correct_trajectory` is the pose-graph side: keyframe poses since the last anchor bent onto
a new fix, the anchor held fixed, relative edges from the odometry with the same motion noise
(least squares on SE(2), scipy's trust-region solver with a banded sparsity).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from pipeline.params import param

STAMP_EPS_S = 1e-9  # [s] a fix this close to a state's stamp is of its instant


@dataclass(frozen=True)
class FusionParams:
    # AMCL's odom_alpha1..4 (nav2 amcl, diff-drive model), here as variance rates so that the
    # noise of a path does not depend on how finely the scans cut it. Fitted to the scan-matched
    # increments against the simulator's truth under "field" realism (bench/fusion_fit.py, 4 arenas,
    # 2 s windows: the belief's NEES over the exploration then averages 3.1 over x, y, yaw; the
    # former guesses gave 0.6). Over longer windows the rates fall (10 s: alpha3 6e-5, 30 s: 2e-5):
    # scan matching against the robot's own map keeps its error bounded, it does not random-walk,
    # so rates fitted to a short window overstate a long drive's variance, the safe side for the gate
    alpha1: float = param(1.6e-4, unit="rad^2/rad", lo=0.0, hi=10.0,
                          doc="heading variance per radian turned (AMCL odom_alpha1)")
    alpha2: float = param(1.2e-3, unit="rad^2/m", lo=0.0, hi=10.0,
                          doc="heading variance per metre driven (AMCL odom_alpha2)")
    alpha3: float = param(1.0e-4, unit="m^2/m", lo=0.0, hi=10.0,
                          doc="position variance per metre driven (AMCL odom_alpha3)")
    alpha4: float = param(1.5e-5, unit="m^2/rad", lo=0.0, hi=10.0,
                          doc="position variance per radian turned (AMCL odom_alpha4)")
    initial_sigma_m: float = param(0.02, unit="m", lo=1e-4, hi=10.0,
                                   doc="position uncertainty of the UAV's initial pose (1 sigma)")
    initial_sigma_deg: float = param(1.0, unit="deg", lo=0.01, hi=180.0,
                                     doc="heading uncertainty of the UAV's initial pose (1 sigma)")
    gate_chi2: float = param(16.27, lo=0.1, hi=1e6,
                             doc="a fix whose squared Mahalanobis innovation exceeds this is rejected "
                                 "(chi-square, 3 dof: 16.27 is p 0.001)")
    history_length: int = param(100, lo=1, hi=10000,
                                doc="states kept for fixes stamped in the past (robot_localization's "
                                    "history_length, here in scans: 20 s at the LDS-01's 5 Hz)")
    keyframe_distance_m: float = param(0.3, unit="m", lo=0.01, hi=100.0,
                                       doc="a new keyframe after driving this far")
    keyframe_angle_deg: float = param(20.0, unit="deg", lo=0.1, hi=360.0,
                                      doc="or after turning this far")
    keyframes_max: int = param(600, lo=4, hi=100000,
                               doc="keyframes kept per robot; past it those before the anchor are thinned "
                                   "(every other one dropped)")
    graph_nodes_max: int = param(100, lo=3, hi=10000,
                                 doc="keyframes a pose graph solves for at most; the ones between are bent with "
                                     "their neighbours, in proportion to the distance driven")
    reanchor_m: float = param(0.05, unit="m", lo=0.0, hi=100.0,
                              doc="an accepted fix moving the pose this far (or reanchor_deg) re-anchors the map")
    reanchor_deg: float = param(2.0, unit="deg", lo=0.0, hi=180.0, doc="or turning it this far")
    reanchor_chi2: float = param(4.0, lo=0.0, hi=1e6,
                                 doc="and only if the correction is larger than the fix's own noise: its "
                                     "squared Mahalanobis distance under the fix's covariance")


def _checked_covariance(cov, what: str) -> np.ndarray:
    c = np.asarray(cov, dtype=float)
    if c.shape != (3, 3) or not np.all(np.isfinite(c)):
        raise ValueError(f"{what} must be a finite (3, 3) covariance of (x, y, yaw), got shape {c.shape}")
    if not np.allclose(c, c.T, atol=1e-12, rtol=1e-9):
        raise ValueError(f"{what} must be symmetric")
    if np.linalg.eigvalsh(c).min() <= 0.0:
        raise ValueError(f"{what} must be positive definite (eigenvalues {np.linalg.eigvalsh(c).round(12).tolist()})")
    return c


@dataclass(frozen=True)
class PoseFix:
    """An absolute pose of a UGV in `map` from one sighting, stamped at its capture [s]:
    (x, y) [m], yaw [rad], covariance (3, 3) of (x, y, yaw) [m^2, rad^2]."""

    stamp_s: float
    x: float
    y: float
    yaw: float
    covariance: np.ndarray

    def __post_init__(self):
        for k in ("stamp_s", "x", "y", "yaw"):
            v = getattr(self, k)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"PoseFix.{k} = {v!r}: must be a finite number")
        object.__setattr__(self, "covariance", _checked_covariance(self.covariance, "PoseFix.covariance"))

    @property
    def xyt(self) -> np.ndarray:
        return np.array([self.x, self.y, self.yaw])


@dataclass(frozen=True)
class PoseBelief:
    """A UGV's fused pose now: (x, y) [m], yaw [rad] in `map`, covariance (3, 3) [m^2, rad^2];
    the distance driven since its last accepted fix [m], that fix's stamp [s] (None before the
    first) and how many fixes were accepted."""

    x: float
    y: float
    yaw: float
    covariance: np.ndarray
    driven_since_fix_m: float
    last_fix_s: float | None
    fixes: int


@dataclass(frozen=True)
class FixOutcome:
    """What one fix did: accepted or why not, how far it moved the pose, and whether it
    re-anchored the robot's map."""

    accepted: bool
    reason: str  # why it was rejected, or that it was too small to re-anchor ("" when it re-anchored)
    correction_m: float
    correction_deg: float
    reanchored: bool


def wrap(a: float) -> float:
    return math.remainder(a, math.tau)


def compose(p: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Pose `p` (x, y, yaw) moved by the body-frame increment `d`."""
    c, s = math.cos(p[2]), math.sin(p[2])
    return np.array([p[0] + c * d[0] - s * d[1], p[1] + s * d[0] + c * d[1], wrap(p[2] + d[2])])


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The body-frame increment from pose `a` to pose `b` (both (x, y, yaw)): compose(a, it) == b."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap(b[2] - a[2])])


def motion_covariance(d: np.ndarray, p: FusionParams) -> np.ndarray:
    """(3, 3) covariance of a body-frame increment `d`: AMCL's alphas as variance rates."""
    dist, turn = math.hypot(d[0], d[1]), abs(d[2])
    var_xy = p.alpha3 * dist + p.alpha4 * turn
    return np.diag([var_xy, var_xy, p.alpha1 * turn + p.alpha2 * dist])


def moved(pose: np.ndarray, cov: np.ndarray, d: np.ndarray, p: FusionParams) -> tuple[np.ndarray, np.ndarray]:
    """`pose` with covariance `cov` moved by the increment `d`: the EKF's prediction (first-order
    propagation of both, the motion noise of `d` added)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    F = np.array([[1.0, 0.0, -s * d[0] - c * d[1]], [0.0, 1.0, c * d[0] - s * d[1]], [0.0, 0.0, 1.0]])
    G = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = F @ cov @ F.T + G @ motion_covariance(d, p) @ G.T
    return compose(pose, d), 0.5 * (out + out.T)


@dataclass
class _State:
    stamp_s: float
    delta: np.ndarray  # the increment that led here from the state before
    mean: np.ndarray
    cov: np.ndarray
    extra: np.ndarray | None = None  # (3, 3) noise in `map` the increment added beyond the alphas'


class PoseEKF:
    """One UGV's pose in `map` (x, y, yaw) and its covariance, from increments and fixes."""

    def __init__(self, stamp_s: float, pose: np.ndarray, *, params: FusionParams = FusionParams()):
        self.params = params
        cov = np.diag([params.initial_sigma_m ** 2] * 2 + [math.radians(params.initial_sigma_deg) ** 2])
        self._history: deque[_State] = deque(maxlen=params.history_length)
        self.reset(stamp_s, pose, cov)
        self.driven_since_fix_m = 0.0
        self.last_fix_s: float | None = None
        self.fixes = 0

    def reset(self, stamp_s: float, pose: np.ndarray, cov: np.ndarray) -> None:
        """Start over from `pose` with `cov`: the history goes."""
        self._history.clear()
        self._history.append(_State(stamp_s, np.zeros(3), np.asarray(pose, float).copy(), np.array(cov, float)))

    def rebase(self, stamp_s: float, pose: np.ndarray) -> None:
        """The state at `stamp_s` moved to `pose` (a pose graph's corrected one), its covariance
        kept, the increments after it re-applied; the states before it go (the trajectory before a
        re-anchor is settled)."""
        h = self._history
        k = max((i for i, s in enumerate(h) if s.stamp_s <= stamp_s + STAMP_EPS_S), default=0)
        kept = list(h)[k:]
        kept[0] = _State(kept[0].stamp_s, kept[0].delta, np.asarray(pose, float).copy(), kept[0].cov, kept[0].extra)
        h.clear()
        h.append(kept[0])
        for s in kept[1:]:
            h.append(self._propagate(h[-1], s.stamp_s, s.delta, s.extra))

    def set_params(self, params: FusionParams) -> None:
        self.params = params
        self._history = deque(self._history, maxlen=params.history_length)

    @property
    def mean(self) -> np.ndarray:
        return self._history[-1].mean.copy()

    @property
    def covariance(self) -> np.ndarray:
        return self._history[-1].cov.copy()

    @property
    def stamp_s(self) -> float:
        return self._history[-1].stamp_s

    def belief(self) -> PoseBelief:
        m = self._history[-1].mean
        return PoseBelief(float(m[0]), float(m[1]), float(m[2]), self.covariance, self.driven_since_fix_m,
                          self.last_fix_s, self.fixes)

    def _propagate(self, s: _State, stamp_s: float, delta: np.ndarray, extra: np.ndarray | None = None) -> _State:
        mean, cov = moved(s.mean, s.cov, delta, self.params)
        return _State(stamp_s, delta, mean, cov if extra is None else cov + extra, extra)

    def predict(self, stamp_s: float, delta, extra_cov: np.ndarray | None = None) -> None:
        """The robot moved by body-frame `delta` (dx, dy [m], dyaw [rad]) up to `stamp_s` [s];
        `extra_cov` (3, 3) in `map`: noise the increment carries beyond the alphas' (a scan match
        that kept the odometry along a featureless corridor)."""
        d = np.asarray(delta, float)
        self._history.append(self._propagate(self._history[-1], stamp_s, d,
                                             None if extra_cov is None else np.asarray(extra_cov, float)))
        self.driven_since_fix_m += math.hypot(d[0], d[1])

    def gate(self, fix: PoseFix) -> tuple[int, float, str]:
        """(index of the state the fix applies to, squared Mahalanobis distance of its innovation,
        why it is rejected or "")."""
        h = self._history
        if fix.stamp_s < h[0].stamp_s - STAMP_EPS_S:
            return -1, math.nan, (f"stamped {h[0].stamp_s - fix.stamp_s:.2f} s before the oldest state kept "
                                  f"({len(h)} states, history_length {self.params.history_length})")
        k = max(i for i, s in enumerate(h) if s.stamp_s <= fix.stamp_s + STAMP_EPS_S)
        s = h[k]
        y = fix.xyt - s.mean
        y[2] = wrap(y[2])
        d2 = float(y @ np.linalg.solve(s.cov + fix.covariance, y))
        if d2 > self.params.gate_chi2:
            return k, d2, (f"outlier: Mahalanobis^2 {d2:.1f} > gate {self.params.gate_chi2:g} "
                           f"(innovation {math.hypot(y[0], y[1]):.3f} m, {math.degrees(abs(y[2])):.1f} deg)")
        return k, d2, ""

    def update(self, fix: PoseFix) -> str:
        """Fuse `fix` at its stamp (re-applying the increments after it); returns "" when accepted,
        else why it was rejected (the state is then unchanged)."""
        k, _, reason = self.gate(fix)
        if reason:
            return reason
        h = self._history
        s = h[k]
        R = fix.covariance
        y = fix.xyt - s.mean
        y[2] = wrap(y[2])
        K = s.cov @ np.linalg.inv(s.cov + R)
        I_K = np.eye(3) - K
        mean = s.mean + K @ y
        mean[2] = wrap(mean[2])
        cov = I_K @ s.cov @ I_K.T + K @ R @ K.T  # Joseph form: stays symmetric positive definite
        h[k] = _State(s.stamp_s, s.delta, mean, 0.5 * (cov + cov.T), s.extra)
        for i in range(k + 1, len(h)):
            h[i] = self._propagate(h[i - 1], h[i].stamp_s, h[i].delta, h[i].extra)
        self.driven_since_fix_m = sum(math.hypot(h[i].delta[0], h[i].delta[1]) for i in range(k + 1, len(h)))
        self.last_fix_s = fix.stamp_s
        self.fixes += 1
        return ""


def correct_trajectory(poses: np.ndarray, fix_index: int, fix: PoseFix, *,
                       params: FusionParams = FusionParams()) -> np.ndarray:
    """Keyframe poses (N, 3) (x, y, yaw) in `map` bent onto `fix` at keyframe `fix_index`.

    Node 0 is the previous anchor, held fixed; each consecutive pair is tied by its odometry
    increment with the motion noise of `params`; the fix is a prior on its node with its own
    covariance. Returns the corrected (N, 3) poses (node 0 unchanged). Nodes after the fix follow
    it by their odometry. Past `params.graph_nodes_max` nodes the graph holds that many, spread
    along the path (the anchor, the fix and the last among them), and the others take the
    correction of their neighbours interpolated by the distance driven.
    """
    poses = np.asarray(poses, float)
    n = len(poses)
    if poses.ndim != 2 or poses.shape[1] != 3 or n < 2:
        raise ValueError(f"poses must be (N >= 2, 3) (x, y, yaw), got {poses.shape}")
    if not 0 < fix_index < n:
        raise ValueError(f"fix_index {fix_index} must name a node after the anchor, in [1, {n - 1}]")
    if n <= params.graph_nodes_max:
        return _solve_graph(poses, fix_index, fix, [_chain_covariance(poses[i:i + 2], params) for i in range(n - 1)])
    keep = np.unique(np.concatenate([np.rint(np.linspace(0, n - 1, params.graph_nodes_max - 1)).astype(int),
                                     [fix_index]]))
    covs = [_chain_covariance(poses[i0:i1 + 1], params) for i0, i1 in zip(keep[:-1], keep[1:])]
    solved = _solve_graph(poses[keep], int(np.searchsorted(keep, fix_index)), fix, covs)
    # a node between two kept ones follows each by its odometry; the two guesses are blended by
    # the share of the distance driven between them
    path = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poses[:, :2], axis=0).T))])
    out = poses.copy()
    for j in range(len(keep) - 1):
        i0, i1 = keep[j], keep[j + 1]
        span = max(path[i1] - path[i0], 1e-12)
        for i in range(i0 + 1, i1):
            w = (path[i] - path[i0]) / span if path[i1] > path[i0] else (i - i0) / (i1 - i0)
            g0 = compose(solved[j], between(poses[i0], poses[i]))
            g1 = compose(solved[j + 1], between(poses[i1], poses[i]))
            out[i] = [(1 - w) * g0[0] + w * g1[0], (1 - w) * g0[1] + w * g1[1], wrap(g0[2] + w * wrap(g1[2] - g0[2]))]
    out[keep] = solved
    return out


def _chain_covariance(poses: np.ndarray, params: FusionParams) -> np.ndarray:
    """(3, 3) covariance of the increment from the first of `poses` (M, 3) to the last, compounded
    over the steps between (the EKF's propagation in the first pose's frame)."""
    rel, cov = np.zeros(3), np.zeros((3, 3))
    for a, b in zip(poses[:-1], poses[1:]):
        rel, cov = moved(rel, cov, between(a, b), params)
    return cov


def _solve_graph(poses: np.ndarray, fix_index: int, fix: PoseFix, edge_covs: list[np.ndarray]) -> np.ndarray:
    n = len(poses)
    z = np.array([between(poses[i], poses[i + 1]) for i in range(n - 1)])
    # whitening: residual e scaled by W with W^T W = information, so |W e|^2 is the Mahalanobis distance
    floor = np.diag([1e-8, 1e-8, 1e-10])  # a standing robot's increment still has a finite information
    W = np.array([np.linalg.cholesky(np.linalg.inv(c + floor)).T for c in edge_covs])
    Wf = np.linalg.cholesky(np.linalg.inv(fix.covariance)).T
    anchor = poses[0]
    # the Jacobian's entries: edge i's three rows touch nodes i and i + 1, the prior's its node
    # (node j's variables at columns 3 (j - 1); the anchor has none)
    e_rows = np.repeat(np.arange(3 * (n - 1)).reshape(-1, 3, 1), 3, axis=2)  # (n-1, 3, 3)
    node_cols = 3 * np.arange(-1, n - 1)[:, None, None] + np.arange(3)[None, None, :]  # node j -> cols, (n, 1, 3)
    rows = np.concatenate([e_rows[1:].ravel(), e_rows.ravel(),
                           3 * (n - 1) + np.repeat(np.arange(3), 3)])
    cols = np.concatenate([np.broadcast_to(node_cols[1:-1], (n - 2, 3, 3)).ravel(),
                           np.broadcast_to(node_cols[1:], (n - 1, 3, 3)).ravel(),
                           np.tile(node_cols[fix_index, 0], 3)])
    shape = (3 * n, 3 * (n - 1))

    def nodes(v: np.ndarray) -> np.ndarray:
        return np.vstack([anchor, v.reshape(-1, 3)])

    def residuals(v: np.ndarray) -> np.ndarray:
        p = nodes(v)
        a, b = p[:-1], p[1:]
        c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
        dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
        e = np.column_stack([c * dx + s * dy, -s * dx + c * dy, b[:, 2] - a[:, 2]]) - z
        e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
        f = p[fix_index] - fix.xyt
        f[2] = wrap(f[2])
        return np.concatenate([np.einsum("nij,nj->ni", W, e).ravel(), Wf @ f])

    def jacobian(v: np.ndarray) -> np.ndarray:
        p = nodes(v)
        a, b = p[:-1], p[1:]
        c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
        dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
        zero, one = np.zeros(n - 1), np.ones(n - 1)
        Ja = np.stack([np.column_stack([-c, -s, -s * dx + c * dy]),
                       np.column_stack([s, -c, -c * dx - s * dy]),
                       np.column_stack([zero, zero, -one])], axis=1)
        Jb = np.stack([np.column_stack([c, s, zero]), np.column_stack([-s, c, zero]),
                       np.column_stack([zero, zero, one])], axis=1)
        Ja, Jb = W @ Ja, W @ Jb
        J = np.zeros(shape)
        J[rows, cols] = np.concatenate([Ja[1:].ravel(), Jb.ravel(), Wf.ravel()])
        return J

    # Levenberg-Marquardt on the dense Jacobian (graph_nodes_max bounds it): a chain is badly
    # conditioned for the iterative trust-region solvers, which crawl (hundreds of evaluations)
    sol = least_squares(residuals, poses[1:].ravel(), jac=jacobian, method="lm", x_scale="jac")

    out = np.vstack([anchor, sol.x.reshape(-1, 3)])
    out[:, 2] = (out[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return out
