"""Recordings are the operator's (issue 22): each mission's MCAP has a name of its own, is never
overwritten and never deleted by the console, across missions and restarts, and is listed for
replay afterwards; a disk budget stops recording with a warning instead of deleting anything.

The console tests run the real parts: uvicorn through tests/console_server.py, the mission, the
simulator. They wait on conditions, never on durations.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import pytest
from mcap.reader import make_reader

import app.export.records as records
from app.config import RecordingConfig, load_config
from app.export.mcap_sink import McapStream
from app.samples import LogSample
from pipeline.params import ParamError
from tests.console_server import FAST, ConsoleServer, wait_for

NAME = re.compile(r"^\d{4}-\d{2}-\d{2}T\d{6}Z_full_two_ugvs_[0-9a-f]{4}\.mcap$")


def _files(directory: Path) -> dict[str, str]:
    """name -> sha256 of every recording in `directory`."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(directory.glob("*.mcap"))}


def _alarm(c: ConsoleServer, aid: str = "recording_stopped") -> dict | None:
    return next((a for a in c.status()["alarms"] if a["id"] == aid), None)


def _record_one_mission(c: ConsoleServer) -> Path:
    """Launch a survey, let it record, abort it; its recording is closed when this returns."""
    c.wait_preflight()
    r = c.http.post("/api/survey", json={})
    assert r.status_code == 200, r.text
    wait_for(lambda: (rec := c.console.recording()) is not None and rec.messages > 50, timeout_s=120,
             what="the survey's first recorded samples")
    assert c.http.post("/api/abort", json={}).status_code == 200
    wait_for(lambda: c.console.recording().finished, timeout_s=60, what="the aborted mission's recording to close")
    return c.console.recording().path


def _reset(c: ConsoleServer) -> None:
    assert c.http.post("/api/reset", json={}).status_code == 200
    wait_for(lambda: c.status()["phase"] == "idle", timeout_s=60, what="a new, idle mission")


# --- names, the budget and its parameters, without a console ----------------------------------

def test_names_are_utc_time_scenario_and_a_short_id_and_labelled_for_the_replay_bar():
    name = records.recording_name("full_two_ugvs", wall_s=1798076112.0)  # 2026-12-24 01:35:12 UTC
    assert re.fullmatch(r"2026-12-24T013512Z_full_two_ugvs_[0-9a-f]{4}\.mcap", name), name
    assert records.recording_label(name) == f"2026-12-24 01:35:12 UTC · full_two_ugvs · {name[-9:-5]}"
    assert records.recording_label("copy of it.mcap") == "copy of it.mcap"
    odd = records.recording_name("../a b/ä", wall_s=0.0)  # a scenario name is never a path
    assert re.fullmatch(r"1970-01-01T000000Z_a-b_[0-9a-f]{4}\.mcap", odd), odd
    assert len({records.recording_name("x", wall_s=0.0) for _ in range(200)}) > 150  # the ids differ


def test_a_stream_never_opens_over_an_existing_file(tmp_path):
    path = tmp_path / "kept.mcap"
    path.write_bytes(b"the operator's")
    with pytest.raises(FileExistsError):
        McapStream(path, max_bytes=10**6, max_duration_s=60)
    assert path.read_bytes() == b"the operator's"
    fresh = McapStream(tmp_path / "new.mcap", max_bytes=10**6, max_duration_s=60)
    assert not records.is_closed(fresh.path)
    fresh.add(LogSample(0.0, "info", "m", "hello"))
    fresh.finish()
    assert records.is_closed(fresh.path) and not records.is_closed(path)


