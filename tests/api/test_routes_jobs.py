"""Job-creating routes (template, avatar, fit-scan) up to the queue, idempotency keys, the job list,
job reads, cancellation, the event stream and the webhook of a cancelled job. No worker runs: a
created job stays ``queued`` and its task message waits in Redis."""

from __future__ import annotations

import json
import queue
import threading
from datetime import datetime
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from api.core.db.models import Avatar, Job, JobState
from api.core.services import Services
from api.core.webhooks import SIGNATURE_HEADER, verify
from api.http.routes import jobs as jobs_routes
from tests.api.routes_support import (  # noqa: F401
    add_avatar,
    add_scan_rows,
    add_template,
    assert_nothing_kept,
    assert_problem,
    count,
    outfit_fixture,
    queued,
    snapshot,
    subject_fixture,
    train_paths_fixture,
    zip_bytes,
)

BOTH_DATABASES = pytest.mark.parametrize("db_url", ["sqlite", "postgresql"], indirect=True)


def add_job(services: Services, state: str = "queued", kind: str = "template", target: str = "out_x", **kw) -> str:
    with services.db.transaction() as s:
        job = Job(tenant_id=kw.pop("tenant_id", "local"), kind=kind, state=state, target_id=target, **kw)
        s.add(job)
        s.flush()
        return job.id


def template_job(client: TestClient, outfit_id: str, key: str | None = None, **body):
    headers = {"Idempotency-Key": key} if key else {}
    return client.post(f"/v1/outfits/{outfit_id}/template-jobs", json=body, headers=headers)


def sse_events(text: str) -> list[tuple[str, dict]]:
    """(event name, data) of each event of a server-sent event stream."""
    events = []
    for block in text.split("\n\n"):
        fields = [line.split(": ", 1) for line in block.splitlines() if line and not line.startswith(":")]
        named = dict(f for f in fields if len(f) == 2)
        if "data" in named:
            events.append((named.get("event", "message"), json.loads(named["data"])))
    return events


# ---- template jobs -----------------------------------------------------------------------------


def test_template_job_is_queued(
    client: TestClient, services: Services, redis_url: str, subject: dict, outfit: dict, train_paths: list[Path]
) -> None:
    body = zip_bytes([(p.name, p.read_bytes()) for p in train_paths])
    assert client.post(f"/v1/outfits/{outfit['id']}/scans", files={"file": ("s.zip", body)}).status_code == 201
    r = template_job(client, outfit["id"], preset="tiny", steps=10)
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["Location"] == f"/v1/jobs/{job['id']}"
    assert (job["kind"], job["state"], job["target_id"], job["subject_id"]) == (
        "template",
        "queued",
        outfit["id"],
        subject["id"],
    )
    assert job["params"] == {"preset": "tiny", "steps": 10, "resolution": services.settings.skinning_resolution}
    assert job["started_at"] is None and job["finished_at"] is None and job["error"] is None
    assert job["progress"]["fraction"] is None and job["attempts"] == 0 and not job["cancel_requested"]
    assert datetime.fromisoformat(job["created_at"]).utcoffset().total_seconds() == 0
    (message,) = queued(redis_url, "train")
    assert (message["task"], message["id"], message["argsrepr"]) == ("fite.template", job["id"], repr([job["id"]]))
    assert queued(redis_url, "animate") == []
    got = client.get(f"/v1/jobs/{job['id']}")
    assert got.status_code == 200 and got.json() == job


def test_template_job_needs_two_training_scans(
    client: TestClient, services: Services, redis_url: str, outfit: dict
) -> None:
    add_scan_rows(services, outfit["id"], 1)
    add_scan_rows(services, outfit["id"], 3, split="test")  # test scans do not count
    before = snapshot(services)
    body = assert_problem(template_job(client, outfit["id"]), 409, "1 training scan")
    assert "at least 2" in body["accepted"]
    assert_nothing_kept(services, before)
    assert queued(redis_url, "train") == []


