"""The global obstacle store in `map`, and the live segmenter.

Two stores behind one interface (`integrate`, `cloud`, `clusters`, `clear`, `len`):

- `PointAccumulator` (thesis): every frame's obstacle points appended without bound; each
  frame, every stored point within `thesis_erase_radius_m` (0.4 m) of a UGV is erased.
- `EvidenceGrid` (default): a hash of `voxel_m` map columns with log-odds evidence, like an
  OctoMap column: a hit where a frame's obstacle column fell (+`fusion_hit`), a miss where a
  later frame saw floor in that column (-`fusion_miss`), clamped to +-`fusion_max`, so noise
  that does not repeat never reaches `fusion_threshold` and a removed obstacle is cleared by
  the next few views of the floor. Columns with no evidence left are dropped and the store
  holds at most `fusion_max_voxels` columns (the weakest, then the oldest, are evicted).

`ObstacleMapper` runs `pipeline.obstacles.segment` and the store with one set of live
parameters. Its clusters are scored against ground truth by pipeline/evaluation.py.
"""

from __future__ import annotations

import logging
from typing import Callable, Protocol, Sequence

import numpy as np
from scipy.spatial import cKDTree

from pipeline.frames import PoseBuffer
from pipeline.obstacles import (DepthFrame, ObstacleCluster, ObstacleParams, ObstacleResult, Timer, UgvFootprint,
                                _cloud, _radius, cluster_summaries, segment)
from pipeline.params import updated

log = logging.getLogger(__name__)

_OFFSET = np.int64(1 << 30)  # column indices within +-2^30 cells (+-10^4 km at 1 cm)


class ObstacleStore(Protocol):
    def integrate(self, result: ObstacleResult, ugvs: Sequence[UgvFootprint], params: ObstacleParams) -> None: ...
    def cloud(self, params: ObstacleParams) -> np.ndarray: ...
    def clusters(self, params: ObstacleParams) -> tuple[ObstacleCluster, ...]: ...
    def clear(self) -> None: ...
    def seed(self, points: np.ndarray, heights: np.ndarray, params: ObstacleParams) -> None: ...
    def moved(self, move: Callable[[np.ndarray], np.ndarray]) -> None: ...
    def __len__(self) -> int: ...


class PointAccumulator:
    """The thesis store: all obstacle points ever seen, minus those within 0.4 m of a UGV."""

    def __init__(self) -> None:
        self._points = np.zeros((0, 3))

    def __len__(self) -> int:
        return len(self._points)

    def clear(self) -> None:
        self._points = np.zeros((0, 3))

    def seed(self, points: np.ndarray, heights: np.ndarray, params: ObstacleParams) -> None:
        """Start from obstacle points (N, 3) [m] in map that another store fused (heights unused)."""
        self._points = np.array(points, dtype=float).reshape(-1, 3)

    def moved(self, move: Callable[[np.ndarray], np.ndarray]) -> None:
        self._points = np.asarray(move(self._points), dtype=float).reshape(-1, 3)

    def integrate(self, result: ObstacleResult, ugvs: Sequence[UgvFootprint], params: ObstacleParams) -> None:
        pts = np.concatenate([self._points, result.points]) if len(result.points) else self._points
        for u in ugvs:
            pts = pts[np.hypot(pts[:, 0] - u.x, pts[:, 1] - u.y) > params.thesis_erase_radius_m]
        self._points = pts

    def cloud(self, params: ObstacleParams | None = None) -> np.ndarray:
        """(N, 3) [m] in map."""
        return self._points

    def clusters(self, params: ObstacleParams) -> tuple[ObstacleCluster, ...]:
        """DBSCAN of the stored cloud (after a `voxel_m` grid, so that its size stays tractable)."""
        if len(self._points) == 0:
            return ()
        pcd = _cloud(self._points).voxel_down_sample(params.voxel_m)
        pts = np.asarray(pcd.points)
        labels = np.asarray(pcd.cluster_dbscan(eps=params.dbscan_eps_m, min_points=params.dbscan_min_points))
        return cluster_summaries(pts, labels, pts[:, 2])


