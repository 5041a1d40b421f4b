"""`python -m app sweep` (app/sweep/): bad arguments refused, runs resumed and never repeated, a
dead or hung worker recorded, Ctrl-C and a rerun, real missions through the CLI, Ray on this machine.

Tests that only need the engine run tests/sweep_tasks.py's stand-in (each run still a spawned worker
process); the slow ones run real missions of a tiny scenario (survey only, fast flight)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from app.__main__ import main as app_main
from app.sweep.cli import main as sweep_main
from app.sweep.plan import SweepError, parse_grid, parse_scenarios, parse_seeds, plan_runs
from app.sweep.report import wilson
from tests import sweep_tasks

TINY = ["--scenarios", "localization_single", "--set", "mission.explore=false", "--set", "uav.speed_mps=0.5",
        "--max-sim-s", "60"]


def _rows(out: Path) -> list[dict]:
    with open(out / "results.csv") as f:
        return list(csv.DictReader(f))


def _calls(tmp: Path) -> list[str]:
    """The run ids of every call of the stand-in so far, once per call."""
    return sorted(p.name.split(".")[0] for p in (tmp / "calls").glob("*")) if (tmp / "calls").exists() else []


@pytest.fixture
def fake(tmp_path, monkeypatch):
    monkeypatch.setenv("SWEEP_TEST_DIR", str(tmp_path))
    return lambda argv: sweep_main(argv, task_fn=sweep_tasks.fake_mission, progress=False)


@pytest.mark.parametrize("argv, names", [
    (["--seeds", "5-2"], "--seeds '5-2'"),
    (["--seeds", "a"], "--seeds 'a'"),
    (["--seeds", "0-99999999999"], "--seeds"),
    (["--scenarios", "no_such_scenario"], "--scenarios 'no_such_scenario'"),
    (["--scenarios", "random:size=1x1"], "--scenarios 'random:size=1x1'"),
    (["--scenarios", "random:rooms=3"], "--scenarios 'random:rooms=3'"),
    (["--scenarios", "random:door_m=0.9-5"], "--scenarios 'random:door_m=0.9-5': door_m = (0.9, 5.0)"),
    (["--scenarios", "random:door_m=wide"], "--scenarios 'random:door_m=wide': door_m must be MIN-MAX"),
    (["--scenarios", "random:obstacle_height_m=0.1-0.2-0.3"], "obstacle_height_m must be MIN-MAX"),
    (["--scenarios", "random:extra_doors=1.5"], "extra_doors must be an integer"),
    (["--scenarios", "random:terrain=hilly"], "terrain must be flat or uneven"),
    (["--scenarios", "random:terrain_amplitude_m=0.02"], "terrain_amplitude_m = (0.02, 0.02)"),
    (["--scenarios", "missing.toml"], "--scenarios 'missing.toml'"),
    (["--set", "obstacles.mode=bogus"], "--set 'obstacles.mode=bogus'"),
    (["--set", "nosuch.key=1"], "--set"),
    (["--grid", "uav.speed_mps"], "--grid 'uav.speed_mps'"),
    (["--grid", "uav.speed_mps=0.1,99"], "--grid 'uav.speed_mps=99'"),
    (["--grid", "mission.uav_obstacles=true,false", "--control"], "--grid 'mission.uav_obstacles'"),
    (["--workers", "0"], "--workers '0'"),
    (["--timeout", "-1"], "--timeout '-1'"),
    (["--max-sim-s", "soon"], "--max-sim-s 'soon'"),
])
def test_a_bad_argument_is_refused_naming_the_flag_and_value_and_nothing_is_written(tmp_path, capsys, argv, names):
    defaults = {"--scenarios": "localization_single", "--seeds": "0-1"}
    given = [x for flag, value in defaults.items() if flag not in argv for x in (flag, value)] + argv
    out = tmp_path / "out"
    code = app_main(["sweep", *given, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: ") and names in err
    assert not out.exists()


def test_a_run_id_is_what_decided_the_run():
    scen = parse_scenarios(["localization_single", "random:size=6x5,n_ugvs=1"])
    a = plan_runs(scen, parse_seeds("0-2,1"), parse_grid(["uav.speed_mps=0.2,0.3"]), ["mission.explore=false"],
                  control=True, config_path=None)
    b = plan_runs(scen, parse_seeds("0-2"), parse_grid(["uav.speed_mps=0.2,0.3"]), ["mission.explore=false"],
                  control=True, config_path=None)
    assert len(a) == 2 * 3 * 2 * 2 and len({r.id for r in a}) == len(a)  # the seed given twice runs once
    assert [r.id for r in a] == [r.id for r in b]
    c = plan_runs(scen, [0], [], ["mission.explore=true"], control=False, config_path=None)
    assert not {r.id for r in c} & {r.id for r in a}
    control = [r for r in a if r.arm == "control"]
    assert control and all(r.overrides[-1] == "mission.uav_obstacles=false" for r in control)


def test_a_scenario_spec_is_a_name_a_file_a_folder_or_the_random_generator(tmp_path):
    from app.sim.scenario import SCENARIO_DIR

    for name in ("holes", "localization_single"):
        (tmp_path / f"{name}.toml").write_text((SCENARIO_DIR / f"{name}.toml").read_text())
    rnd = "random:size=10x8,n_ugvs=4,n_obstacles=3,holes=false"
    specs = parse_scenarios(["holes", str(tmp_path), rnd])
    assert [s.label for s in specs] == ["holes", str(tmp_path / "holes.toml"), str(tmp_path / "localization_single.toml"),
                                        rnd]
    assert specs[0].digest == specs[1].digest != specs[2].digest  # the same text, another file
    assert specs[-1].is_random and specs[-1].random == (("size", (10.0, 8.0)), ("n_ugvs", 4), ("n_obstacles", 3),
                                                        ("holes", False))
    with pytest.raises(SweepError, match="named twice"):
        parse_scenarios([str(tmp_path / "holes.toml"), str(tmp_path)])


def test_the_random_generator_takes_its_own_parameters_ranges_as_min_max():
    rnd = ("random:room_m=4,door_m=0.8-1.0,extra_doors=1,obstacle_size_m=0.1-0.2,obstacle_height_m=0.05,"
           "hole_depth_m=0.1-0.15,terrain=Uneven,terrain_amplitude_m=0.01-0.02,terrain_wavelength_m=1-1.5")
    [spec] = parse_scenarios([rnd])
    assert dict(spec.random) == {"room_m": 4.0, "door_m": (0.8, 1.0), "extra_doors": 1, "obstacle_size_m": (0.1, 0.2),
                                 "obstacle_height_m": (0.05, 0.05), "hole_depth_m": (0.1, 0.15), "terrain": "uneven",
                                 "terrain_amplitude_m": (0.01, 0.02), "terrain_wavelength_m": (1.0, 1.5)}
    # a sweep folder made before these parameters resumes: its runs keep their ids
    [old] = parse_scenarios(["random:size=6x5,n_ugvs=1"])
    assert plan_runs([old], [0], [], [], control=False, config_path=None)[0].id == "00826ab105e6d985"


def test_the_wilson_interval():
    assert wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)


def test_a_rerun_skips_finished_runs_and_does_only_a_deleted_one(tmp_path, fake):
    out = tmp_path / "out"
    argv = ["--scenarios", "localization_single", "--seeds", "0-3", "--workers", "2", "--out", str(out)]
    assert fake(argv) == 0
    first = _calls(tmp_path)
    assert len(first) == 4 and len(set(first)) == 4
    assert fake(argv) == 0
    assert _calls(tmp_path) == first  # nothing ran again
    gone = sorted((out / "runs").glob("*.json"))[1]
    gone.unlink()
    assert fake(argv) == 0
    assert _calls(tmp_path) == sorted(first + [gone.stem])
    rows = _rows(out)
    assert sorted(r["seed"] for r in rows) == ["0", "1", "2", "3"] and {r["status"] for r in rows} == {"ok"}
    assert (out / "report.md").is_file() and (out / "success.png").is_file()
    assert (out / "coverage_over_time.png").stat().st_size > 1000


@pytest.mark.slow
def test_a_dead_and_a_hung_worker_are_recorded_and_the_sweep_finishes(tmp_path, fake):
    out = tmp_path / "out"
    seeds = f"{sweep_tasks.CRASH_SEED},{sweep_tasks.HANG_SEED},{sweep_tasks.RAISE_SEED},1,2"
    assert fake(["--scenarios", "localization_single", "--seeds", seeds, "--workers", "2", "--timeout", "3",
                 "--out", str(out)]) == 0
    rows = {int(r["seed"]): r for r in _rows(out)}
    assert {s: r["status"] for s, r in rows.items()} == {
        sweep_tasks.CRASH_SEED: "crashed", sweep_tasks.HANG_SEED: "timeout", sweep_tasks.RAISE_SEED: "error",
        1: "ok", 2: "ok"}
    assert "ValueError: a stand-in failure" in rows[sweep_tasks.RAISE_SEED]["error"]
    report = (out / "report.md").read_text()
    assert "## Runs without a report" in report and "no result within --timeout 3 s" in report


@pytest.mark.slow
def test_100_runs_survive_a_dead_worker_a_timeout_and_ctrl_c_and_a_rerun_loses_and_repeats_none(tmp_path, fake):
    out = tmp_path / "out"
    argv = ["--scenarios", "localization_single", "--seeds", "0-99", "--workers", "2", "--timeout", "3",
            "--out", str(out)]
    assert fake(argv) == 130  # the stand-in of INTERRUPT_SEED sent the sweep a SIGINT
    saved = {p.stem for p in (out / "runs").glob("*.json")}
    assert 0 < len(saved) < 100
    assert sorted(r["run_id"] for r in _rows(out)) == sorted(saved)  # the table is whole: every saved run, once
    before = _calls(tmp_path)
    assert fake(argv) == 0
    rerun = _calls(tmp_path)
    for c in before:
        rerun.remove(c)
    assert not set(rerun) & saved  # no finished run ran again
    rows = _rows(out)
    assert len(rows) == 100 and len({r["run_id"] for r in rows}) == 100
    status = {int(r["seed"]): r["status"] for r in rows}
    assert status.pop(sweep_tasks.CRASH_SEED) == "crashed" and status.pop(sweep_tasks.HANG_SEED) == "timeout"
    assert status.pop(sweep_tasks.RAISE_SEED) == "error"
    assert set(status.values()) == {"ok"}


@pytest.mark.slow
def test_real_missions_end_to_end_through_the_cli_with_the_control_paired(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["sweep", *TINY, "--seeds", "0-1", "--control", "--workers", "2", "--out", str(out)]
    assert app_main(argv) == 0
    rows = _rows(out)
    assert sorted((r["seed"], r["arm"]) for r in rows) == [("0", "control"), ("0", "treatment"),
                                                          ("1", "control"), ("1", "treatment")]
    for r in rows:
        assert r["status"] == "ok" and r["phase"] == "map_initialised" and r["success_ugvs_localized"] == "True"
        assert float(r["localization_mean_m"]) < 0.05 and r["config_hash"]
        assert "uav.speed_mps=0.5" in r["overrides"]
    # the control differs from the treatment in its config (and so its hash), nothing else
    assert {r["config_hash"] for r in rows if r["arm"] == "control"}.isdisjoint(
        {r["config_hash"] for r in rows if r["arm"] == "treatment"})
    run = json.loads(next((out / "runs").glob("*.json")).read_text())
    assert run["report"]["seed"] == run["seed"] and run["report"]["scenario"] == "localization_single"
    report = (out / "report.md").read_text()
    assert "| (no grid) | treatment | 2 | 2 | 0 / 0 / 0 |" in report and "McNemar" in report
    assert all((out / f"{name}.png").stat().st_size > 1000 for name in ("success", "errors", "coverage", "paired"))
    capsys.readouterr()
    assert app_main(argv) == 0
    assert "0 run(s) ran, 4 already done" in capsys.readouterr().out


@pytest.mark.slow
def test_ray_on_this_machine_runs_two_real_missions(tmp_path):
    pytest.importorskip("ray", reason="ray is not installed (the test extra has it)")
    out = tmp_path / "out"
    assert sweep_main([*TINY, "--seeds", "3-4", "--ray", "local", "--workers", "2", "--out", str(out)],
                      progress=False) == 0
    rows = _rows(out)
    assert sorted(r["seed"] for r in rows) == ["3", "4"]
    assert all(r["status"] == "ok" and float(r["localization_mean_m"]) < 0.05 for r in rows)
