"""The service core's errors (api/core/errors.py: facts, no HTTP) and the one handler that answers them
as problem+json (api/http/errors.py): each kind its status, its field and its headers."""

from __future__ import annotations

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from api.core.errors import (
    BrokerUnavailableError,
    InvalidRequestError,
    ServiceError,
    StoreUnavailableError,
    UnauthorizedError,
)
from api.http.errors import PROBLEM_JSON, STATUS_OF, as_api_error, install_error_handlers


class _Unmapped(ServiceError):
    """A kind the handler has no status for."""


CASES: list[tuple[ServiceError, int, dict[str, str], dict[str, str]]] = [
    (InvalidRequestError("unknown body 'x'", "one of: default"), 422, {}, {}),
    (
        InvalidRequestError("webhook_url has no host", "a public http(s) URL", field="webhook_url"),
        422,
        {"field": "webhook_url"},
        {},
    ),
    (
        UnauthorizedError("the API key is not valid", "a key", reason="invalid_token"),
        401,
        {},
        {"www-authenticate": 'Bearer realm="fite", error="invalid_token"'},
    ),
    (UnauthorizedError("no Authorization header", "a key"), 401, {}, {"www-authenticate": 'Bearer realm="fite"'}),
    (BrokerUnavailableError(ConnectionError("refused")), 503, {}, {"retry-after": "5"}),
    (StoreUnavailableError("directory /x", OSError("gone")), 503, {}, {"retry-after": "5"}),
    (_Unmapped("a kind nobody mapped"), 500, {}, {}),
]


@pytest.fixture(scope="module")
def client() -> TestClient:
    app = FastAPI()
    install_error_handlers(app)

    @app.get("/raise/{index}")
    def _raise(index: int) -> None:
        raise CASES[index][0]

    return TestClient(app)


@pytest.mark.parametrize("index", range(len(CASES)), ids=[type(c[0]).__name__ for c in CASES])
def test_each_service_error_answers_its_problem(client: TestClient, index: int) -> None:
    err, status, extra, headers = CASES[index]
    r = client.get(f"/raise/{index}")
    assert r.status_code == status
    assert r.headers["content-type"] == PROBLEM_JSON
    body = r.json()
    assert body["status"] == status and body["detail"] == err.detail and body["instance"] == f"/raise/{index}"
    assert body.get("accepted") == err.accepted
    assert {k: body[k] for k in extra} == extra and ("field" in body) == bool(extra)
    for name, value in headers.items():
        assert r.headers[name] == value
    if status != 401:
        assert "www-authenticate" not in r.headers
    if status != 503:
        assert "retry-after" not in r.headers


def test_a_subclass_takes_the_status_of_its_nearest_mapped_class() -> None:
    class _Narrower(InvalidRequestError):
        pass

    assert _Narrower not in STATUS_OF and as_api_error(_Narrower("x")).status == 422
    assert StoreUnavailableError not in STATUS_OF and as_api_error(StoreUnavailableError("s3", OSError())).status == 503
    assert as_api_error(_Unmapped("x")).status == 500


def test_service_errors_carry_facts_not_statuses() -> None:
    err = StoreUnavailableError("S3 bucket s3://b/", TimeoutError("slow"))
    assert str(err) == err.detail == "the artefact store (S3 bucket s3://b/) is unreachable (TimeoutError: slow)"
    assert err.retry_after_s == 5
    assert not hasattr(err, "status") and not hasattr(err, "headers")
