"""Request limits in-process (api/http/limits.py): the size of a non-upload body (413 before it is read),
the rate per client counted in Redis (429 with Retry-After, shared by every app on that Redis), the
exempt health routes, and the fail-open behaviour when Redis is down."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from api.core.db.models import Subject
from api.http import limits
from api.http.app import create_app

PROBLEM = "application/problem+json"


@pytest.fixture
def frozen_clock(monkeypatch) -> list[float]:
    """The rate windows' clock, fixed 10 s into a minute (so no test straddles a window)."""
    now = [1_800_000_010.0]
    monkeypatch.setattr(limits, "clock", lambda: now[0])
    return now


# The rate counter fails open when Redis is slower than the broker timeout (0.8 s by default); on a
# loaded test machine a read took longer once and let requests through. These tests count requests,
# so they give Redis time (the fail-open path has its own test).
COUNTING_BROKER_TIMEOUT_S = 10.0


def make_client(make_services, **overrides) -> TestClient:
    overrides.setdefault("broker_timeout_s", COUNTING_BROKER_TIMEOUT_S)
    services = make_services(auth_mode="open", **overrides)
    return TestClient(create_app(services=services), raise_server_exceptions=False)


@pytest.fixture
def small(make_services, frozen_clock) -> Iterator[TestClient]:
    with make_client(make_services, json_limit_kb=1, rate_limit_per_min=1000) as c:
        yield c


def subject_rows(client: TestClient) -> int:
    with client.app.state.services.db.session() as s:
        return s.query(Subject).count()


def assert_problem(r, status: int, *words: str) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body = r.json()
    assert body["status"] == status and body["detail"] and body.get("accepted")
    for w in words:
        assert w in body["detail"] + " " + body["accepted"], body
    return body


def test_a_json_body_over_the_limit_is_refused_413_from_its_content_length(small):
    big = json.dumps({"name": "x" * 2000, "body": "default"})
    r = small.post("/v1/subjects", content=big, headers={"content-type": "application/json"})
    assert_problem(r, 413, "1024 bytes", "FITE_JSON_LIMIT_KB")
    assert subject_rows(small) == 0
    ok = small.post("/v1/subjects", json={"name": "fine", "body": "default"})
    assert ok.status_code == 201, ok.text


def test_a_chunked_body_is_counted_while_it_is_read(small):
    def chunks():
        yield b'{"name": "'
        for _ in range(100):
            yield b"y" * 100  # 10 KB, no Content-Length
        yield b'", "body": "default"}'

    r = small.post("/v1/subjects", content=chunks(), headers={"content-type": "application/json"})
    assert_problem(r, 413, "over the limit of 1024 bytes")
    assert subject_rows(small) == 0


def test_the_json_limit_does_not_apply_to_uploads_which_keep_the_upload_limit(make_services, frozen_clock):
    with make_client(make_services, json_limit_kb=1, upload_limit_mb=0.01) as c:
        subject = c.post("/v1/subjects", json={"name": "s", "body": "default"}).json()
        outfit = c.post(f"/v1/subjects/{subject['id']}/outfits", json={"name": "o"}).json()
        url = f"/v1/outfits/{outfit['id']}/scans"
        r = c.post(url, files={"file": ("a.npz", b"not a zip" * 500, "application/octet-stream")})  # 4.5 KB
        assert r.status_code == 422, r.text  # read whole and refused for what it is, not for its size
        r = c.post(url, files={"file": ("a.npz", b"0" * 20_000, "application/octet-stream")})
        assert_problem(r, 413, "10485 bytes")


def test_a_client_over_its_rate_gets_429_with_retry_after_and_health_stays_exempt(make_services, frozen_clock):
    with make_client(make_services, rate_limit_per_min=5) as c:
        for _ in range(5):
            assert c.get("/v1/subjects").status_code == 200
        r = c.get("/v1/subjects")
        body = assert_problem(r, 429, "more than 5 requests", "FITE_RATE_LIMIT_PER_MIN")
        assert r.headers["retry-after"] == "50" and "address" in body["detail"]
        for _ in range(10):
            assert c.get("/healthz").status_code == 200
        assert c.get("/readyz").status_code == 200
        frozen_clock[0] += 50  # the next minute: a fresh window
        assert c.get("/v1/subjects").status_code == 200


