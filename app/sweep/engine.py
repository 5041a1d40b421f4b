"""Running a sweep's runs: a local process pool or Ray, each result written the moment it arrives.

`DIR/runs/<id>.json` is written atomically (a temporary file renamed over it), so after a crash or
Ctrl-C every run file is whole and a rerun of the same command skips exactly the runs that have
one; `DIR/results.csv` is rewritten (atomically too) from the run files after every result.

The local engine gives each run a process pool of its own (the spawn context, one worker, shut
down after its one task): a worker that dies breaks only its own pool, so the crash is pinned on
exactly that run, and no leak or state outlives it. Ray runs the same task function as tasks of
one CPU each, never retried.
"""

from __future__ import annotations

import faulthandler
import json
import multiprocessing
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import closing
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from tqdm import tqdm

from app.sweep.table import write_atomic, write_table

if TYPE_CHECKING:  # a worker unpickles `guarded` from here: it imports nothing of the simulator
    from app.sweep.plan import Run

Task = dict
TaskFn = Callable[[Task], dict]


def load_records(out: Path) -> dict[str, dict]:
    """Every finished run of the sweep folder, by id."""
    records = {}
    for p in sorted((out / "runs").glob("*.json")):
        rec = json.loads(p.read_text())
        records[rec["id"]] = rec
    return records


def guarded(task_fn: TaskFn, task: Task) -> dict:
    """`task_fn(task)` in a worker, which a run past its `timeout_s` ends: faulthandler's watchdog
    thread prints where the run was and exits the process even while the mission holds the
    interpreter in native code; the engine then sees a dead worker and records the timeout."""
    if task["timeout_s"]:
        faulthandler.dump_traceback_later(task["timeout_s"], exit=True, file=sys.stderr)
    try:
        return task_fn(task)
    finally:
        if task["timeout_s"]:
            faulthandler.cancel_dump_traceback_later()


def dead_worker(elapsed_s: float, timeout_s: float | None) -> dict:
    """What a run whose worker process died says: a timeout (its own watchdog ended it) or a crash."""
    if timeout_s and elapsed_s >= timeout_s:
        return {"status": "timeout", "error": f"no result within --timeout {timeout_s:g} s", "wall_s": round(elapsed_s, 2)}
    return {"status": "crashed", "error": "the worker process died", "wall_s": round(elapsed_s, 2)}


class PoolEngine:
    """A process pool of one per run, at most `workers` at once."""

    def __init__(self, workers: int, task_fn: TaskFn, timeout_s: float | None):
        self.workers, self.task_fn, self.timeout_s = workers, task_fn, timeout_s
        self._context = multiprocessing.get_context("spawn")
        self._pools: dict[Future, ProcessPoolExecutor] = {}

    def submit(self, task: Task) -> Future:
        pool = ProcessPoolExecutor(max_workers=1, mp_context=self._context)
        future = pool.submit(guarded, self.task_fn, task)
        self._pools[future] = pool
        return future

    def wait(self, handles: list) -> list:
        return list(wait(handles, return_when=FIRST_COMPLETED).done)

    def outcome(self, handle: Future, elapsed_s: float) -> dict:
        self._pools.pop(handle).shutdown(wait=False)
        try:
            return handle.result()
        except BrokenProcessPool:
            return dead_worker(elapsed_s, self.timeout_s)
        except Exception as exc:  # e.g. the task could not be sent to the worker
            return {"status": "error", "error": f"{type(exc).__name__}: {exc}", "wall_s": round(elapsed_s, 2)}

    def close(self, running: list) -> None:
        """The pools of the runs still going (after Ctrl-C or an error): no new run starts; a worker
        already running ends with its run (a terminal's Ctrl-C reaches it too and ends it at once)."""
        for pool in self._pools.values():
            pool.shutdown(wait=False, cancel_futures=True)
        self._pools.clear()


