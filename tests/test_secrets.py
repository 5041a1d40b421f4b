"""No secret leaves the console: random token and MAVLink signing key, looked for in every response
of every documented route, both WebSockets, every recording format, the headless report and every
log line (issue 21: the signing key was in GET /api/params, /api/report, the MCAP and --report)."""

from __future__ import annotations

import io
import json
import logging
import os
import secrets
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from websockets.sync.client import connect

from app.config import load_config
from pipeline.params import ParamError
from tests.console_server import FAST, ConsoleServer, wait_for

ROOT = Path(__file__).resolve().parents[1]


def _forms(secret: str) -> list[bytes]:
    """The ways a secret could show: as given, and a hex key as its raw bytes (a binary recording)."""
    out = [secret.encode()]
    try:
        out.append(bytes.fromhex(secret))
    except ValueError:
        pass
    return out


def _assert_absent(blob: bytes, secrets_: list[str], where: str) -> None:
    for s in secrets_:
        for form in _forms(s):
            assert form not in blob, f"a secret is in {where}"


def _unzipped(content: bytes) -> bytes:
    with zipfile.ZipFile(io.BytesIO(content)) as z:
        return b"".join(z.read(n) for n in z.namelist())


def _walk(c: ConsoleServer, hidden: list[str], *, expect: tuple[str, ...]) -> None:
    """GET every documented route without path parameters; `expect` must have answered 200 with a body."""
    answered = {}
    for path, ops in c.http.get("/openapi.json").json()["paths"].items():
        if "get" not in ops or "{" in path:
            continue
        r = c.http.get(path)
        body = _unzipped(r.content) if path.endswith(".zip") and r.status_code == 200 else r.content
        _assert_absent(body + str(r.headers).encode(), hidden, f"GET {path}")
        answered[path] = (r.status_code, len(r.content))
    assert sum(status == 200 for status, _ in answered.values()) > 15, answered
    assert all(answered[p][0] == 200 and answered[p][1] > 500 for p in expect), answered


@pytest.mark.slow
def test_no_route_recording_or_log_line_holds_a_secret(caplog):
    token, key = secrets.token_urlsafe(24), secrets.token_hex(32)
    hidden = [token, key]
    caplog.set_level(logging.DEBUG)
    with ConsoleServer(overrides=(*FAST, f"mavlink.signing_key={key}"), token=token) as c:
        assert c.http.post("/api/survey", json={}).status_code == 200
        wait_for(lambda: c.console.recording() is not None and c.console.recording().messages > 50, timeout_s=120,
                 what="the survey's first recorded samples")
        with connect(c.url.replace("http", "ws") + "/api/events", open_timeout=30,
                     additional_headers={"Authorization": f"Bearer {token}"}) as ws:
            _assert_absent(ws.recv(timeout=30).encode(), hidden, "WS /api/events")
        assert c.http.post("/api/abort", json={}).status_code == 200
        params = c.http.get("/api/params").json()
        assert params["mavlink"]["signing_key"] == "***" and params["server"]["token"] == "***"
        _walk(c, hidden, expect=("/api/record.mcap", "/api/record.bag.zip", "/api/report"))
        assert c.http.post("/api/reset", json={}).status_code == 200  # the aborted mission becomes "previous"
        wait_for(lambda: c.status()["previous_mission"] is not None, timeout_s=60, what="the previous mission")
        _walk(c, hidden, expect=("/api/previous/record.mcap", "/api/previous/report"))
        for mcap in c.console.records.dir.glob("*.mcap"):  # the files on disk, as the operator keeps them
            _assert_absent(mcap.read_bytes(), hidden, mcap.name)
        # a refused change names the key, never the value
        r = c.http.patch("/api/params", json={"mavlink": {"signing_key": key + "!"}})
        _assert_absent(r.content, hidden, "a refused PATCH")
    # every logger of the console's process but the test's own clients, which log what they send
    clients = ("websockets.client", "httpx", "httpcore")
    lines = [r.getMessage() for r in caplog.records if not r.name.startswith(clients)]
    assert len(lines) > 20
    _assert_absent("\n".join(lines).encode(), hidden, "the log")


def test_a_secrets_refusal_and_app_config_name_the_key_not_the_value(tmp_path):
    with pytest.raises(ParamError) as exc:
        load_config(overrides=["mavlink.signing_key=" + "s" * 10_000])  # too long: refused
    assert "s" * 20 not in str(exc.value) and "mavlink.signing_key" in str(exc.value)
    with pytest.raises(ParamError, match="mask"):  # a view's "***" fed back is no key
        load_config(overrides=['mavlink.signing_key="***"'])
    key = secrets.token_hex(32)
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[mavlink]\nsigning_key = "{key}"\n')
    cfg.chmod(0o600)
    done = subprocess.run([sys.executable, "-m", "app", "config", "--config", str(cfg)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and key not in done.stdout + done.stderr and 'signing_key = "***"' in done.stdout


@pytest.mark.slow
def test_the_headless_report_and_its_output_hold_no_secret(tmp_path):
    key = secrets.token_hex(32)
    key_file = tmp_path / "signing.key"
    key_file.write_text(key + "\n")
    key_file.chmod(0o600)
    out = tmp_path / "report.json"
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    done = subprocess.run([sys.executable, "-m", "app", "mission", "--scenario", "localization_single",
                           "--set", "mission.explore=false", "--set", f"mavlink.signing_key={key}",
                           "--report", str(out)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    report = out.read_text()
    assert json.loads(report)["config"]["mavlink"]["signing_key"] == "***"
    _assert_absent((report + done.stdout + done.stderr).encode(), [key], "the headless run")
    # the key on the command line works, and says where it belongs instead
    assert "readable by every user" in done.stderr and "signing_key_file" in done.stderr
