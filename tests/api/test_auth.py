"""API keys: the 401 answers (no key, another scheme, a malformed, unknown or revoked key), hashed
storage (the database never holds a key), the routes that need no key, open mode, the OpenAPI
security scheme, and the ``fite tenants`` / ``fite keys`` commands (and ``fite serve --auth``)."""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.routing import iter_route_contexts
from fastapi.testclient import TestClient
from sqlalchemy import inspect, select, text
from typer.testing import CliRunner

from api.core.auth import create_key, create_tenant, revoke_key
from api.core.db.models import ApiKey, Subject, Tenant
from api.core.services import Services
from api.http.app import create_app
from tests.api.routes_support import assert_problem

BOTH_DATABASES = pytest.mark.parametrize("db_url", ["sqlite", "postgresql"], indirect=True)
# the routes that answer without a key: probes, Prometheus, the viewer's static page and the docs
UNAUTHENTICATED = ("/healthz", "/readyz", "/metrics", "/viewer", "/openapi.json", "/docs", "/redoc")


@pytest.fixture
def anon(services: Services) -> Iterator[TestClient]:
    """A client of the keys-mode app that sends no key."""
    with TestClient(create_app(services=services), raise_server_exceptions=False) as c:
        yield c


def new_key(services: Services, tenant: str = "local", name: str = "") -> str:
    with services.db.session() as s:
        return create_key(s, tenant, name).key


def assert_401(r: Any, *needles: str, error: str | None = None) -> dict[str, Any]:
    body = assert_problem(r, 401, *needles)
    assert "Authorization: Bearer" in body["accepted"] and "fite keys create" in body["accepted"]
    challenge = r.headers["www-authenticate"]
    assert challenge.startswith("Bearer"), challenge
    if error is not None:
        assert f'error="{error}"' in challenge, challenge
    return body


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


# ---- 401 ----------------------------------------------------------------------------------------


@BOTH_DATABASES
def test_a_valid_key_is_accepted_and_acts_as_its_tenant(anon: TestClient, services: Services) -> None:
    with services.db.session() as s:
        acme = create_tenant(s, "acme").tenant
    key = new_key(services, "acme")
    r = anon.post("/v1/subjects", json={"name": "alice"}, headers=bearer(key))
    assert r.status_code == 201, r.text
    with services.db.session() as s:
        assert s.get(Subject, r.json()["id"]).tenant_id == acme.id
    assert anon.get("/v1/subjects", headers={"authorization": f"bearer  {key} "}).json()["total"] == 1


def test_no_key_answers_401(anon: TestClient, services: Services) -> None:
    assert_401(anon.get("/v1/subjects"), "no authorization header")
    assert_401(anon.post("/v1/subjects", json={"name": "a"}), "api key")
    with services.db.session() as s:
        assert s.scalar(select(Subject).limit(1)) is None


@pytest.mark.parametrize(
    ("header", "needle", "error"),
    [
        ("Basic dXNlcjpwYXNz", "scheme is 'Basic'", "invalid_request"),
        ("Bearer", "no key after 'Bearer'", "invalid_request"),
        ("Bearer not-a-fite-key", "not one this service makes", "invalid_token"),
        ("Bearer fite_0123456789abcdef_" + "A" * 43, "not valid", "invalid_token"),
    ],
)
def test_a_bad_authorization_header_answers_401(anon: TestClient, header: str, needle: str, error: str) -> None:
    assert_401(anon.get("/v1/subjects", headers={"Authorization": header}), needle, error=error)


def test_a_key_with_a_wrong_secret_answers_401(anon: TestClient, services: Services) -> None:
    key = new_key(services)
    forged = key[:-4] + ("AAAA" if not key.endswith("AAAA") else "BBBB")
    assert_401(anon.get("/v1/subjects", headers=bearer(forged)), "not valid", error="invalid_token")
    assert anon.get("/v1/subjects", headers=bearer(key)).status_code == 200


@BOTH_DATABASES
def test_a_revoked_key_answers_401(anon: TestClient, services: Services) -> None:
    key = new_key(services, name="ci")
    kept = new_key(services, name="other")
    assert anon.get("/v1/subjects", headers=bearer(key)).status_code == 200
    with services.db.session() as s:
        key_id = s.scalars(select(ApiKey.id).where(ApiKey.name == "ci")).one()
        revoke_key(s, key_id)
    assert_401(anon.get("/v1/subjects", headers=bearer(key)), f"{key_id} was revoked", error="invalid_token")
    assert anon.get("/v1/subjects", headers=bearer(kept)).status_code == 200


