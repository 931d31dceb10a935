"""Scale-out: two training workers and an animation worker as separate processes, each with its own
scratch data dir, sharing nothing but Redis, PostgreSQL and an S3 store (moto's server on
loopback), the way separate machines would; the API has its own data dir too. Two template jobs
run at once (one per training worker), then an avatar over both outfits, then the built-in dance;
every artefact the API lists, every frame and the archive download through the API with the
right sha256."""

from __future__ import annotations

import hashlib
import io
import time
import zipfile
from pathlib import Path

import pytest
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from api.client import FiteClient
from api.core.db.models import Job
from tests.e2e.stack import ServiceStack
from tests.s3_fixtures import S3_ENV, S3Server, s3_bucket, s3_server  # noqa: F401

pytestmark = pytest.mark.slow

# the jobs' sizes: a few optimizer steps each (what is checked is where the jobs run and what they store)
TEMPLATE_STEPS = 10
AVATAR_STEPS = 5


def wait_for_line(stack: ServiceStack, name: str, needle: str, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if needle in stack.tail(name, 400):
            return
        proc = stack.workers[name]
        if proc.poll() is not None:
            raise RuntimeError(f"{name} exited with {proc.returncode}: {stack.tail(name)}")
        time.sleep(0.2)
    raise TimeoutError(f"{name} did not log {needle!r} in {timeout_s} s: {stack.tail(name)}")


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.mark.parametrize("db_url", ["postgresql"], indirect=True)
def test_two_train_workers_share_only_redis_postgres_and_s3(
    stack_factory,
    synth_root: Path,
    dump_logs,
    tmp_path: Path,
    db_url: str,
    s3_server: S3Server,  # noqa: F811
    s3_bucket: str,  # noqa: F811
) -> None:
    stack = stack_factory(
        FITE_STORE="s3",
        FITE_S3_BUCKET=s3_bucket,
        FITE_S3_PREFIX="fite",
        FITE_S3_ENDPOINT_URL=s3_server.endpoint_url,
        FITE_AUTH_MODE="open",
        **S3_ENV,
    )
    dump_logs.append(stack)
    machines = {name: tmp_path / f"machine-{name}" for name in ("train-a", "train-b", "animate")}
    stack.start_api()
    for name, data_dir in machines.items():
        stack.start_worker(name.split("-")[0], name=name, data_dir=data_dir)
    for name in machines:
        wait_for_line(stack, name, "worker ready")

    with FiteClient(stack.url, timeout=60) as c:
        ready = c.ready()
        assert ready["status"] == "ready" and ready["checks"]["storage"]["ok"]
        subject = c.create_subject("scale-out")
        outfits = [c.create_outfit(subject["id"], name) for name in ("skirt", "skirt_b")]
        train = sorted((synth_root / "skirt" / "train").glob("*.npz"))
        for outfit in outfits:
            for path in train:
                c.upload_scan(outfit["id"], path)
        jobs = [c.start_template(o["id"], preset="tiny", steps=TEMPLATE_STEPS)["id"] for o in outfits]  # together
        templates = [c.wait(j, timeout_s=240) for j in jobs]
        avatar_job = c.wait(
            c.start_avatar(subject["id"], [o["id"] for o in outfits], preset="tiny", steps=AVATAR_STEPS)["id"],
            timeout_s=240,
        )
        avatar = c.avatar(avatar_job["target_id"])
        assert avatar["outfits"] == ["skirt", "skirt_b"]
        anim_job = c.wait(c.start_animation(avatar["id"], "skirt_b")["id"], timeout_s=240)
        ani = c.animation(anim_job["target_id"])
        assert ani["frames"] == 127

        # every artefact the API lists downloads with its sha256 (through the API, from S3)
        arts = c.artefacts()
        kinds = [a["kind"] for a in arts]  # (and whatever else the jobs make: previews, exports)
        assert (kinds.count("skinning"), kinds.count("template"), kinds.count("avatar")) == (1, 2, 1), kinds
        for art in arts:
            r = c.http.get(art["download_url"])
            assert r.status_code == 200 and sha256(r.content) == art["sha256"], art
            assert len(r.content) == art["size"]
        # every frame, and the archive
        frame_shas = []
        for k in range(ani["frames"]):
            r = c.http.get(f"/v1/animations/{ani['id']}/frames/{k}")
            assert r.status_code == 200
            assert f'"{sha256(r.content)}"' == r.headers["etag"], k
            frame_shas.append(sha256(r.content))
        r = c.http.get(f"/v1/animations/{ani['id']}/archive")
        with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
            assert [sha256(zf.read(n)) for n in sorted(zf.namelist())] == frame_shas
        r = c.http.get(f"/v1/animations/{ani['id']}/frames/3", headers={"Range": "bytes=10-99"})
        assert r.status_code == 206 and len(r.content) == 90

    # the jobs spread over both training workers (the worker column: host:pid of the one that ran it)
    pid_of = {str(stack.workers[name].pid): name for name in machines}
    engine = create_engine(db_url)
    with Session(engine) as s:
        ran = {j.id: pid_of.get(j.worker.rsplit(":", 1)[-1]) for j in s.scalars(select(Job))}
    engine.dispose()
    assert {ran[t["id"]] for t in templates} == {"train-a", "train-b"}, ran
    assert ran[avatar_job["id"]] in ("train-a", "train-b") and ran[anim_job["id"]] == "animate", ran
    for job_id in (*jobs, avatar_job["id"], anim_job["id"]):  # each worker's log lines name the job
        assert f"[job {job_id}] worker.runner: job {job_id} succeeded" in stack.tail(ran[job_id], 100000)

    # shared nothing on disk: the API and each worker hold only their own cache of the S3 objects
    assert not (stack.data_dir / "artefacts").exists() and not any(
        (d / "artefacts").exists() for d in machines.values()
    )
    for name in ("train-a", "train-b", "animate"):
        cached = list((machines[name] / "cache" / "s3" / "objects").rglob("*.*"))
        assert cached, f"{name} read nothing from S3"
    keys = {o["Key"] for page in s3_server.client().get_paginator("list_objects_v2").paginate(Bucket=s3_bucket)
            for o in page.get("Contents", [])}  # fmt: skip
    assert all(k.startswith("fite/") for k in keys)
    assert f"fite/animations/{ani['id']}/frames.zip" in keys