class EvidenceGrid:
    """The default store: log-odds per `voxel_m` map column (see the module docstring).

    Per column: log-odds, hits, the pixel-weighted mean height above the ground [m] (negative
    in holes) and mean z in map [m], the frame index of its last hit.
    """

    def __init__(self, resolution_m: float = 0.01) -> None:
        self.resolution_m = resolution_m
        self.frames = 0
        self.clear()

    def __len__(self) -> int:
        return len(self._keys)

    def clear(self) -> None:
        self._keys: np.ndarray = np.zeros(0, dtype=np.int64)
        self._lo: np.ndarray = np.zeros(0)
        self._hits: np.ndarray = np.zeros(0)
        self._w: np.ndarray = np.zeros(0)  # depth pixels behind all hits
        self._hw: np.ndarray = np.zeros(0)  # sum of weight * height
        self._zw: np.ndarray = np.zeros(0)  # sum of weight * z
        self._last: np.ndarray = np.zeros(0, dtype=np.int64)

    # keys: column (i, j) = floor(xy / resolution), packed in one int64
    def _key(self, xy: np.ndarray) -> np.ndarray:
        ij = np.floor(np.asarray(xy, dtype=float) / self.resolution_m).astype(np.int64) + _OFFSET
        return (ij[:, 0] << 32) | ij[:, 1]

    def _centres(self, keys: np.ndarray) -> np.ndarray:
        i = (keys >> 32) - _OFFSET
        j = (keys & np.int64(0xFFFFFFFF)) - _OFFSET
        return (np.stack([i, j], axis=1) + 0.5) * self.resolution_m

    def _fields(self) -> tuple[str, ...]:
        return ("_keys", "_lo", "_hits", "_w", "_hw", "_zw", "_last")

    def _select(self, mask: np.ndarray) -> None:
        for f in self._fields():
            setattr(self, f, getattr(self, f)[mask])

    def _rekey(self, resolution_m: float) -> None:
        """A live change of voxel_m: re-bin the stored columns (strongest evidence wins)."""
        xy = self._centres(self._keys)
        self.resolution_m = resolution_m
        self._rebin(self._key(xy))

    def moved(self, move: Callable[[np.ndarray], np.ndarray]) -> None:
        """Each column moved with `move` of its centre at its mean z, and re-binned as in `_rekey`."""
        if not len(self._keys):
            return
        z = np.divide(self._zw, self._w, out=np.zeros(len(self._w)), where=self._w > 0)  # misses only: no z
        P = np.concatenate([self._centres(self._keys), z[:, None]], axis=1)
        Q = np.asarray(move(P), dtype=float)
        self._zw = self._zw + (Q[:, 2] - P[:, 2]) * self._w
        self._rebin(self._key(Q[:, :2]))

    def _rebin(self, keys: np.ndarray) -> None:
        """The columns under new `keys` (one per column), merged where they meet."""
        uk, inv = np.unique(keys, return_inverse=True)
        lo = np.full(len(uk), -np.inf)
        np.maximum.at(lo, inv, self._lo)
        last = np.zeros(len(uk), dtype=np.int64)
        np.maximum.at(last, inv, self._last)
        sums = [np.bincount(inv, weights=a, minlength=len(uk)) for a in (self._hits, self._w, self._hw, self._zw)]
        self._keys, self._lo, self._last = uk, lo, last
        self._hits, self._w, self._hw, self._zw = sums

    def seed(self, points: np.ndarray, heights: np.ndarray, params: ObstacleParams) -> None:
        """Start from obstacle points (N, 3) [m] in map with their heights (N,) [m] that another
        store kept: each point counts as one depth pixel of one view, each column starts exactly
        at the obstacle threshold (later views confirm it or clear it)."""
        self.clear()
        self.resolution_m = params.voxel_m
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        if not len(points):
            return
        self._keys, inv = np.unique(self._key(points[:, :2]), return_inverse=True)
        n = len(self._keys)
        self._w = np.bincount(inv, minlength=n).astype(float)
        self._hw = np.bincount(inv, weights=np.asarray(heights, dtype=float), minlength=n)
        self._zw = np.bincount(inv, weights=points[:, 2], minlength=n)
        self._hits = np.ones(n)
        self._lo = np.full(n, params.fusion_threshold)
        self._last = np.full(n, self.frames, dtype=np.int64)

    def integrate(self, result: ObstacleResult, ugvs: Sequence[UgvFootprint], params: ObstacleParams) -> None:
        """Fuse one frame: hits from its obstacle points, misses from its free floor cells."""
        if params.voxel_m != self.resolution_m:
            self._rekey(params.voxel_m)
        self.frames += 1
        hit_keys = np.zeros(0, dtype=np.int64)
        if len(result.points):
            keys = self._key(result.points[:, :2])
            hit_keys, inv = np.unique(keys, return_inverse=True)
            w = result.weights
            hw = np.bincount(inv, weights=w)
            hh = np.bincount(inv, weights=w * result.heights)
            hz = np.bincount(inv, weights=w * result.points[:, 2])
        # the stored columns hit (both key arrays are sorted and unique)
        pos = np.searchsorted(self._keys, hit_keys)
        old = pos < len(self._keys)
        old[old] = self._keys[pos[old]] == hit_keys[old]
        j = pos[old]
        # misses: stored columns this frame saw as floor (and did not hit)
        if result.floor is not None and len(self._keys):
            grid = result.floor.grid
            rc = grid.world_to_cell(self._centres(self._keys))
            inside = grid.contains(rc)
            free = np.zeros(len(self._keys), dtype=bool)
            free[inside] = result.floor.free[rc[inside, 0], rc[inside, 1]]
            free[j] = False
            self._lo[free] -= params.fusion_miss
        if len(hit_keys):
            self._lo[j] += params.fusion_hit
            self._hits[j] += 1
            self._w[j] += hw[old]
            self._hw[j] += hh[old]
            self._zw[j] += hz[old]
            self._last[j] = self.frames
            new = ~old
            n_new = int(new.sum())
            if n_new:
                self._keys = np.concatenate([self._keys, hit_keys[new]])
                self._lo = np.concatenate([self._lo, np.full(n_new, params.fusion_hit)])
                self._hits = np.concatenate([self._hits, np.ones(n_new)])
                self._w = np.concatenate([self._w, hw[new]])
                self._hw = np.concatenate([self._hw, hh[new]])
                self._zw = np.concatenate([self._zw, hz[new]])
                self._last = np.concatenate([self._last, np.full(n_new, self.frames)])
                self._select(np.argsort(self._keys, kind="stable"))
        np.clip(self._lo, -params.fusion_max, params.fusion_max, out=self._lo)
        keep = self._lo > 0  # no evidence left: forget the column
        if ugvs and len(self._keys):  # a UGV stands there: whatever was seen is the UGV
            # keys sort by column x index first: only the columns within reach, and one of slack
            x = ((self._keys >> 32) - _OFFSET + 0.5) * self.resolution_m
            for u in ugvs:
                grown = _radius(u, params) + params.ugv_margin_m
                lo, hi = np.searchsorted(x, (u.x - grown - self.resolution_m, u.x + grown + self.resolution_m))
                xy = self._centres(self._keys[lo:hi])
                keep[lo:hi] &= np.hypot(xy[:, 0] - u.x, xy[:, 1] - u.y) > grown
        self._select(keep)
        excess = len(self._keys) - params.fusion_max_voxels
        if excess > 0:
            order = np.lexsort((self._last, self._lo))  # weakest first, then oldest
            mask = np.ones(len(self._keys), dtype=bool)
            mask[order[:excess]] = False
            self._select(mask)
            log.debug("obstacle store full: %d weakest columns evicted", excess)

    def _occupied(self, params: ObstacleParams) -> np.ndarray:
        return self._lo >= params.fusion_threshold

    def cloud(self, params: ObstacleParams | None = None) -> np.ndarray:
        """(N, 3) [m] in map: the occupied columns' centres at their mean z."""
        params = params or ObstacleParams()
        m = self._occupied(params)
        xy = self._centres(self._keys[m])
        return np.concatenate([xy, (self._zw[m] / self._w[m])[:, None]], axis=1)

    def heights(self, params: ObstacleParams | None = None) -> np.ndarray:
        """(N,) mean height above the ground [m] of the columns `cloud` returns."""
        m = self._occupied(params or ObstacleParams())
        return self._hw[m] / self._w[m]

    def clusters(self, params: ObstacleParams) -> tuple[ObstacleCluster, ...]:
        """Occupied columns grouped by DBSCAN in the plane (eps `dbscan_eps_m`), obstacles and holes apart;
        a cluster whose columns are backed by fewer than `min_cluster_points` depth pixels per
        view is dropped. n_points counts columns."""
        pts, h = self.cloud(params), self.heights(params)
        if len(pts) == 0:
            return ()
        m = self._occupied(params)
        per_view = self._w[m] / self._hits[m]
        labels = np.full(len(pts), -1, dtype=np.int64)
        nxt = 0
        for sign in (1.0, -1.0):
            idx = np.flatnonzero(np.sign(h) == sign)
            if len(idx) == 0:
                continue
            P = np.concatenate([pts[idx, :2], np.zeros((len(idx), 1))], axis=1)
            lab = np.asarray(_cloud(P).cluster_dbscan(eps=params.dbscan_eps_m, min_points=1))
            size = np.bincount(lab, weights=per_view[idx])
            ok = size[lab] >= params.min_cluster_points
            labels[idx[ok]] = lab[ok] + nxt
            nxt += int(lab.max()) + 1
        return cluster_summaries(pts, labels, h)


