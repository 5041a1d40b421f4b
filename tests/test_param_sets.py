"""Named parameter sets (app/web/param_sets.py) over a real console: save, list, load, delete; names
that could leave the directory refused; a damaged or out-of-range set refused with nothing changed."""

from __future__ import annotations

import json

import pytest

from tests.console_server import FAST, ConsoleServer


def _obstacles(c: ConsoleServer) -> dict:
    return c.http.get("/api/params").json()["obstacles"]


def test_sets_round_trip_and_refuse_bad_names_and_bad_files(tmp_path, monkeypatch):
    monkeypatch.delenv("UAVEXP_TOKEN", raising=False)
    with ConsoleServer(overrides=FAST + (f'server.param_sets_dir="{tmp_path}"',)) as c:
        listed = c.http.get("/api/params/sets").json()
        assert listed["sets"] == [] and listed["loaded"]["source"] == "startup configuration"
        assert listed["loaded"]["obstacles"]["plane_threshold_m"] == 0.02

        assert c.http.patch("/api/params", json={"obstacles": {"plane_threshold_m": 0.012, "voxel_m": 0.015}}).status_code == 200
        saved = c.http.put("/api/params/sets/fine_1", json={})
        assert saved.status_code == 200 and saved.json()["obstacles"]["plane_threshold_m"] == 0.012
        assert [s["name"] for s in c.http.get("/api/params/sets").json()["sets"]] == ["fine_1"]
        assert c.http.patch("/api/params", json={"obstacles": {"plane_threshold_m": 0.03}}).status_code == 200

        loaded = c.http.post("/api/params/sets/fine_1/load", json={})
        assert loaded.status_code == 200 and loaded.json()["obstacles"]["plane_threshold_m"] == 0.012
        assert c.console.mission.config.obstacles.voxel_m == 0.015
        assert c.http.get("/api/params/sets").json()["loaded"]["source"] == "fine_1"

        for bad in (".hidden", "a.b", "x" * 65, "-lead", "sp ace"):
            r = c.http.put(f"/api/params/sets/{bad}", json={})
            assert r.status_code == 422, bad
            assert r.json()["detail"]["key"] == "name" and "letters, digits" in r.json()["detail"]["allowed"]
        assert c.http.put("/api/params/sets/..%2F..%2Fescape", json={}).status_code in (404, 422)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["fine_1.json"]  # nothing written elsewhere
        assert not (tmp_path.parent / "escape.json").exists()

        # a set edited by hand beyond a range: refused with key, value and range; nothing changes
        data = json.loads((tmp_path / "fine_1.json").read_text())
        data["obstacles"]["voxel_m"] = 7.0
        (tmp_path / "hand.json").write_text(json.dumps(data))
        before = _obstacles(c)
        r = c.http.post("/api/params/sets/hand/load", json={})
        assert r.status_code == 422
        assert r.json()["detail"]["key"] == "obstacles.voxel_m" and r.json()["detail"]["value"] == 7.0
        assert _obstacles(c) == before
        (tmp_path / "broken.json").write_text("{not json")
        r = c.http.post("/api/params/sets/broken/load", json={})
        assert r.status_code == 422 and r.json()["detail"]["key"] == "sets.broken"
        assert c.http.post("/api/params/sets/missing/load", json={}).status_code == 404

        assert c.http.request("DELETE", "/api/params/sets/fine_1", json={}).status_code == 200
        assert not (tmp_path / "fine_1.json").exists()
        assert c.http.request("DELETE", "/api/params/sets/fine_1", json={}).status_code == 404


def test_sets_need_the_token(tmp_path, monkeypatch):
    monkeypatch.delenv("UAVEXP_TOKEN", raising=False)
    with ConsoleServer(overrides=FAST + (f'server.param_sets_dir="{tmp_path}"',), config_host="0.0.0.0",
                       token="sets-token") as c:
        for method, path in (("GET", "/api/params/sets"), ("PUT", "/api/params/sets/a"),
                             ("POST", "/api/params/sets/a/load"), ("DELETE", "/api/params/sets/a")):
            assert c.anon.request(method, path, json={}).status_code == 401, (method, path)
        assert not any(tmp_path.iterdir())
        ok = c.http.put("/api/params/sets/a", json={})
        assert ok.status_code == 200


@pytest.mark.parametrize("name", ["a", "A-1_b", "x" * 64])
def test_good_names_are_accepted(name):
    from app.web.param_sets import check_name
    assert check_name(name) == name