def test_the_budget_and_the_free_floor_are_read_from_the_directory(tmp_path):
    (tmp_path / "a.mcap").write_bytes(b"x" * 600_000)
    (tmp_path / "b.mcap").write_bytes(b"x" * 300_000)
    (tmp_path / "notes.txt").write_bytes(b"x" * 5_000_000)  # not a recording: not counted
    budget = records.DiskBudget(RecordingConfig(max_total_mb=1.0, min_free_mb=0.0), tmp_path)
    assert budget.refusal(fresh=True) == ""  # 0.9 MB of 1 MB
    assert budget.refusal(tmp_path / "c.mcap", 50_000) == ""
    why = budget.refusal(tmp_path / "c.mcap", 150_000)  # its own growth counts between two looks
    assert "recording.max_total_mb = 1 MB" in why and str(tmp_path) in why and "1.1 MB" in why
    floor = records.DiskBudget(RecordingConfig(min_free_mb=1e8), tmp_path)  # 100 TB free: no disk here
    why = floor.refusal(fresh=True)
    assert "recording.min_free_mb = 1e+08 MB" in why and str(tmp_path) in why
    assert {p.name for p in tmp_path.iterdir()} == {"a.mcap", "b.mcap", "notes.txt"}  # nothing deleted


@pytest.mark.parametrize("key, value, allowed", [("max_total_mb", "0", "[1.0, 100000000.0] MB"),
                                                 ("min_free_mb", "-1", "[0.0, 100000000.0] MB"),
                                                 ("max_total_mb", '"lots"', "must be a number")])
def test_bad_budget_values_name_the_key_the_value_and_the_range(key, value, allowed):
    with pytest.raises(ParamError) as exc:
        load_config(overrides=[f"recording.{key}={value}"])
    assert exc.value.key == f"recording.{key}" and allowed in str(exc.value), str(exc.value)


# --- a real console, restarted ----------------------------------------------------------------

@pytest.mark.slow
def test_recordings_survive_two_restarts_and_two_missions_each(tmp_path, monkeypatch):
    rec_dir = tmp_path / "recordings"
    rec_dir.mkdir()
    # the operator's own files in the same directory: a recording left open by a killed console, a copy
    (rec_dir / "left-open.mcap").write_bytes(records.MCAP_MAGIC + b"\0" * 1000)
    (rec_dir / "Copy_of_a_flight.mcap").write_bytes(b"not even MCAP")
    overrides = FAST + (f'recording.dir="{rec_dir}"',)
    seen: dict[str, str] = _files(rec_dir)
    made: list[str] = []
    for run in range(3):  # the first start, then two restarts on the same directory
        if run == 2:  # the name drawn first is one an earlier run used: the console draws another
            names = iter([made[0]])
            real = records.recording_name
            monkeypatch.setattr(records, "recording_name",
                                lambda scenario, **kw: next(names, None) or real(scenario, **kw))
        with ConsoleServer(overrides=overrides) as c:
            assert _files(rec_dir) == seen  # a start deletes nothing and rewrites nothing
            listed = c.http.get("/api/replay/recordings").json()["recordings"]
            assert {e["name"] for e in listed} == set(seen)  # every earlier recording, from every run
            for _ in range(2):
                path = _record_one_mission(c)
                assert path.parent == rec_dir and path.name not in seen and NAME.match(path.name), path.name
                made.append(path.name)
                _reset(c)  # the mission becomes "previous"; the next one's end lets it go
                now = _files(rec_dir)
                assert {k: now[k] for k in seen} == seen  # nothing deleted, nothing overwritten
                seen = now
            assert c.status()["previous_mission"] == "full_two_ugvs"
            listed = c.http.get("/api/replay/recordings").json()["recordings"]
            assert listed[0]["name"] == "previous"
            rest = listed[1:]
            newest_first = sorted((e["name"] for e in rest), key=lambda n: ((rec_dir / n).stat().st_mtime, n),
                                  reverse=True)
            assert [e["name"] for e in rest] == newest_first
            assert {e["name"] for e in rest} | {c.console.records.previous.recording.path.name} == set(seen)
            for e in rest:
                assert e["size_bytes"] == (rec_dir / e["name"]).stat().st_size
                mine = e["name"] in made
                assert e["finished"] == mine, e  # the operator's files were never closed MCAP files
                if mine:
                    assert e["label"].startswith(e["name"][:10] + " ") and "full_two_ugvs" in e["label"]
    assert len(made) == len(set(made)) == 6 and set(made) <= set(seen)
    final = _files(rec_dir)
    assert final == seen and set(final) == set(made) | {"left-open.mcap", "Copy_of_a_flight.mcap"}
    for name in made:  # each one a closed MCAP file of its own mission
        with open(rec_dir / name, "rb") as f:
            summary = make_reader(f).get_summary()
        assert summary.statistics.message_count > 50
    # a restarted console replays a file of an earlier run by name
    with ConsoleServer(overrides=overrides) as c:
        info = c.http.post("/api/replay/open", json={"name": made[0]}).json()
        assert info["file"] == made[0] and info["scenario"] == "full_two_ugvs" and info["messages"] > 50
        c.http.post("/api/replay/close", json={})
    assert _files(rec_dir) == final


