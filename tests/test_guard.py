"""The request guard's rules on their own: which Host and Origin headers pass (app/web/guard.py)."""

import pytest

from app.config import ServerConfig
from app.web.guard import OriginPolicy, host_name, is_json


@pytest.mark.parametrize("header, name", [("127.0.0.1:8000", "127.0.0.1"), ("[::1]:8000", "::1"), ("::1", "::1"),
                                          ("Example.org:80", "example.org"), ("localhost", "localhost")])
def test_host_name(header, name):
    assert host_name(header) == name


def test_hosts_ip_literals_localhost_and_configured_names_only():
    p = OriginPolicy.from_config(ServerConfig(allowed_hosts="ops.example.org, robots.lan"))
    for ok in ("127.0.0.1:8000", "10.0.0.5:8000", "[::1]:8000", "localhost:8000", "ops.example.org", "ROBOTS.lan:8000"):
        assert p.host_ok(ok), ok
    for bad in (None, "", "evil.example:8000", "127.0.0.1.evil.example", "localhost.evil.example"):
        assert not p.host_ok(bad), bad


def test_origins_own_or_configured_and_programs_without_one():
    p = OriginPolicy.from_config(ServerConfig(allowed_origins="https://ops.example.org/"))
    assert p.refusal("127.0.0.1:8000", None) is None  # curl, a script
    assert p.refusal("127.0.0.1:8000", "http://127.0.0.1:8000") is None
    assert p.refusal("127.0.0.1:8000", "https://ops.example.org") is None
    for bad in ("http://127.0.0.1:8001", "http://localhost:8000", "null", "https://ops.example.org.evil"):
        why, status = p.refusal("127.0.0.1:8000", bad)
        assert status == 403 and "Origin" in why
    assert p.refusal("evil.example:8000", "http://evil.example:8000")[1] == 400  # DNS rebinding


def test_json_content_types():
    assert is_json("application/json") and is_json("application/json; charset=utf-8")
    assert not is_json(None) and not is_json("text/plain") and not is_json("application/x-www-form-urlencoded")