class TallStructures:
    """Map columns where the UAV saw points above the height cap (the frames' `above_cap` layer):
    walls and whatever else stands taller than `max_height_m`, which the UGVs' 2D LiDARs see
    themselves. A kept cluster standing under them is a wall's base, not an obstacle of its own
    (the arena's inner walls as much as its boundary).

    A column counts once `min_points` points at least `margin_m` above the cap fell in it: a
    stray pixel marks nothing, nor does the noisy top of an obstacle as tall as the cap (a 0.2 m
    box under the 0.2 m cap of twenty_boxes is an obstacle). Bounded by the surveyed area: one
    int64 key and one count per `resolution_m` column.
    """

    def __init__(self, resolution_m: float = 0.05, min_points: int = 3, margin_m: float = 0.05) -> None:
        self.resolution_m, self.min_points, self.margin_m = resolution_m, min_points, margin_m
        self._keys = np.zeros(0, dtype=np.int64)
        self._counts = np.zeros(0, dtype=np.int64)
        self._tree: cKDTree | None = None  # scipy cKDTree of the counted columns' centres, built when asked

    def add(self, points: np.ndarray, cap_m: float) -> None:
        """Fold in one frame's above-cap points, (N, 3) in `map` [m], under the height cap `cap_m`."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        points = points[points[:, 2] > cap_m + self.margin_m]
        if not len(points):
            return
        ij = np.floor(points[:, :2] / self.resolution_m).astype(np.int64) + _OFFSET
        keys, counts = np.unique(np.concatenate([self._keys, (ij[:, 0] << 32) | ij[:, 1]]), return_counts=True)
        # the stored counts, plus one per new point (np.unique counted each stored key once)
        old = np.isin(keys, self._keys, assume_unique=True)
        counts[old] += self._counts - 1
        self._keys, self._counts, self._tree = keys, counts, None

    def columns(self) -> np.ndarray:
        """(M, 2) [m] centres of the columns that count."""
        keys = self._keys[self._counts >= self.min_points]
        i, j = (keys >> 32) - _OFFSET, (keys & np.int64(0xFFFFFFFF)) - _OFFSET
        return (np.stack([i, j], axis=1) + 0.5) * self.resolution_m

    def under(self, xy: np.ndarray, radius_m: float) -> np.ndarray:
        """(N,) bool: planar points within `radius_m` of a counted column (half a column's
        diagonal added: a column is known only to its resolution)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        if self._tree is None:
            self._tree = cKDTree(self.columns())
        if not len(xy) or not self._tree.n:
            return np.zeros(len(xy), dtype=bool)
        d, _ = self._tree.query(xy, distance_upper_bound=radius_m + self.resolution_m * 0.7072)
        return np.isfinite(d)