@BOTH_DATABASES
def test_idempotency_key(client: TestClient, services: Services, redis_url: str, outfit: dict) -> None:
    add_scan_rows(services, outfit["id"], 2)
    first = template_job(client, outfit["id"], "k-1", preset="tiny")
    again = template_job(client, outfit["id"], "k-1", preset="tiny")
    assert first.status_code == again.status_code == 202
    assert again.json()["id"] == first.json()["id"] and again.headers["Location"] == first.headers["Location"]
    assert len(queued(redis_url, "train")) == 1 and count(services, Job) == 1
    # the same key for another request
    other = template_job(client, outfit["id"], "k-1", preset="cpu")
    assert_problem(other, 409, "Idempotency-Key", "another request")
    assert len(queued(redis_url, "train")) == 1 and count(services, Job) == 1
    # another key makes another job; no key, a new job each time
    assert template_job(client, outfit["id"], "k-2", preset="tiny").json()["id"] != first.json()["id"]
    ids = {template_job(client, outfit["id"], preset="tiny").json()["id"] for _ in range(2)}
    assert len(ids) == 2 and len(queued(redis_url, "train")) == 4
    assert_problem(template_job(client, outfit["id"], "k" * 201), 422, "Idempotency-Key")


@BOTH_DATABASES
def test_concurrent_requests_with_one_idempotency_key_answer_the_first_job(
    client: TestClient, services: Services, redis_url: str, outfit: dict, monkeypatch
) -> None:
    """The race: the second request looks the key up before the first commits, then its insert meets the
    unique key. It answers the first job (not 500), and queues nothing more."""
    import api.http.jobs

    add_scan_rows(services, outfit["id"], 2)
    first = template_job(client, outfit["id"], "race", preset="tiny")
    real = api.http.jobs.find_idempotent
    calls: list[int] = []

    def missed_once(*args, **kwargs):  # the look-up that ran before the first request's commit
        calls.append(1)
        return None if len(calls) == 1 else real(*args, **kwargs)

    monkeypatch.setattr(api.http.jobs, "find_idempotent", missed_once)
    second = template_job(client, outfit["id"], "race", preset="tiny")
    assert second.status_code == 202, second.text
    assert second.json()["id"] == first.json()["id"] and len(calls) == 2
    assert count(services, Job) == 1 and len(queued(redis_url, "train")) == 1
    calls.clear()  # the same race with another request under the key: 409, as without the race
    assert_problem(template_job(client, outfit["id"], "race", preset="cpu"), 409, "another request")
    assert len(calls) == 2 and count(services, Job) == 1


def test_idempotency_key_is_refused_across_kinds(
    client: TestClient, services: Services, subject: dict, outfit: dict
) -> None:
    add_scan_rows(services, outfit["id"], 2)
    assert template_job(client, outfit["id"], "shared").status_code == 202
    r = client.post(
        "/v1/avatars",
        json={"subject_id": subject["id"], "outfit_ids": [outfit["id"]], "baseline": "pop"},
        headers={"Idempotency-Key": "shared"},
    )
    assert_problem(r, 409, "Idempotency-Key")
    assert count(services, Avatar) == 0


