"""Camera frames rendered in worker processes, between their capture and their delivery.

A frame is rendered from what holds at its capture (the true UAV pose, the UGVs' poses, the
frame's own random stream once its latency is drawn) and reaches the ground station only at
`delivered_s`, its latency later on the simulation clock (0.25 to 0.4 s: 25 to 40 ticks). So the
simulation schedules the delivery at capture, hands the render to a worker process and steps on
(the simulated PX4, the UGVs, the mission processing earlier frames); at the delivery tick it takes
the pixels out of shared memory. That is the whole pipeline: nothing about a frame depends on
when or where it renders (the world is static but for the UGV poses the job carries, the noise
banks are seeded), so a frame from a worker is bit for bit the frame rendered in process, and the
lockstep order of simulated time is today's. Only the hand-over waits, on wall time, when a
worker is behind.

Measured (issue 23): the cameras were about half of a headless mission's wall time (cProfile of
full_two_ugvs: 7.0 s of Mission.step's 13.5 s). Open3D's own multithreaded `cast_rays` helps
little there: on 2 cores it casts a whole 848x480 image 1.9x faster than on one thread, but the
tiled casts of app/sim/camera.py leave ray casting a small share of a frame (most is numpy and
cv2), so a frame renders only about 10 % faster (bench/sim.py, `*_1thread_hz`); the frames go to
other processes instead, each rendering on one thread.

Measured again (issue 23, helper s32-perf): the in-process baseline is one busy thread (the
mission's other threads, OpenBLAS's, cv2's, Open3D's, took under 1.5 of a twenty_boxes mission's
22 CPU s: nothing spins), and most of a frame's cost was the kernel faulting in fresh pages for
its temporaries, which `keep_image_memory` removes in the owner and in every worker alike.

While the cameras idle (no survey: nothing processes their frames, the preflight sees them
arrive), a frame of an unchanged scene is not rendered: the last one of its kind is delivered again
(`FramePipeline.reuse_unchanged`). Measured (issue 23): the idle frames were about 30 % of an idle
console's Python time, the noise model of each frame (the ray cast was already kept per pose and
world revision, app/sim/camera.py); at rest now none renders.

Workers start at the first frame after a camera is enabled and end when every camera is off
(an idle console renders nothing), when their owner closes or is collected, or with their owner's
process: a worker reads its jobs from a socket and exits when that socket closes. Until a worker
reports ready (its imports and its copy of the world take about a second), and whenever every
worker is busy, frames render in process. Shared memory holds a fixed number of image slots per camera; a frame whose slot is
needed again before its delivery is copied out to the owner's memory first, so nothing grows
with the frame rate.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import socket
import subprocess
import sys
import traceback
import weakref
from dataclasses import dataclass, replace
from multiprocessing import resource_tracker
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from pathlib import Path

import cv2
import numpy as np

from app.config import Config
from app.sim.camera import ColorCamera, ColorFrame, DepthCamera, DepthFrame
from app.sim.realism import CameraErrors, sequence
from app.sim.scenario import Scenario
from app.sim.world import World

KINDS = ("color", "depth")
PIXELS = {"color": "image", "depth": "depth"}  # the frame field holding the image
SLOTS = 6  # image slots per camera in shared memory: frames in flight at 5 Hz with 0.4 s latency, and margin
JOIN_S = 2.0  # a closing worker's time to exit before it is terminated
# Jobs a worker holds before the owner renders the next frame itself. A frame is due 25 to 40
# ticks after its capture, so a worker can hold several and still deliver on time; with one job
# (as first built) the owner rendered every frame that fell due while its worker was busy, which
# is most of them when colour and depth fall due together: a twenty_boxes mission rendered 283
# of its 905 frames in process and kept 18 CPU s of 26 (13.7 with 3 jobs, 65 frames in process,
# the ones before the worker is up). The frames are most of the work but not all (the mission,
# the simulated PX4 and the link stay with the owner: about 12 of twenty_boxes' 21 CPU s), so
# the owner still takes a frame when every worker is this far behind.
QUEUE = 3
# A worker is a fresh interpreter that imports this module alone: multiprocessing's spawn would
# import the owner's __main__ again (the whole console for `python -m app`, or a script without
# a main guard); `fork` would copy the owner's threads' locks (Open3D's pool, the console's).
_BOOT = "import sys; sys.path.insert(0, sys.argv[1]); from app.sim.render import serve; serve(int(sys.argv[2]))"
_ROOT = str(Path(__file__).resolve().parents[2])  # where `app` is imported from
# one thread per worker, set before numpy loads: OpenBLAS's and OpenMP's idle threads spin and
# would take the core the owner steps on
_WORKER_THREADS = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
_NO_PIXELS = np.zeros(0, np.uint8)  # what a frame carries through the pipe instead of its pixels
# glibc's mallopt parameters, and what they are set to for rendering (`keep_image_memory`)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD_B = 32 << 20  # glibc's largest: every image and noise bank from the heap
_TRIM_THRESHOLD_B = 256 << 20  # free memory the heap keeps rather than hand back


def keep_image_memory() -> bool:
    """Let the process reuse the memory of freed images instead of faulting fresh pages in.

    A frame allocates dozens of image-sized temporaries (numpy and cv2, 0.4 to 15 MB each).
    glibc maps each one fresh from the kernel and unmaps it when freed, so every frame pays
    page faults for its temporaries again: measured (issue 23), 12.8 of a colour frame's 15 ms
    went to cv2 calls writing into fresh pages (2.4 ms with the pages reused), a depth frame
    27.8 -> 17.6 ms, and a whole twenty_boxes mission spent 5 to 6 s of its 25 s CPU in the
    kernel (1.1 s after). With the thresholds raised, freed blocks stay in the heap and the
    next frame's temporaries reuse them; the heap keeps what a frame needs (tens of MB), no more.
    The arithmetic is the same, so are the frames. Process-wide; a no-op but on glibc.
    """
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):  # not glibc (musl, macOS)
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_B)) and bool(mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_B))


@dataclass
class CameraRig:
    """The world and the two cameras as one seed builds them: in the simulation and, identical,
    in every render worker."""

    errors: CameraErrors
    world: World
    color: ColorCamera
    depth: DepthCamera

    @classmethod
    def build(cls, config: Config, scenario: Scenario, seed: int) -> "CameraRig":
        cam = config.sim.camera
        # the run's calibration errors (sim.world.realism): the world's truth, never handed out
        errors = CameraErrors.drawn(cam, seed, [u.name for u in scenario.ugvs])
        world = World(scenario, marker_size_m=errors.marker_size_m)
        color = ColorCamera(world, config.camera, cam, dictionary=config.localization.dictionary,
                            noise_seed=seed_int(seed, "color/noise"), errors=errors)
        depth = DepthCamera(world, config.camera, cam, noise_seed=seed_int(seed, "depth/noise"), errors=errors)
        return cls(errors, world, color, depth)

    def camera(self, kind: str) -> ColorCamera | DepthCamera:
        return self.color if kind == "color" else self.depth

    def expose(self, job: "RenderJob") -> ColorFrame | DepthFrame:
        """Render `job` in this rig's world, its UGVs placed where they were at the capture."""
        for name, pose in job.ugv_poses.items():
            self.world.set_ugv_pose(name, *pose)
        return self.camera(job.kind).expose(job.stamp_s, job.T_map_uav, job.rng, index=job.index,
                                            delivered_s=job.delivered_s)


