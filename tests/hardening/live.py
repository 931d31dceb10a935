"""A live service for the hardening tests: uvicorn on loopback (tests/e2e/stack.py), PostgreSQL (one
schema per run), this suite's Redis db, optionally workers; an API key of its own tenant when the
service has keys (else open mode); and resources of every kind made through the API, so that
schemathesis and the hostile inputs reach the routes' real logic instead of 404s."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from api.core.settings import Settings
from tests.e2e.stack import ServiceStack

# the modules that use the session's live service (conftest.trained_live) are one pytest-xdist group,
# so that one worker starts and seeds it, once
LIVE_GROUP = pytest.mark.xdist_group("trained_live")
UPLOAD_LIMIT_MB = 2.0  # small, so the oversized uploads of the corpus stay cheap to send
JSON_LIMIT_KB = 64.0


def keys_supported() -> bool:
    return "auth_mode" in Settings.model_fields


@dataclass
class Live:
    """The running stack, the headers that authenticate as its tenant, and the ids of what was made."""

    stack: ServiceStack
    headers: dict[str, str]
    ids: dict[str, list[str]] = field(default_factory=dict)
    db_url: str = ""

    @property
    def url(self) -> str:
        return self.stack.url

    def client(self, **kw) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers=self.headers, timeout=60, **kw)

    def add(self, kind: str, ident: str) -> None:
        self.ids.setdefault(kind, []).append(ident)


def make_key(db_url: str) -> str:
    """A tenant and an API key, made in the database as `fite keys create` makes them."""
    from api.core.auth import create_key, create_tenant
    from api.core.db.session import Database

    db = Database(db_url)
    try:
        with db.session() as s:
            create_tenant(s, "hardening")
            return create_key(s, "hardening", "hardening tests").key
    finally:
        db.dispose()


def start_live(data_dir: Path, db_url: str, redis_url: str, workers: tuple[str, ...] = (), **env: str) -> Live:
    env = {
        "FITE_UPLOAD_LIMIT_MB": str(UPLOAD_LIMIT_MB),
        "FITE_JSON_LIMIT_KB": str(JSON_LIMIT_KB),
        "FITE_RATE_LIMIT_PER_MIN": "1000000",  # on (its code runs on every request), never reached here
        # the tenant's job caps: checked on every job creation, never reached by schemathesis's many jobs
        "FITE_TENANT_MAX_QUEUED_JOBS": "1000000",
        "FITE_TENANT_MAX_ANIMATE_JOBS": "1000000",
        "FITE_POSE_TIMEOUT_S": "20",
        **env,
    }
    headers: dict[str, str] = {}
    if keys_supported() and env.get("FITE_AUTH_MODE", "keys") == "keys":
        env["FITE_AUTH_MODE"] = "keys"
        headers["Authorization"] = f"Bearer {make_key(db_url)}"
    stack = ServiceStack(data_dir, db_url, redis_url, env_extra=env)
    try:
        stack.start_api()
        for queue in workers:
            stack.start_worker(queue)
    except BaseException:
        stack.stop()
        raise
    return Live(stack, headers, db_url=db_url)


def stop_workers(live: Live) -> None:
    """kill -9 of every worker of the stack (a queued job stays queued, in Redis)."""
    for name in list(live.stack.workers):
        live.stack.kill_worker(name)


def wait_job(c: httpx.Client, job_id: str, timeout_s: float = 300) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = c.get(f"/v1/jobs/{job_id}").raise_for_status().json()
        if job["state"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.3)
    raise TimeoutError(f"job {job_id} did not finish within {timeout_s} s")


def seed(live: Live, synth: Path, trained: bool) -> None:
    """A subject, an outfit with two train scans and a test scan, a queued template job, a baseline avatar;
    with ``trained`` (workers running) the avatar trained (tiny, few steps) and an animation of it."""
    with live.client() as c:
        subject = c.post("/v1/subjects", json={"name": "seed", "body": "default"}).raise_for_status().json()
        live.add("subject", subject["id"])
        outfit = c.post(f"/v1/subjects/{subject['id']}/outfits", json={"name": "skirt"}).raise_for_status().json()
        live.add("outfit", outfit["id"])
        for split, k in (("train", 0), ("train", 1), ("test", 0)):
            path = sorted((synth / "skirt" / split).glob("*.npz"))[k]
            with open(path, "rb") as f:
                r = c.post(
                    f"/v1/outfits/{outfit['id']}/scans", files={"file": (path.name, f)}, data={"split": split}
                ).raise_for_status()
            live.add("scan", r.json()["scans"][0]["id"])
        body = {"subject_id": subject["id"], "outfit_ids": [outfit["id"]], "baseline": "pop", "preset": "tiny"}
        if trained:
            body["steps"] = 5
        job = c.post("/v1/avatars", json=body).raise_for_status().json()
        live.add("job", job["id"])
        live.add("avatar", job["target_id"])
        if trained:
            done = wait_job(c, job["id"])
            assert done["state"] == "succeeded", done
            live.add("finished_job", job["id"])
            job = c.post(f"/v1/avatars/{job['target_id']}/animations", json={"outfit": "skirt", "method": "lbs"})
            job = wait_job(c, job.raise_for_status().json()["id"])
            assert job["state"] == "succeeded", job
            live.add("job", job["id"])
            live.add("finished_job", job["id"])
            live.add("animation", job["target_id"])
            for art in c.get("/v1/artefacts").raise_for_status().json()["items"]:
                live.add("artefact", art["id"])
        # a queued template job (no train worker takes it when none runs; cancelled at the end otherwise)
        job = c.post(f"/v1/outfits/{outfit['id']}/template-jobs", json={"preset": "tiny", "steps": 2})
        assert job.status_code == 202, job.text
        live.add("job", job.json()["id"])


def seed_doomed(live: Live, synth: Path) -> None:
    """Resources for the DELETE operations to delete (kinds ``doomed_subject``, ``doomed_outfit``,
    ``doomed_scan``, ``doomed_avatar``), so that the others stay for the rest of a run; with no
    training worker running, the avatar stays untrained."""
    with live.client() as c:
        subject = c.post("/v1/subjects", json={"name": "doomed", "body": "default"}).raise_for_status().json()
        live.add("doomed_subject", subject["id"])
        for name in ("doomed1", "doomed2"):
            outfit = c.post(f"/v1/subjects/{subject['id']}/outfits", json={"name": name}).raise_for_status().json()
            live.add("doomed_outfit", outfit["id"])
            path = sorted((synth / "skirt" / "train").glob("*.npz"))[0]
            with open(path, "rb") as f:
                r = c.post(f"/v1/outfits/{outfit['id']}/scans", files={"file": (path.name, f)}).raise_for_status()
            live.add("doomed_scan", r.json()["scans"][0]["id"])
        body = {"subject_id": subject["id"], "outfit_ids": [outfit["id"]], "baseline": "pop", "preset": "tiny"}
        live.add("doomed_avatar", c.post("/v1/avatars", json=body).raise_for_status().json()["target_id"])


def tree_listing(root: Path) -> set[str]:
    """Every file under ``root`` (relative paths), but the service's own logs and SQLite journal."""
    out = set()
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            rel = os.path.relpath(os.path.join(dirpath, name), root)
            if not rel.endswith(".log") and not rel.startswith("fite.db"):
                out.add(rel)
    return out


def iter_table_counts(db_url: str) -> Iterator[tuple[str, int]]:
    from sqlalchemy import create_engine, inspect, text

    engine = create_engine(db_url)
    try:
        with engine.connect() as conn:
            for table in sorted(inspect(conn).get_table_names()):
                if table != "alembic_version":
                    yield table, int(conn.execute(text(f'SELECT count(*) FROM "{table}"')).scalar_one())
    finally:
        engine.dispose()


def table_counts(db_url: str) -> dict[str, int]:
    return dict(iter_table_counts(db_url))
