"""The Host header check (api/http/hosts.py) and ``fite serve``'s refusal of open mode on a network address."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from api.core.settings import Settings
from api.http.app import create_app
from api.http.hosts import host_name, is_trusted, trusted_hosts
from tests.api.routes_support import assert_problem


def test_host_names_and_patterns() -> None:
    assert host_name("LocalHost:8000") == "localhost"
    assert host_name("[::1]:8000") == "::1"
    assert host_name("127.0.0.1") == "127.0.0.1"
    assert is_trusted("api.example.com", ("*.example.com",)) and is_trusted("example.com", ("*.example.com",))
    assert not is_trusted("evil-example.com", ("*.example.com",))
    assert not is_trusted("", ("localhost",))
    assert trusted_hosts(Settings(auth_mode="open")) == ("localhost", "127.0.0.1", "::1")
    assert trusted_hosts(Settings(auth_mode="keys")) is None
    assert trusted_hosts(Settings(auth_mode="keys", trusted_hosts="api.example.com, Admin.Example.com.")) == (
        "api.example.com",
        "admin.example.com",
    )
    assert trusted_hosts(Settings(auth_mode="open", trusted_hosts="*")) is None


def test_open_mode_answers_loopback_names_only(make_services) -> None:
    """DNS rebinding: a page's own host name in Host (its name re-pointed to 127.0.0.1) answers 400."""
    services = make_services(auth_mode="open", trusted_hosts=[])  # the default of open mode
    with TestClient(create_app(services=services), base_url="http://localhost:8000") as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/v1/subjects").status_code == 200
        for host in ("127.0.0.1:8000", "[::1]:8000", "LOCALHOST"):
            assert c.get("/v1/subjects", headers={"Host": host}).status_code == 200, host
        for host in ("attacker.example:8000", "127.0.0.1.nip.io", "localhost.attacker.example"):
            body = assert_problem(c.get("/v1/subjects", headers={"Host": host}), 400, "is not a host of this service")
            assert "localhost" in body["accepted"] and "FITE_TRUSTED_HOSTS" in body["accepted"]
        r = c.post("/v1/subjects", json={"name": "x"}, headers={"Host": "attacker.example"})
        assert r.status_code == 400
        assert c.get("/v1/subjects").json()["items"] == []  # nothing was made


def test_keys_mode_checks_the_configured_hosts(make_services) -> None:
    services = make_services(auth_mode="keys", trusted_hosts=["fite.example.com"])
    with TestClient(create_app(services=services), base_url="http://fite.example.com") as c:
        assert c.get("/healthz").status_code == 200
        assert_problem(c.get("/healthz", headers={"Host": "other.example.com"}), 400, "'other.example.com'")
    anyhost = make_services(auth_mode="keys", trusted_hosts=[])
    with TestClient(create_app(services=anyhost), base_url="http://whatever.example") as c:
        assert c.get("/healthz").status_code == 200


def _serve(monkeypatch, tmp_path, *args: str) -> Any:
    from api import serve
    from api.cli import app

    started: list[Any] = []

    class FakeStack:
        url = "http://0.0.0.0:1"

    monkeypatch.setattr(serve, "start", lambda settings, config: started.append(settings) or FakeStack())
    monkeypatch.setattr(serve, "serve_forever", lambda stack: 0)
    result = CliRunner().invoke(app, ["serve", "--data-dir", str(tmp_path), *args], env={"FITE_AUTH_MODE": ""})
    return result, started


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.1.20", "myhost.lan"])
def test_fite_serve_refuses_open_mode_on_a_network_address(monkeypatch, tmp_path, host: str) -> None:
    result, started = _serve(monkeypatch, tmp_path, "--auth", "open", "--host", host)
    assert result.exit_code == 2 and not started
    assert f"open mode (no API keys) on --host {host}" in result.stderr and "--allow-open-network" in result.stderr
    assert "Traceback" not in result.output


def test_fite_serve_open_network_needs_the_flag_and_keys_mode_does_not(monkeypatch, tmp_path) -> None:
    result, started = _serve(monkeypatch, tmp_path, "--auth", "open", "--host", "0.0.0.0", "--allow-open-network")
    assert result.exit_code == 0 and started[0].auth_mode == "open"
    result, started = _serve(monkeypatch, tmp_path, "--auth", "keys", "--host", "0.0.0.0")
    assert result.exit_code == 0 and started[0].auth_mode == "keys"
    for host in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        result, started = _serve(monkeypatch, tmp_path, "--host", host)
        assert result.exit_code == 0 and started[0].auth_mode == "open", host