def seed_int(seed: int, name: str) -> int:
    """One integer seed of the named stream under the run's seed."""
    return int(sequence(seed, name).generate_state(1)[0])


@dataclass
class RenderJob:
    """Everything a frame depends on, fixed at its capture."""

    kind: str  # "color" | "depth"
    index: int  # the camera's frame counter
    stamp_s: float  # capture time [s]
    T_map_uav: np.ndarray  # (4, 4) true UAV pose at capture
    ugv_poses: dict[str, tuple[float, float, float]]  # true UGV poses at capture (x, y, yaw)
    rng: np.random.Generator  # the frame's stream after its latency draw
    delivered_s: float  # when it reaches the ground station [s]


class Pending:
    """A frame on its way to the ground station: rendered (`frame`), or in a worker."""

    def __init__(self, job: RenderJob, frame: ColorFrame | DepthFrame | None = None):
        self.job = job
        self.delivered_s = job.delivered_s
        self.frame = frame
        self.worker = -1
        self.slot = -1
        self.scene: tuple | None = None  # what it shows, when it may be delivered again (FramePipeline.reuse_unchanged)


class FramePipeline:
    """Renders the frames the simulation captures: in process (`workers = 0`) or in worker
    processes (`sim.camera.render_workers`); `submit` at capture, `take` at delivery."""

    def __init__(self, config: Config, scenario: Scenario, seed: int, rig: CameraRig, *, workers: int):
        keep_image_memory()
        self._args = (config, scenario, seed)
        self._rig = rig  # the simulation's own: renders in process, and while workers start
        self._n_workers = workers
        cam = config.camera
        color_shape = (cam.color_height, cam.color_width) + ((3,) if config.sim.camera.color_bgr else ())
        self._shapes = {"color": (color_shape, np.dtype(np.uint8)),
                        "depth": ((cam.depth_height, cam.depth_width), np.dtype(np.float32))}
        self._pool: _Pool | None = None
        self._end_pool: weakref.finalize | None = None
        self.rendered = {"in_process": 0, "in_workers": 0, "reused": 0}  # frames, for benches and tests
        self._reuse = False
        self._last: dict[str, tuple[tuple, ColorFrame | DepthFrame]] = {}  # kind -> (scene, private copy)

    def reuse_unchanged(self, on: bool) -> None:
        """While on (the cameras idle: nothing processes their frames, the preflight only sees
        them arrive), a frame whose scene (the UAV's pose, the UGVs' poses) is that of the last
        one of its kind rendered while on is not rendered: that frame is delivered again, its
        pixels and noise as they were, under the new capture's stamp, index and delivery. An
        idle console at rest then renders nothing; a robot or the UAV that moves is rendered
        anew. Off (a survey, a watch's look): every frame is rendered, as before."""
        self._reuse = bool(on)
        if not on:
            self._last.clear()

    def submit(self, job: RenderJob) -> Pending:
        """Start rendering a frame captured now; `take` it at its delivery."""
        scene = None
        if self._reuse:
            # everything the pixels depend on but the frame's noise (RenderJob: the world is
            # static but for the UGVs, the noise banks are seeded); by value: a landed UAV's pose
            # has its zeros signed as the attitude settles
            scene = (tuple(job.T_map_uav.ravel().tolist()), tuple(sorted(job.ugv_poses.items())))
            last = self._last.get(job.kind)
            if last is not None and last[0] == scene:
                self.rendered["reused"] += 1
                return Pending(job, _again(last[1], job))
        pool = self._started()
        if pool is not None and (pending := pool.submit(job)) is not None:
            self.rendered["in_workers"] += 1
        else:
            self.rendered["in_process"] += 1
            pending = Pending(job, self._rig.expose(job))
        pending.scene = scene
        return pending

    def ready(self) -> bool:
        """Whether a worker takes the next frame (starts the workers if none runs)."""
        pool = self._started()
        return pool is not None and pool.ready()

    def _started(self) -> "_Pool | None":
        if self._n_workers and self._pool is None:
            self._pool = _Pool(self._n_workers, self._args, self._shapes)
            # the workers end with this object even if it is never closed (a test, an error)
            self._end_pool = weakref.finalize(self, self._pool.close)
        return self._pool

    def take(self, pending: Pending) -> ColorFrame | DepthFrame:
        """The finished frame (waits for its worker if it is not done yet)."""
        if pending.frame is None:
            assert self._pool is not None
            self._pool.settle(pending)
        assert pending.frame is not None
        if pending.scene is not None and self._reuse:
            # a copy of its own: the frame handed out may be kept or written to by its consumer
            self._last[pending.job.kind] = (pending.scene, _again(pending.frame, pending.job))
        return pending.frame

    def idle(self) -> None:
        """No camera streams: end the workers until the next frame; the frames in flight are
        copied out first, to be delivered on time all the same."""
        if self._pool is not None:
            self._pool.settle_all()
        self._end()

    def close(self) -> None:
        """End the workers for good (frames in flight are dropped; later ones render in process)."""
        self._n_workers = 0
        self._end()

    def _end(self) -> None:
        if self._end_pool is not None:
            self._end_pool()  # closes the pool and lets go of it
            self._pool = self._end_pool = None