def test_keys_have_their_own_counters_but_made_up_keys_cannot_escape_the_ip_limit(make_services, frozen_clock):
    with make_client(make_services, rate_limit_per_min=3) as c:
        for _ in range(3):
            assert c.get("/v1/bodies", headers={"Authorization": "Bearer aaa"}).status_code == 200
        r = c.get("/v1/bodies", headers={"Authorization": "Bearer aaa"})
        assert "this API key" in assert_problem(r, 429)["detail"]
        assert c.get("/v1/bodies", headers={"Authorization": "Bearer bbb"}).status_code == 200
        codes = [c.get("/v1/bodies", headers={"Authorization": f"Bearer k{i}"}).status_code for i in range(40)]
        # the IP's counter (10 x 3 = 30) stops the rotation of keys: 5 requests so far, so 25 more pass
        assert codes.count(200) == 25 and set(codes[25:]) == {429}
        keys = [k.decode() for k in c.app.state.services._redis.keys(limits.KEY_PREFIX + "*")]
        assert not any("aaa" in k or "bbb" in k for k in keys)  # counters are named by the key's hash


def test_two_api_processes_share_one_count(make_services, frozen_clock):
    with make_client(make_services, rate_limit_per_min=4) as a, make_client(make_services, rate_limit_per_min=4) as b:
        assert [a.get("/v1/bodies").status_code, b.get("/v1/bodies").status_code] == [200, 200]
        assert [a.get("/v1/bodies").status_code, b.get("/v1/bodies").status_code] == [200, 200]
        assert a.get("/v1/bodies").status_code == 429 and b.get("/v1/bodies").status_code == 429


def test_the_rate_limit_fails_open_with_a_log_line_when_redis_is_down(make_services, frozen_clock, caplog):
    caplog.set_level(logging.WARNING, logger="api.http.limits")
    with make_client(make_services, rate_limit_per_min=2, redis_url="redis://127.0.0.1:9/0") as c:
        codes = [c.get("/v1/bodies").status_code for _ in range(6)]
        assert codes == [200] * 6
        assert c.get("/readyz").status_code == 503  # the outage shows where it should
    lines = [r.getMessage() for r in caplog.records if r.name == "api.http.limits"]
    assert len(lines) == 1 and "Redis is unreachable" in lines[0] and "requests pass" in lines[0]


def test_zero_turns_the_rate_limit_off(make_services, frozen_clock):
    with make_client(make_services, rate_limit_per_min=0) as c:
        assert all(c.get("/v1/bodies").status_code == 200 for _ in range(30))


def test_the_limits_answers_are_in_the_openapi_description(make_services):
    with make_client(make_services) as c:
        paths = c.get("/openapi.json").json()["paths"]
    assert "429" in paths["/v1/subjects"]["get"]["responses"]
    assert "Retry-After" in paths["/v1/subjects"]["get"]["responses"]["429"]["headers"]
    assert {"400", "413", "429"} <= set(paths["/v1/subjects"]["post"]["responses"])
    assert "429" not in paths["/healthz"]["get"]["responses"] and "429" not in paths["/readyz"]["get"]["responses"]
    uploads = {p for p, ops in paths.items() for op in ops.values() if "multipart/form-data" in str(op)}
    assert uploads >= {"/v1/outfits/{outfit_id}/scans", "/v1/avatars/{avatar_id}/animations/upload"}


def test_nul_characters_are_refused_at_the_door(small):
    r = small.post("/v1/subjects", json={"name": "a\x00b", "body": "default"})
    assert_problem(r, 422, "NUL character", "U+0000")
    assert subject_rows(small) == 0
    assert_problem(small.get("/v1/subjects/sub_%00x"), 422, "URL holds a NUL")
    assert_problem(small.get("/v1/subjects?limit=5&x=%00"), 422, "URL holds a NUL")
    ok = small.post("/v1/subjects", json={"name": "a\\u0000b", "body": "default"})  # a backslash, then u0000
    assert ok.status_code == 201 and ok.json()["name"] == "a\\u0000b", ok.text
    outfit = small.post(f"/v1/subjects/{ok.json()['id']}/outfits", json={"name": "o"}).json()
    r = small.post(f"/v1/outfits/{outfit['id']}/scans", files={"file": ("s.npz", b"x")}, data={"split": "tr\x00ain"})
    assert_problem(r, 422, "holds a NUL character")
