"""Exploration alone, without the survey, from the TRUE initial poses (tests and benchmarks that
measure exploration itself: a survey costs minutes of wall time)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from app.backends.sim import SimBackend
from app.config import Config
from app.evaluation.report import Evaluator
from app.mission.fleet import Fleet
from app.sim.scenario import Scenario
from app.sim.truth import SimTruth


def explore_from_truth(config: Config, scenario: Scenario, *, seed: int | None = None, uav_obstacles: np.ndarray | None,
                       max_time_s: float | None = None,
                       on_step: Callable[[SimBackend, Fleet], None] | None = None) -> tuple[dict, Fleet]:
    """uav_obstacles: (N, 3) cloud in `map` (e.g. app.sim.arenas.truth_obstacle_cloud) or None;
    on_step(backend, fleet) after every tick. Returns (the report's `exploration`, fleet)."""
    backend = SimBackend(config, scenario, seed=seed)
    truth = SimTruth(scenario, backend.sim.world, backend.sim.truth)
    T = {u.name: truth.T_map_odom(u.name) for u in scenario.ugvs}
    fleet = Fleet(config, backend.ugvs, T, uav_obstacles=uav_obstacles, area=scenario.arena.size,
                  t0=backend.clock.now())
    evaluator = Evaluator(truth)
    limit = config.mission.exploration_timeout_s if max_time_s is None else max_time_s
    while not fleet.done and backend.clock.now() - fleet.t0 < limit:
        backend.step()
        t = backend.clock.now()
        fleet.on_readings()
        fleet.step(t)
        evaluator.observe_map(t, t0=fleet.t0, map_grid=fleet.map_grid,
                              merged=None if fleet.merged is None else fleet.merged.data, version=fleet.map_version)
        if on_step is not None:
            on_step(backend, fleet)
    return evaluator.exploration(fleet.figures(), backend.clock.now()), fleet