def make_store(params: ObstacleParams) -> ObstacleStore:
    """The store the mode uses: PointAccumulator (thesis) or EvidenceGrid (default)."""
    return PointAccumulator() if params.mode == "thesis" else EvidenceGrid(params.voxel_m)


def migrate(store: ObstacleStore, old: ObstacleParams, new: ObstacleParams) -> ObstacleStore:
    """A store of `new.mode` seeded with the obstacles `store` (of `old.mode`) holds: a live mode
    change keeps the fused map. Heights: the evidence grid's own, else z in map (flat floor)."""
    points = store.cloud(old)
    heights = store.heights(old) if isinstance(store, EvidenceGrid) else points[:, 2]
    target = make_store(new)
    target.seed(points, heights, new)
    return target


class ObstacleMapper:
    """Segmentation and the obstacle store with one set of live parameters.

    `set_params` checks a change with `pipeline.params.updated` (a rejected change raises
    ParamError and changes nothing); the next `process` uses the new values. Changing `mode`
    moves the fused obstacles into a store of that mode's kind (`migrate`): nothing is lost.
    """

    def __init__(self, params: ObstacleParams = ObstacleParams()) -> None:
        self._params = params
        self.store: ObstacleStore = make_store(params)
        self._clusters: tuple[ObstacleCluster, ...] | None = None  # until the store changes

    @property
    def params(self) -> ObstacleParams:
        return self._params

    def set_params(self, changes: dict) -> ObstacleParams:
        new = updated(self._params, changes, prefix="obstacles.")
        if new.mode != self._params.mode:
            self.store = migrate(self.store, self._params, new)
            log.info("obstacle mode %s -> %s: %d obstacle points carried over", self._params.mode, new.mode,
                     len(self.store.cloud(new)))
        self._params = new
        self._clusters = None
        return new

    def process(self, frame: DepthFrame, poses: PoseBuffer, *, now_s: float,
                ugvs: Sequence[UgvFootprint] = (), timer: Timer | None = None, seed: int | None = None) -> ObstacleResult:
        """Segment one frame (raises obstacles.NoPose if it cannot be placed; `seed` as in
        obstacles.segment) and fuse it."""
        result = segment(frame, poses, now_s=now_s, ugvs=tuple(ugvs), params=self._params, timer=timer, seed=seed)
        self.store.integrate(result, tuple(ugvs), self._params)
        self._clusters = None
        return result

    def cloud(self) -> np.ndarray:
        """(N, 3) [m] obstacle points in map (green in the console)."""
        return self.store.cloud(self._params)

    def clusters(self) -> tuple[ObstacleCluster, ...]:
        """Per-obstacle clusters of the store (computed once per store change)."""
        if self._clusters is None:
            self._clusters = self.store.clusters(self._params)
        return self._clusters

    def moved(self, move: Callable[[np.ndarray], np.ndarray]) -> None:
        """The fused obstacles placed again (e.g. through a calibrated camera mount): `move` maps
        (N, 3) map points to where they belong; the evidence moves with them."""
        self.store.moved(move)
        self._clusters = None

    def reset(self) -> None:
        self.store.clear()
        self._clusters = None