def app_routes(app: Any) -> list[tuple[str, str, list[str]]]:
    """(method, path, path parameter names) of every route of the app, included routers flattened."""
    out = []
    for ctx in iter_route_contexts(app.routes):
        for method in sorted((getattr(ctx, "methods", None) or set()) - {"HEAD", "OPTIONS"}):
            out.append((method, ctx.path, re.findall(r"{(\w+)(?::\w+)?}", ctx.path)))
    return out


def test_every_v1_route_needs_a_key_and_only_the_allow_list_does_not(anon: TestClient) -> None:
    """Built from the app's routes: a new route is either under /v1 (and then needs a key) or in the
    allow-list above."""
    checked = 0
    for method, path, params in app_routes(anon.app):
        if path.startswith("/v1/"):
            url = path.format(**{p: "x_1" for p in params})
            assert_401(anon.request(method, url), "")
            checked += 1
        else:
            assert any(path == p or path.startswith(p + "/") for p in UNAUTHENTICATED), (
                f"{method} {path} answers without an API key: put it under /v1 (tenant_router) or in the allow-list"
            )
    assert checked >= 36
    for path in ("/healthz", "/metrics"):
        assert anon.get(path).status_code == 200, path


def test_the_openapi_declares_the_bearer_scheme_on_every_v1_operation(anon: TestClient) -> None:
    spec = anon.get("/openapi.json").json()
    (name, scheme), *_ = spec["components"]["securitySchemes"].items()
    assert scheme["type"] == "http" and scheme["scheme"] == "bearer"
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            if path.startswith("/v1/"):
                assert {name: []} in op.get("security", []), (method, path)
                assert "401" in op["responses"], (method, path)
            else:
                assert not op.get("security"), (method, path)
    v1 = {path for _, path, _ in app_routes(anon.app) if path.startswith("/v1/")}
    assert v1 == {p for p in spec["paths"] if p.startswith("/v1/")}


# ---- storage of keys ----------------------------------------------------------------------------


@BOTH_DATABASES
def test_the_database_holds_only_the_hash_of_a_key(services: Services) -> None:
    with services.db.session() as s:
        made = create_key(s, "local", "laptop")
    secret = made.key[len("fite_") + 16 + 1 :]  # fite_<16 hex>_<secret>
    assert made.key.startswith("fite_") and len(secret) >= 43  # 32 random bytes, urlsafe base64
    with services.db.session() as s:
        row = s.get(ApiKey, made.id)
        assert row.key_sha256 == hashlib.sha256(made.key.encode()).hexdigest()
        # every text value of every table: neither the key nor its secret part is anywhere
        for table in inspect(s.get_bind()).get_table_names():
            for values in s.execute(text(f"SELECT * FROM {table}")).all():
                for value in values:
                    assert secret not in str(value), (table, values)
    with services.db.session() as s:
        other = create_key(s, "local")
    assert other.key != made.key and other.id != made.id


# ---- open mode ----------------------------------------------------------------------------------


def test_open_mode_needs_no_key_and_acts_as_the_local_tenant(make_services) -> None:
    services = make_services(auth_mode="open")
    with services.db.transaction() as s:  # made on demand when gone
        s.delete(s.get(Tenant, "local"))
    with TestClient(create_app(services=services), raise_server_exceptions=False) as c:
        r = c.post("/v1/subjects", json={"name": "alice"})
        assert r.status_code == 201, r.text
        assert c.get("/v1/subjects", headers=bearer("fite_0123456789abcdef_" + "A" * 43)).json()["total"] == 1
    with services.db.session() as s:
        assert s.get(Subject, r.json()["id"]).tenant_id == "local"


def test_settings_default_to_keys_mode() -> None:
    from api.core.settings import Settings

    assert Settings().auth_mode == "keys"
    assert Settings(auth_mode="open").auth_mode == "open"


# ---- the CLI ------------------------------------------------------------------------------------


@pytest.fixture
def fite(db_url: str, tmp_path) -> Any:
    """``fite ARGS...`` in-process on the test database: (exit code, stdout, stderr)."""
    from api.cli import app

    runner = CliRunner()

    def run(*args: str) -> tuple[int, str, str]:
        env = {"DATABASE_URL": db_url, "FITE_DATA_DIR": str(tmp_path / "cli-data")}
        r = runner.invoke(app, list(args), env=env)
        return r.exit_code, r.stdout, r.stderr

    return run


