"""API tests: the app in-process (httpx against ASGI), a real database and the machine's Redis.

No worker runs here: job-creating routes are checked up to the queue (the task message is in
Redis); running jobs is the end-to-end tests' part.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from api.main import create_app
from tests.service_fixtures import db_url, make_services, redis_url, synth_root  # noqa: F401


@pytest.fixture
def services(make_services):  # noqa: F811
    return make_services()


@pytest.fixture
def client(services) -> Iterator[TestClient]:
    with TestClient(create_app(services=services), raise_server_exceptions=False) as c:
        yield c
