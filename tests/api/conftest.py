"""API tests: the app in-process (httpx against ASGI), a real database and the machine's Redis.

No worker runs here: job-creating routes are checked up to the queue (the task message is in
Redis); running jobs is the end-to-end tests' part. The ``client`` runs in keys mode with a real API
key of the tenant ``local`` (tests/api/test_auth.py and test_tenancy.py test the keys themselves).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from api.http.app import create_app
from tests.service_fixtures import auth_headers, db_url, make_services, redis_url, synth_root  # noqa: F401


@pytest.fixture
def services(make_services):  # noqa: F811
    return make_services(auth_mode="keys")


@pytest.fixture
def client(services) -> Iterator[TestClient]:
    app = create_app(services=services)
    with TestClient(app, raise_server_exceptions=False, headers=auth_headers(services)) as c:
        yield c
