"""One run of a sweep, in a worker process (a process pool's or a Ray worker's): a whole headless
mission on the embedded simulator, its report returned as JSON-ready data."""

from __future__ import annotations

import hashlib
import json
import logging
import time
import traceback

from app.backends.compose import SimProvider
from app.config import Config, load_config
from app.session import open_session, run_headless
from app.backends.sim import Scenario, load_scenario, random_arena


def run_scenario(config: Config, scenario: Scenario, *, seed: int | None = None, max_sim_s: float = 3600.0) -> dict:
    """A whole headless mission on the embedded simulator's `scenario` (tests, benchmarks): the report."""
    return run_mission(config, scenario, seed=seed, max_sim_s=max_sim_s)[0]


def run_mission(config: Config, scenario: Scenario, *, seed: int | None, max_sim_s: float) -> tuple[dict, list]:
    """The report and the coverage over time, [(s since the exploration started, coverage)], which
    the report leaves out (the console's report is asked for every second)."""
    session = open_session(SimProvider(scenario), config, seed=seed)
    try:
        report = run_headless(session, max_sim_s=max_sim_s)
        return report, [[round(t, 2), round(c, 4)] for t, c in session.evaluator.coverage_log]
    finally:
        session.close()


def config_hash(config: Config) -> str:
    """Of every resolved value (the config file, --set, the grid point, the control): rows that share
    it ran the same configuration."""
    return hashlib.sha256(json.dumps(config.shown(), sort_keys=True, default=str).encode()).hexdigest()[:12]


def scenario_of(task: dict, config: Config) -> Scenario:
    spec = task["scenario"]
    if spec["path"]:
        return load_scenario(spec["path"], limits=config.sim.world)
    return random_arena(task["seed"], **spec["random"])


def run_task(task: dict) -> dict:
    """The mission both engines run: {"status": "ok", "report": ...} or {"status": "error", "error": ...}."""
    logging.basicConfig(level=logging.WARNING, format="%(name)s %(levelname)s: %(message)s")
    t0 = time.perf_counter()
    try:
        # as `app mission`: the scenario within the limits of the config as given; then its flight
        # height and speed, the sweep's overrides on top
        scenario = scenario_of(task, load_config(task["config_path"], task["overrides"]))
        config = load_config(task["config_path"], scenario.site().config_overrides() + task["overrides"])
        report, coverage_log = run_mission(config, scenario, seed=task["seed"], max_sim_s=task["max_sim_s"])
        return {"status": "ok", "config_hash": config_hash(config), "report": report, "coverage_log": coverage_log,
                "wall_s": round(time.perf_counter() - t0, 2)}
    except Exception as exc:  # the run's failure is a row of the table, not the sweep's end
        return {"status": "error", "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(),
                "wall_s": round(time.perf_counter() - t0, 2)}