class RayEngine:
    """The same tasks as Ray tasks (one CPU each, no retry) on a local Ray or a cluster."""

    def __init__(self, address: str, workers: int | None, task_fn: TaskFn, timeout_s: float | None):
        import ray  # only the Ray engine needs it

        self._ray = ray
        local = address == "local"
        # a cluster's workers get this checkout's packages; a local Ray imports them from here
        root = Path(__file__).resolve().parents[2]
        env = None if local else {"py_modules": [str(root / "app"), str(root / "pipeline")]}
        self._started = not ray.is_initialized()
        if self._started:
            ray.init(address=None if local else address, num_cpus=workers if local else None,
                     include_dashboard=False, runtime_env=env, log_to_driver=True)
        self.workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        self.timeout_s = timeout_s
        self.task_fn = task_fn
        self._remote = ray.remote(num_cpus=1, max_retries=0)(guarded)

    def submit(self, task: Task):
        return self._remote.remote(self.task_fn, task)

    def wait(self, handles: list) -> list:
        done, _ = self._ray.wait(handles, num_returns=1)
        return done

    def outcome(self, handle, elapsed_s: float) -> dict:
        exc_types = self._ray.exceptions
        try:
            return self._ray.get(handle)
        except (exc_types.WorkerCrashedError, exc_types.NodeDiedError, exc_types.LocalRayletDiedError):
            return dead_worker(elapsed_s, self.timeout_s)
        except exc_types.RayError as exc:
            return {"status": "error", "error": f"{type(exc).__name__}: {exc}", "wall_s": round(elapsed_s, 2)}

    def close(self, running: list) -> None:
        for handle in running:  # a cluster's workers go on to the next job, not this sweep's leftovers
            self._ray.cancel(handle, force=True)
        if self._started:
            self._ray.shutdown()


def results(engine, tasks: list[Task]) -> Iterator[tuple[Task, dict]]:
    """(task, outcome) as each run ends, at most `engine.workers` runs at once."""
    pending = list(reversed(tasks))
    running: dict = {}  # handle -> (task, start [s])
    try:
        while pending or running:
            while pending and len(running) < engine.workers:
                task = pending.pop()
                running[engine.submit(task)] = (task, time.monotonic())
            for handle in engine.wait(list(running)):
                task, t0 = running.pop(handle)
                yield task, engine.outcome(handle, time.monotonic() - t0)
    finally:
        engine.close(list(running))


@dataclass
class SweepResult:
    records: dict[str, dict]  # every finished run in the folder, by id
    ran: list[str]  # the ids this call ran
    skipped: int  # runs already finished before it


def task_of(run: Run, *, max_sim_s: float, timeout_s: float | None, config_path: str | None) -> Task:
    return {"id": run.id, "scenario": run.scenario.as_task(), "seed": run.seed, "overrides": list(run.overrides),
            "max_sim_s": max_sim_s, "timeout_s": timeout_s, "config_path": config_path}


def record_of(run: Run, task: Task, outcome: dict) -> dict:
    """The run file: what decided the run (enough to repeat it), then what it gave."""
    return {"id": run.id, "scenario": run.scenario.label, "scenario_path": run.scenario.path,
            "random": run.scenario.as_task()["random"], "seed": run.seed, "arm": run.arm, "grid": dict(run.grid),
            "overrides": list(run.overrides), "max_sim_s": task["max_sim_s"], "timeout_s": task["timeout_s"],
            "config_file": task["config_path"], **outcome}


def run_sweep(runs: list[Run], out: Path, engine, *, max_sim_s: float, timeout_s: float | None,
              config_path: str | None, progress: bool = True) -> SweepResult:
    """Run every run of `runs` not yet in `out`, each written as it ends; `engine` is closed after."""
    (out / "runs").mkdir(parents=True, exist_ok=True)
    records = load_records(out)
    todo = [r for r in runs if r.id not in records]
    by_id = {r.id: r for r in todo}
    write_table(out, records)
    tasks = [task_of(r, max_sim_s=max_sim_s, timeout_s=timeout_s, config_path=config_path) for r in todo]
    ran: list[str] = []
    bar = tqdm(total=len(runs), initial=len(runs) - len(todo), unit="run", disable=not progress, smoothing=0.1)
    try:
        with closing(results(engine, tasks)) as stream:  # closed (the engine too) on Ctrl-C in this loop
            for task, outcome in stream:
                rec = record_of(by_id[task["id"]], task, outcome)
                write_atomic(out / "runs" / f"{rec['id']}.json", json.dumps(rec, indent=1) + "\n")
                records[rec["id"]] = rec
                ran.append(rec["id"])
                write_table(out, records)
                done = [r for r in records.values() if r["id"] in by_id]
                ok = sum(r["status"] == "ok" for r in done)
                success = sum(bool(((r.get("report") or {}).get("success") or {}).get("all")) for r in done)
                bar.set_postfix_str(f"success {success}/{len(done)}, not ok {len(done) - ok}", refresh=False)
                bar.update()
    finally:
        bar.close()
    return SweepResult(records, ran, len(runs) - len(todo))
