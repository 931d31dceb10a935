"""Failure paths against the real service, continued: a job whose inputs were deleted after it was queued,
a job whose stored scan file vanished (both fail with a reason), and the broker down (503 at once). The
first two share one stack (SQLite, an embedded Redis; the API, and a training worker that each test
stops or starts as it needs); the broker test runs an API of its own against a Redis that is not there."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from api.client import FiteClient, JobFailed
from tests.e2e.conftest import SharedStack, upload_outfit
from tests.e2e.stack import ServiceStack, seed_skinning_field
from tests.service_fixtures import _fresh_db

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def inputs_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SharedStack]:
    from api.serve import embedded_redis

    tmp = tmp_path_factory.mktemp("inputs_stack")
    dbs = _fresh_db("sqlite", tmp)
    server, redis = embedded_redis(tmp / "redis")
    stack = ServiceStack(tmp / "data", next(dbs), redis)
    try:
        stack.start_api()
        stack.start_worker("train", name="train")
        yield SharedStack(stack)
    finally:
        stack.stop()
        server.shutdown()
        next(dbs, None)


def unique_scans(synth_root: Path, out: Path) -> Path:
    """The synthetic outfit's training scans, each moved by a different 0.1 mm: files whose content (and so
    whose content-addressed blob) no other test uploads."""
    target = out / "skirt" / "train"
    target.mkdir(parents=True)
    for k, path in enumerate(sorted((synth_root / "skirt" / "train").glob("*.npz"))):
        with np.load(path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
        arrays["transl"] = arrays["transl"] + np.float32(1e-4 * (k + 1))
        np.savez_compressed(target / path.name, **arrays)
    return out


def test_job_whose_inputs_were_deleted_fails_with_a_reason(
    inputs_stack: SharedStack, synth_root, dump_logs, skinning_field
):
    stack = inputs_stack.stack
    dump_logs.append(stack)
    with FiteClient(stack.url) as c, inputs_stack.without_worker("train"):
        subject, outfit = upload_outfit(c, synth_root)
        seed_skinning_field(stack, subject["id"], skinning_field)
        scans = c._json("GET", f"/v1/outfits/{outfit['id']}/scans")["items"]
        job = c.start_template(outfit["id"], preset="tiny")  # queued: no worker runs yet
        for scan in scans:
            assert c.http.delete(f"/v1/scans/{scan['id']}").status_code == 204
        inputs_stack.start_worker("train")
        with pytest.raises(JobFailed) as info:
            c.wait(job["id"], timeout_s=120)
    failed = info.value.job
    assert failed["state"] == "failed"
    assert failed["error"]["what"] == "an input of the job is missing"
    assert "no training scans" in failed["error"]["why"]


def test_job_whose_stored_file_vanished_fails_with_a_reason(
    inputs_stack: SharedStack, synth_root, dump_logs, tmp_path, skinning_field
):
    stack = inputs_stack.stack
    dump_logs.append(stack)
    synth = unique_scans(synth_root, tmp_path / "synth")
    with FiteClient(stack.url) as c:
        subject, outfit = upload_outfit(c, synth)
        seed_skinning_field(stack, subject["id"], skinning_field)
        scans = c._json("GET", f"/v1/outfits/{outfit['id']}/scans")["items"]
        blobs = [stack.data_dir / "artefacts" / "scans" / s["sha256"][:2] / f"{s['sha256']}.npz" for s in scans]
        assert blobs and all(b.is_file() for b in blobs), blobs
        for blob in blobs:
            blob.unlink()
        if not any(n.startswith("train") for n in stack.workers):
            inputs_stack.start_worker("train")
        with pytest.raises(JobFailed) as info:
            c.wait(c.start_template(outfit["id"], preset="tiny")["id"], timeout_s=120)
    assert "missing from the artefact store" in info.value.job["error"]["why"]


def test_broker_down_answers_503_quickly_and_readyz_names_it(stack_factory, synth_root, dump_logs):
    stack = stack_factory(redis="redis://127.0.0.1:1/0")
    dump_logs.append(stack)
    stack.start_api()
    with FiteClient(stack.url) as c:
        _, outfit = upload_outfit(c, synth_root)
        t0 = time.monotonic()
        r = c.http.post(f"/v1/outfits/{outfit['id']}/template-jobs", json={"preset": "tiny"})
        elapsed = time.monotonic() - t0
        assert r.status_code == 503 and r.headers["content-type"].startswith("application/problem+json")
        assert elapsed < 2.0
        assert c._json("GET", "/v1/jobs")["total"] == 0
        ready = c.http.get("/readyz")
        assert ready.status_code == 503
        body = ready.json()
        assert body["checks"]["broker"]["ok"] is False and "broker" in body["status"]
        assert body["checks"]["database"]["ok"] is True