def _again(frame: ColorFrame | DepthFrame, job: RenderJob) -> ColorFrame | DepthFrame:
    """`frame`'s pixels, copied, as the frame `job` captures (its stamp, index and delivery)."""
    pixels = PIXELS[job.kind]
    return replace(frame, stamp_s=job.stamp_s, index=job.index, delivered_s=job.delivered_s, K=frame.K.copy(),
                   T_uav_camera=frame.T_uav_camera.copy(), truth_T_map_uav=np.array(job.T_map_uav, float),
                   **{pixels: getattr(frame, pixels).copy()})


class _Pool:
    """Worker processes, their pipes and the shared image slots."""

    def __init__(self, n: int, args: tuple[Config, Scenario, int], shapes: dict[str, tuple[tuple[int, ...], np.dtype]]):
        self._shm: dict[str, list[SharedMemory]] = {}
        self._views: dict[str, list[np.ndarray]] = {}
        for kind, (shape, dtype) in shapes.items():
            size = int(np.prod(shape)) * dtype.itemsize
            self._shm[kind] = [SharedMemory(create=True, size=size) for _ in range(SLOTS)]
            self._views[kind] = [np.ndarray(shape, dtype, buffer=s.buf) for s in self._shm[kind]]
        self._free = {kind: list(range(SLOTS)) for kind in KINDS}
        self._in_worker: dict[str, list[Pending]] = {kind: [] for kind in KINDS}  # in submit order
        self._conns: list[Connection] = []
        self._procs: list[subprocess.Popen] = []
        self._ready = [False] * n
        self._jobs: list[list[Pending]] = [[] for _ in range(n)]  # per worker, in the order it renders them
        slots = {kind: [s.name for s in self._shm[kind]] for kind in KINDS}
        self._closed = False
        try:
            for _ in range(n):
                ours, theirs = socket.socketpair()
                # a process group of its own: Ctrl-C is the owner's to handle, and the owner's going
                # ends it. The owner's session all the same: the kernel shares the CPU between
                # sessions (autogroups) first, and a worker is part of its owner's job, not another
                # job beside it that takes a share of its own of a loaded machine
                p = subprocess.Popen([sys.executable, "-c", _BOOT, _ROOT, str(theirs.fileno())], env={**os.environ, **_WORKER_THREADS},
                                     pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, process_group=0)
                theirs.close()  # only the worker holds its end: the socket closes when either side goes
                self._procs.append(p)
                self._conns.append(Connection(ours.detach()))
                self._conns[-1].send((*args, slots, shapes))
        except BaseException:
            self.close()
            raise

    def ready(self) -> bool:
        """Take in what the workers sent (their ready word, finished frames); any worker ready?"""
        for w in range(len(self._conns)):
            while self._conns[w].poll():
                self._receive(w)
        return any(self._ready)

    def submit(self, job: RenderJob) -> Pending | None:
        """Hand `job` to the least busy ready worker; None: none is ready yet, or all are busy."""
        if not self.ready():
            return None
        ready = [w for w in range(len(self._conns)) if self._ready[w]]
        w = min(ready, key=lambda i: len(self._jobs[i]))
        if len(self._jobs[w]) >= QUEUE:
            return None
        if not self._free[job.kind]:  # every slot holds a frame not yet delivered: move the oldest out
            self.settle(self._in_worker[job.kind][0])
        pending = Pending(job)
        pending.worker, pending.slot = w, self._free[job.kind].pop()
        self._conns[w].send((pending.slot, job))
        self._jobs[w].append(pending)
        self._in_worker[job.kind].append(pending)
        return pending

    def settle(self, pending: Pending) -> None:
        """Wait for `pending`'s worker to finish it (and the jobs before it) and copy it out."""
        while pending.frame is None:
            self._receive(pending.worker)

    def _receive(self, w: int) -> None:
        try:
            msg = self._conns[w].recv()
        except (EOFError, OSError):
            raise RuntimeError(f"render worker {w} (pid {self._procs[w].pid}) died, exit code "
                               f"{self._procs[w].poll()}") from None
        if msg == "ready":
            self._ready[w] = True
            return
        pending = self._jobs[w].pop(0)
        if isinstance(msg, str):
            raise RuntimeError(f"render worker {w} failed on {pending.job.kind} frame {pending.job.index}:\n{msg}")
        kind = pending.job.kind
        # copied out: the slot is reused, the frame may be kept (recordings, the camera panel)
        setattr(msg, PIXELS[kind], self._views[kind][pending.slot].copy())
        pending.frame = msg
        self._free[kind].append(pending.slot)
        self._in_worker[kind].remove(pending)

    def settle_all(self) -> None:
        for kind in KINDS:
            for pending in list(self._in_worker[kind]):
                self.settle(pending)

    def close(self) -> None:
        """End the workers, free the shared memory."""
        if self._closed:
            return
        self._closed = True
        for conn in self._conns:
            try:
                conn.send(None)
            except OSError:
                pass  # already gone
            conn.close()
        for p in self._procs:
            try:
                p.wait(JOIN_S)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self._views.clear()  # the arrays hold the buffers: released before the blocks close
        for blocks in self._shm.values():
            for s in blocks:
                s.close()
                s.unlink()