def test_the_disk_budget_stops_the_recording_with_a_warning_and_deletes_nothing(tmp_path):
    rec_dir = tmp_path / "recordings"
    rec_dir.mkdir()
    (rec_dir / "earlier.mcap").write_bytes(b"\x89" * 900_000)  # 0.9 MB of the operator's
    overrides = FAST + (f'recording.dir="{rec_dir}"', "recording.max_total_mb=1.0")
    with ConsoleServer(overrides=overrides) as c:
        assert _alarm(c) is None  # 0.9 MB of 1 MB: the launch will be recorded
        c.wait_preflight()
        assert c.http.post("/api/survey", json={}).status_code == 200
        alarm = wait_for(lambda: _alarm(c), timeout_s=120, what="the recording_stopped alarm")
        assert alarm["severity"] == "warning"
        assert "recording.max_total_mb = 1 MB" in alarm["text"] and str(rec_dir) in alarm["text"]
        assert "stopped" in alarm["text"] and "nothing was deleted" in alarm["text"]
        stream = c.console.recording()
        assert stream.finished and stream.path.parent == rec_dir  # closed, not deleted
        events = c.http.get("/api/events").json()
        assert any(e["level"] == "warning" and e["source"] == "alarm" and "recording.max_total_mb" in e["message"]
                   for e in events)
        size = stream.path.stat().st_size
        # the mission flies on (20 simulated seconds more), and the file does not grow
        t0 = c.console.mission.snapshot().t
        wait_for(lambda: c.console.mission.snapshot().t > t0 + 20 or c.status()["phase"] not in ("survey", "map_initialised"),
                 timeout_s=300, what="20 more simulated seconds")
        assert stream.path.stat().st_size == size and c.console.recording() is stream
        with open(stream.path, "rb") as f:
            reader = make_reader(f)
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert "recording.max_total_mb" in meta["mission"]["stopped"]
        assert (rec_dir / "earlier.mcap").read_bytes() == b"\x89" * 900_000
        # Reset: the new, idle mission says before a launch that it would not be recorded ...
        assert c.http.post("/api/abort", json={}).status_code in (200, 409)
        _reset(c)
        # (the status is published by the stepping thread: the old mission's alarm may be read first)
        wait_for(lambda: "next mission will not be recorded" in (_alarm(c) or {}).get("text", ""), timeout_s=60,
                 what="the idle mission's recording warning")
        c.wait_preflight()
        assert c.http.post("/api/survey", json={}).status_code == 200  # the mission is not refused, ...
        wait_for(lambda: "not recording this mission" in (_alarm(c) or {}).get("text", ""), timeout_s=60,
                 what="the launched mission's recording warning")
        assert c.console.recording() is None and c.http.get("/api/record.mcap").status_code == 404  # ... only its recording
        assert _files(rec_dir).keys() == {"earlier.mcap", stream.path.name}
        # the operator makes room: the next idle mission's warning clears
        assert c.http.post("/api/abort", json={}).status_code in (200, 409)
        (rec_dir / "earlier.mcap").unlink()
        _reset(c)  # a new mission looks at the directory at its first step
        t0 = c.console.mission.snapshot().t
        wait_for(lambda: c.console.mission.snapshot().t > t0 + 1.0, timeout_s=60, what="the new mission's first steps")
        wait_for(lambda: _alarm(c) is None, timeout_s=60, what="the warning to clear")
    assert _files(rec_dir).keys() == {stream.path.name} and stream.path.stat().st_size == size