def test_a_job_that_could_not_be_queued_is_failed_and_its_key_can_be_retried(
    client: TestClient, services: Services, redis_url: str, outfit: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The broker answered the ping but the send failed: the job is marked failed, the answer is 503,
    and a retry with the same Idempotency-Key (what the 503 asks for) makes a job that is queued."""
    add_scan_rows(services, outfit["id"], 2)

    def broken_send(*args, **kwargs):
        raise ConnectionError("broker went away")

    monkeypatch.setattr(services, "send", broken_send)
    body = assert_problem(template_job(client, outfit["id"], "retry-me"), 503, "marked failed")
    failed = client.get("/v1/jobs", params={"state": "failed"}).json()["items"]
    assert len(failed) == 1 and failed[0]["error"]["what"] == "the job could not be queued"
    assert "broker went away" in failed[0]["error"]["why"] and failed[0]["finished_at"] is not None
    assert failed[0]["id"] in body["detail"]
    monkeypatch.undo()
    retry = template_job(client, outfit["id"], "retry-me")
    assert retry.status_code == 202, retry.text
    assert retry.json()["state"] == "queued" and retry.json()["id"] != failed[0]["id"]
    assert [m["id"] for m in queued(redis_url, "train")] == [retry.json()["id"]]
    assert template_job(client, outfit["id"], "retry-me").json()["id"] == retry.json()["id"]


# ---- the job list ------------------------------------------------------------------------------


@BOTH_DATABASES
def test_job_pages_and_filters(client: TestClient, services: Services, outfit: dict) -> None:
    add_scan_rows(services, outfit["id"], 2)
    made = [template_job(client, outfit["id"]).json()["id"] for _ in range(3)]
    done = add_job(services, state="succeeded", kind="avatar", target="ava_1")
    page = client.get("/v1/jobs", params={"limit": 2}).json()
    assert (page["total"], page["limit"], page["offset"], page["next_offset"]) == (4, 2, 0, 2)
    assert [j["id"] for j in page["items"]] == [done, made[2]]
    rest = client.get("/v1/jobs", params={"limit": 2, "offset": 2}).json()
    assert [j["id"] for j in rest["items"]] == [made[1], made[0]] and rest["next_offset"] is None
    by_state = client.get("/v1/jobs", params={"state": "queued"}).json()
    assert by_state["total"] == 3 and {j["id"] for j in by_state["items"]} == set(made)
    assert [j["id"] for j in client.get("/v1/jobs", params={"kind": "avatar"}).json()["items"]] == [done]
    assert client.get("/v1/jobs", params={"target_id": outfit["id"]}).json()["total"] == 3
    assert client.get("/v1/jobs", params={"kind": "template", "state": "succeeded"}).json()["total"] == 0
    for bad in (0, 1000):
        assert_problem(client.get("/v1/jobs", params={"limit": bad}), 422, "limit")


# ---- cancellation and events -------------------------------------------------------------------


@BOTH_DATABASES
def test_cancel_a_queued_job(client: TestClient, services: Services, outfit: dict) -> None:
    add_scan_rows(services, outfit["id"], 2)
    job = template_job(client, outfit["id"]).json()
    r = client.post(f"/v1/jobs/{job['id']}/cancel")
    assert r.status_code == 200, r.text
    cancelled = r.json()
    assert cancelled["state"] == "cancelled" and cancelled["cancel_requested"]
    assert cancelled["finished_at"] is not None and cancelled["progress"]["message"] == "cancelled before it started"
    # again: nothing changes
    again = client.post(f"/v1/jobs/{job['id']}/cancel")
    assert again.status_code == 200 and again.json() == cancelled
    assert client.get(f"/v1/jobs/{job['id']}").json() == cancelled


def test_cancel_a_running_job_asks_it_to_stop(client: TestClient, services: Services) -> None:
    job_id = add_job(services, state="running", stage="template.train", step=5, total=100)
    r = client.post(f"/v1/jobs/{job_id}/cancel").json()
    assert r["state"] == "running" and r["cancel_requested"] and r["finished_at"] is None
    assert r["progress"]["step"] == 5


@pytest.mark.parametrize("state", ["succeeded", "failed"])
def test_cancel_a_finished_job_changes_nothing(client: TestClient, services: Services, state: str) -> None:
    job_id = add_job(services, state=state)
    before = client.get(f"/v1/jobs/{job_id}").json()
    after = client.post(f"/v1/jobs/{job_id}/cancel").json()
    assert after == before and not after["cancel_requested"]


def test_events_of_a_finished_job_is_one_end_event(client: TestClient, services: Services) -> None:
    job_id = add_job(services, state="queued")
    client.post(f"/v1/jobs/{job_id}/cancel")
    with client.stream("GET", f"/v1/jobs/{job_id}/events") as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        assert r.headers["cache-control"] == "no-cache"
        text = r.read().decode()  # returns: the stream closes after the end event
    assert text.startswith("retry: ")
    ((name, data),) = sse_events(text)
    assert name == "end" and data["id"] == job_id and data["state"] == "cancelled"


@pytest.mark.postgresql  # a writer in another thread while the stream reads: isolation differs
def test_events_follow_a_job_until_it_ends(
    client: TestClient, services: Services, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The job moves on only after the stream has read its current state (a spy on the stream's reads),
    so the test does not depend on timing: queued, then running (with its progress), then succeeded."""
    job_id = add_job(services, state="queued")
    reads: queue.Queue[str] = queue.Queue()
    real_snapshot = jobs_routes._snapshot

    def spy(services_: Services, tenant_id_: str, job_id_: str) -> dict | None:
        snap = real_snapshot(services_, tenant_id_, job_id_)
        reads.put(snap["state"])
        return snap

    def wait_for(state: str) -> None:
        while reads.get(timeout=10) != state:
            pass

    def drive() -> None:
        wait_for("queued")
        with services.db.transaction() as s:
            job = s.get(Job, job_id)
            job.state, job.stage, job.step, job.total = JobState.RUNNING.value, "template.train", 3, 10
        wait_for("running")
        with services.db.transaction() as s:
            s.get(Job, job_id).state = JobState.SUCCEEDED.value

    monkeypatch.setattr(jobs_routes, "_snapshot", spy)
    driver = threading.Thread(target=drive, daemon=True)
    driver.start()
    with client.stream("GET", f"/v1/jobs/{job_id}/events") as r:
        events = sse_events(r.read().decode())
    driver.join(timeout=10)
    assert [(n, d["state"]) for n, d in events] == [
        ("progress", "queued"),
        ("progress", "running"),
        ("end", "succeeded"),
    ]
    assert events[1][1]["progress"]["step"] == 3 and events[1][1]["progress"]["stage"] == "template.train"


class _Hook(BaseHTTPRequestHandler):
    received: list[tuple[dict, bytes]] = []

    def do_POST(self) -> None:  # noqa: N802 (http.server's name)
        body = self.rfile.read(int(self.headers["Content-Length"]))
        _Hook.received.append((dict(self.headers), body))
        self.send_response(204)
        self.end_headers()

    def log_message(self, *args) -> None:
        pass


def test_cancelling_a_queued_job_calls_its_webhook(
    client: TestClient, services: Services, outfit: dict, monkeypatch
) -> None:
    """The API's background sender calls it (the cancel answers without waiting for the receiver)."""
    monkeypatch.setattr(services.settings, "webhook_allow_private", True)  # the receiver is on loopback
    server = HTTPServer(("127.0.0.1", 0), _Hook)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    _Hook.received = []
    try:
        add_scan_rows(services, outfit["id"], 2)
        url = f"http://127.0.0.1:{server.server_port}/hook"
        job = template_job(client, outfit["id"], webhook_url=url).json()
        assert job["webhook_url"] == url
        client.post(f"/v1/jobs/{job['id']}/cancel")
        assert services.webhooks.join(10)
    finally:
        server.shutdown()
        thread.join()
    ((headers, body),) = _Hook.received
    assert verify(services.settings.webhook_secret, body, headers[SIGNATURE_HEADER])
    assert json.loads(body)["state"] == "cancelled" and json.loads(body)["id"] == job["id"]
    assert client.get(f"/v1/jobs/{job['id']}").json()["webhook_status"] == "delivered"


# ---- avatars (stage two) and fit-scan jobs -----------------------------------------------------


def test_avatar_job(client: TestClient, services: Services, redis_url: str, subject: dict, outfit: dict) -> None:
    body = {"subject_id": subject["id"], "outfit_ids": [outfit["id"]], "name": "alice", "preset": "tiny"}
    before = snapshot(services)
    assert_problem(client.post("/v1/avatars", json=body), 409, "has no template yet")
    assert_nothing_kept(services, before)
    add_template(services, outfit["id"])
    r = client.post("/v1/avatars", json=body)
    assert r.status_code == 202, r.text
    job = r.json()
    assert (job["kind"], job["state"], job["subject_id"]) == ("avatar", "queued", subject["id"])
    assert job["params"]["outfit_ids"] == [outfit["id"]] and job["params"]["preset"] == "tiny"
    avatar = client.get(f"/v1/avatars/{job['target_id']}").json()
    assert (avatar["name"], avatar["job_id"], avatar["outfit_ids"]) == ("alice", job["id"], [outfit["id"]])
    assert avatar["artefact_id"] is None and avatar["outfits"] == []
    assert [(m["task"], m["id"]) for m in queued(redis_url, "train")] == [("fite.avatar", job["id"])]


def test_avatar_job_of_the_pop_baseline_needs_no_template(client: TestClient, subject: dict, outfit: dict) -> None:
    body = {"subject_id": subject["id"], "outfit_ids": [outfit["id"]], "baseline": "pop"}
    r = client.post("/v1/avatars", json=body)
    assert r.status_code == 202, r.text
    assert client.get(f"/v1/avatars/{r.json()['target_id']}").json()["baseline"] == "pop"


def test_avatar_job_refusals(client: TestClient, services: Services, subject: dict, outfit: dict) -> None:
    add_template(services, outfit["id"])
    bob = client.post("/v1/subjects", json={"name": "bob"}).json()
    bobs = client.post(f"/v1/subjects/{bob['id']}/outfits", json={"name": "coat"}).json()
    add_template(services, bobs["id"])
    before = snapshot(services)
    sid = subject["id"]
    r = client.post("/v1/avatars", json={"subject_id": sid, "outfit_ids": [outfit["id"], bobs["id"]]})
    assert_problem(r, 422, f"no outfit '{bobs['id']}' of subject {sid}")
    r = client.post("/v1/avatars", json={"subject_id": sid, "outfit_ids": [outfit["id"], outfit["id"]]})
    assert_problem(r, 422, "repeat")
    r = client.post("/v1/avatars", json={"subject_id": sid, "outfit_ids": ["out_nope"]})
    assert_problem(r, 422, "no outfit 'out_nope'")
    assert_nothing_kept(services, before)


def test_fit_scan_job(client: TestClient, services: Services, redis_url: str, subject: dict, outfit: dict) -> None:
    scan_id = add_scan_rows(services, outfit["id"], 1, split="test")[0]
    untrained, _ = add_avatar(services, subject["id"], [outfit["id"]])
    body = {"scan_id": scan_id, "outfit": "skirt", "name": "skirt_new", "steps": 5}
    assert_problem(client.post(f"/v1/avatars/{untrained}/fit-scan-jobs", json=body), 409, "not trained yet")
    avatar_id, _ = add_avatar(services, subject["id"], [outfit["id"]], ["skirt"])
    r = client.post(f"/v1/avatars/{avatar_id}/fit-scan-jobs", json=body)
    assert r.status_code == 202, r.text
    job = r.json()
    assert (job["kind"], job["target_id"]) == ("fit_scan", avatar_id)
    assert job["params"] == {"scan_id": scan_id, "outfit": "skirt", "name": "skirt_new", "steps": 5}
    assert [(m["task"], m["id"]) for m in queued(redis_url, "train")] == [("fite.fit_scan", job["id"])]


def test_fit_scan_job_refusals(client: TestClient, services: Services, subject: dict, outfit: dict) -> None:
    scan_id = add_scan_rows(services, outfit["id"], 1)[0]
    avatar_id, _ = add_avatar(services, subject["id"], [outfit["id"]], ["skirt"])
    bob = client.post("/v1/subjects", json={"name": "bob"}).json()
    bobs_scan = add_scan_rows(
        services, client.post(f"/v1/subjects/{bob['id']}/outfits", json={"name": "x"}).json()["id"], 1
    )
    before = snapshot(services)
    url = f"/v1/avatars/{avatar_id}/fit-scan-jobs"
    # the new outfit's name defaults to the scan's outfit's, which the avatar already has
    assert_problem(client.post(url, json={"scan_id": scan_id, "outfit": "skirt"}), 409, "already has an outfit 'skirt'")
    assert_problem(client.post(url, json={"scan_id": bobs_scan[0], "outfit": "skirt", "name": "n"}), 422, "no scan")
    assert_problem(client.post(url, json={"scan_id": "scn_nope", "outfit": "skirt", "name": "n"}), 422, "no scan")
    assert_problem(
        client.post(url, json={"scan_id": scan_id, "outfit": "dress", "name": "n"}), 422, "no outfit 'dress'"
    )
    assert_nothing_kept(services, before)