def serve(fd: int) -> None:
    """A render worker on the socket `fd`: builds its own rig, then renders jobs into their slots
    until told to stop or its owner's end of the socket closes."""
    conn = Connection(fd)
    try:
        config, scenario, seed, slots, shapes = conn.recv()
    except (EOFError, OSError):
        return  # the owner is gone before it said anything
    # one thread: the owner's process has the other core (and more workers one each)
    cv2.setNumThreads(1)
    keep_image_memory()
    rig = CameraRig.build(config, scenario, seed)
    rig.world.cast_threads = 1
    shm = {kind: [SharedMemory(name=n) for n in names] for kind, names in slots.items()}
    for blocks in shm.values():
        for s in blocks:
            # attaching registers the block with a tracker of this process's own (Python < 3.13),
            # which would unlink it when this worker ends: the owner created it and unlinks it
            resource_tracker.unregister(s._name, "shared_memory")  # type: ignore[attr-defined]
    views = {kind: [np.ndarray(shapes[kind][0], shapes[kind][1], buffer=s.buf) for s in blocks]
             for kind, blocks in shm.items()}
    try:
        conn.send("ready")
        while True:
            msg = conn.recv()
            if msg is None:
                break
            slot, job = msg
            try:
                frame = rig.expose(job)
                views[job.kind][slot][...] = getattr(frame, PIXELS[job.kind])
                setattr(frame, PIXELS[job.kind], _NO_PIXELS)
                conn.send(frame)
            except Exception:
                conn.send(traceback.format_exc())
    except (EOFError, OSError):
        pass  # the owner is gone
    finally:
        views.clear()
        for blocks in shm.values():
            for s in blocks:
                s.close()