@BOTH_DATABASES
def test_cli_tenants_and_keys(fite, anon: TestClient, services: Services) -> None:
    code, out, _ = fite("tenants", "create", "acme", "--max-training-jobs", "3")
    assert code == 0, out
    tenant_id = out.split()[1]
    assert tenant_id.startswith("ten_") and "max training jobs: 3" in out and "whsec_" in out
    code, out, err = fite("keys", "create", "--tenant", "acme", "--name", "ci")
    assert code == 0, err
    key = out.strip()
    assert key.startswith("fite_") and "shown once" in err
    r = anon.post("/v1/subjects", json={"name": "a"}, headers=bearer(key))
    assert r.status_code == 201, r.text

    code, out, _ = fite("tenants", "list")
    assert code == 0
    (line,) = [x for x in out.splitlines() if x.startswith(tenant_id)]
    assert line.split()[1:] == ["acme", "3", "1"]
    assert any(x.split()[:2] == ["local", "local"] for x in out.splitlines())

    code, out, _ = fite("keys", "list", "--tenant", "acme")
    (row,) = out.splitlines()[1:]
    key_id = row.split()[0]
    assert key_id.startswith("key_") and key not in out and row.split()[-1] == "-"
    code, out, _ = fite("keys", "revoke", key_id)
    assert code == 0 and "revoked" in out
    assert_401(anon.get("/v1/subjects", headers=bearer(key)), "revoked")
    assert fite("keys", "list")[1].splitlines()[1].split()[0] == key_id

    code, out, _ = fite("tenants", "set-limit", "acme", "--max-training-jobs", "1")
    assert code == 0 and "max training jobs 1" in out
    code, secret, _ = fite("tenants", "rotate-webhook-secret", tenant_id)
    assert code == 0
    with services.db.session() as s:
        assert s.get(Tenant, tenant_id).webhook_secret == secret.strip()
        assert s.get(Tenant, tenant_id).max_training_jobs == 1


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("tenants", "create", "bad name"), "tenant name 'bad name'"),
        (("tenants", "create", "local"), "exists already"),
        (("tenants", "create", "x", "--max-training-jobs", "0"), "at least 1"),
        (("keys", "create", "--tenant", "nobody"), "no tenant 'nobody'"),
        (("keys", "revoke", "key_0000"), "no API key 'key_0000'"),
        (("keys", "list", "--tenant", "nobody"), "no tenant 'nobody'"),
        (("tenants", "rotate-webhook-secret", "nobody"), "no tenant"),
    ],
)
def test_cli_refusals_exit_2_with_one_line(fite, args: tuple[str, ...], needle: str) -> None:
    code, out, err = fite(*args)
    assert code == 2, (out, err)
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and needle in lines[0] and "accepted" in lines[0], err
    assert "Traceback" not in out + err


def test_cli_refuses_a_bad_database_url(tmp_path) -> None:
    from api.cli import app

    r = CliRunner().invoke(app, ["tenants", "list"], env={"DATABASE_URL": "mysql://x/y"})
    assert r.exit_code == 2 and "DATABASE_URL" in r.stderr and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(("flag", "mode"), [((), "open"), (("--auth", "keys"), "keys"), (("--auth", "open"), "open")])
def test_fite_serve_says_its_auth_mode(monkeypatch, tmp_path, flag: tuple[str, ...], mode: str) -> None:
    """``fite serve`` defaults to open mode and says so; --auth keys passes keys mode to its children."""
    from api import serve
    from api.cli import app

    started: list[Any] = []

    class FakeStack:
        url = "http://127.0.0.1:1"

    def fake_start(settings, config):
        started.append(settings)
        return FakeStack()

    monkeypatch.setattr(serve, "start", fake_start)
    monkeypatch.setattr(serve, "serve_forever", lambda stack: 0)
    r = CliRunner().invoke(app, ["serve", "--data-dir", str(tmp_path), *flag], env={"FITE_AUTH_MODE": ""})
    assert r.exit_code == 0, r.output
    assert started[0].auth_mode == mode
    if mode == "open":
        assert "auth: open mode, no API keys: for local use only; --auth keys requires keys" in r.stdout
    else:
        assert "auth: keys mode" in r.stdout


def test_cli_migrates_a_new_database_first(tmp_path) -> None:
    from api.cli import app

    r = CliRunner().invoke(
        app,
        ["tenants", "list", "--data-dir", str(tmp_path / "new")],
        env={"DATABASE_URL": None, "FITE_DATABASE_URL": None},
    )
    assert r.exit_code == 0, r.output
    assert (tmp_path / "new" / "fite.db").is_file()
    assert [line.split()[:2] for line in r.stdout.splitlines()[1:]] == [["local", "local"]]


def test_head_on_a_download_needs_a_key_too(anon: TestClient) -> None:
    r = anon.head("/v1/artefacts/art_x/content")
    assert r.status_code == 401 and "bearer" in r.headers["www-authenticate"].lower()
