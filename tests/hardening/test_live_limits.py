"""The limits on the real service: the rate limit shared by two uvicorn processes (as `fite serve`
runs them), and a job time limit reached by a real template job in a real worker."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from api.serve import api_args, wait_until_ok
from tests.e2e.conftest import skinning_field  # noqa: F401 (a fixture)
from tests.e2e.stack import ServiceStack, seed_skinning_field
from tests.hardening.live import make_key, wait_job
from tests.service_fixtures import TEST_E2E_REDIS_URL, _fresh_db, flushed_redis

pytestmark = pytest.mark.slow

RATE = 20


@pytest.fixture
def sqlite_url(tmp_path: Path) -> Iterator[str]:
    yield from _fresh_db("sqlite", tmp_path)


@pytest.fixture
def e2e_redis() -> Iterator[str]:
    yield from flushed_redis(TEST_E2E_REDIS_URL)


@pytest.fixture
def stack(tmp_path: Path, sqlite_url: str, e2e_redis: str) -> Iterator[ServiceStack]:
    s = ServiceStack(
        tmp_path / "data",
        sqlite_url,
        e2e_redis,
        env_extra={"FITE_RATE_LIMIT_PER_MIN": str(RATE), "FITE_TIME_LIMIT_TEMPLATE_S": "1", "FITE_AUTH_MODE": "keys"},
    )
    try:
        yield s
    finally:
        s.stop()


def test_two_api_processes_share_the_rate_limit(stack: ServiceStack, sqlite_url: str):
    headers = {"Authorization": f"Bearer {make_key(sqlite_url)}"}
    stack.api = stack._spawn("api", api_args("127.0.0.1", stack.port, workers=2))
    wait_until_ok(stack.url + "/healthz", [("api", stack.api)], timeout_s=60, poll_s=0.2)
    if time.time() % 60 > 45:  # all requests in one minute's window (they take well under a second)
        time.sleep(61 - time.time() % 60)
    codes = []
    for _ in range(3 * RATE):  # a new connection each: the two processes share them out
        r = httpx.get(stack.url + "/v1/bodies", headers=headers, timeout=10)
        codes.append(r.status_code)
        if r.status_code == 429:
            assert r.headers["content-type"].startswith("application/problem+json")
            assert 1 <= int(r.headers["retry-after"]) <= 60
    assert codes[:RATE] == [200] * RATE and set(codes[RATE:]) == {429}, codes  # one count, not one per process
    assert all(httpx.get(stack.url + "/healthz", timeout=10).status_code == 200 for _ in range(RATE))


def test_a_template_job_over_its_time_limit_fails_naming_the_setting(
    stack: ServiceStack,
    sqlite_url,
    synth_root,
    skinning_field,  # noqa: F811
):
    headers = {"Authorization": f"Bearer {make_key(sqlite_url)}"}
    stack.env_extra["FITE_RATE_LIMIT_PER_MIN"] = "0"
    stack.start_api()
    stack.start_worker("train")
    with httpx.Client(base_url=stack.url, headers=headers, timeout=60) as c:
        subject = c.post("/v1/subjects", json={"name": "t", "body": "default"}).raise_for_status().json()
        seed_skinning_field(stack, subject["id"], skinning_field)  # the job's time goes to its training
        outfit = c.post(f"/v1/subjects/{subject['id']}/outfits", json={"name": "skirt"}).raise_for_status().json()
        for path in sorted((synth_root / "skirt" / "train").glob("*.npz"))[:2]:
            with open(path, "rb") as f:
                c.post(f"/v1/outfits/{outfit['id']}/scans", files={"file": (path.name, f)}).raise_for_status()
        # the tiny preset's 150 training steps take well over 1 s
        job = c.post(f"/v1/outfits/{outfit['id']}/template-jobs", json={"preset": "tiny"}).raise_for_status().json()
        done = wait_job(c, job["id"], timeout_s=300)
    assert done["state"] == "failed", done
    assert done["error"]["what"] == "the job ran over its time limit (1 s)", done["error"]
    assert "FITE_TIME_LIMIT_TEMPLATE_S" in done["error"]["why"], done["error"]
