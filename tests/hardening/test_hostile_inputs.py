"""The hostile-input corpus (tests/hardening/corpus.py) over real HTTP against the live service: every
case answered 4xx ``application/problem+json`` with a detail, nothing stored (the database's row
counts and the data folder's files are the same after as before), and the service still healthy and
serving afterwards."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.hardening.corpus import Case, build_corpus
from tests.hardening.live import (
    JSON_LIMIT_KB,
    LIVE_GROUP,
    UPLOAD_LIMIT_MB,
    Live,
    stop_workers,
    table_counts,
    tree_listing,
)

pytestmark = [pytest.mark.slow, LIVE_GROUP]

PROBLEM = "application/problem+json"


def chunks(data: bytes, size: int = 64 * 1024) -> Iterator[bytes]:
    for i in range(0, len(data), size):
        yield data[i : i + size]


def send(c: httpx.Client, case: Case, ids: dict[str, str]) -> httpx.Response:
    url = case.route.format(**ids)
    if case.method != "POST":
        return c.request(case.method, url)
    if case.files or case.data:
        request = c.build_request("POST", url, files=case.files or None, data=case.data or None)
        body, ctype = request.read(), request.headers["content-type"]
    else:
        body, ctype = case.body or b"", case.content_type
    if case.chunked:
        return c.post(url, content=chunks(body), headers={"content-type": ctype})
    return c.post(url, content=body, headers={"content-type": ctype})


@pytest.fixture
def quiet_live(trained_live: Live) -> Iterator[Live]:
    """The live service with no worker: nothing changes the database or the files but the requests."""
    stop_workers(trained_live)
    try:
        yield trained_live
    finally:
        trained_live.stack.start_worker("animate")
        trained_live.stack.start_worker("pose")


def test_every_hostile_input_is_refused_4xx_with_nothing_stored(quiet_live: Live, synth_root: Path, tmp_path: Path):
    live = quiet_live
    scan = sorted((synth_root / "skirt" / "train").glob("*.npz"))[0]
    corpus = build_corpus(scan, int(UPLOAD_LIMIT_MB * 2**20), int(JSON_LIMIT_KB * 1024))
    assert len(corpus) >= 100
    ids = {"outfit": live.ids["outfit"][0], "avatar": live.ids["avatar"][0], "subject": live.ids["subject"][0]}
    data_dir = live.stack.data_dir
    rows_before, files_before = table_counts(live.db_url), tree_listing(data_dir)
    wrong: list[str] = []
    t0 = time.monotonic()
    with live.client() as c:
        for case in corpus:
            try:
                r = send(c, case, ids)
            except httpx.HTTPError as err:
                wrong.append(f"{case.name}: no answer ({type(err).__name__}: {err})")
                continue
            problem = r.headers.get("content-type", "").startswith(PROBLEM)
            detail = r.json().get("detail") if problem else None
            if r.status_code not in case.expect or not 400 <= r.status_code < 500 or not problem or not detail:
                wrong.append(f"{case.name}: {r.status_code} {r.headers.get('content-type')} {r.text[:300]}")
    elapsed = time.monotonic() - t0
    (tmp_path / "corpus.txt").write_text(f"{len(corpus)} cases in {elapsed:.1f} s\n")
    assert not wrong, "\n".join(wrong) + "\n\n" + live.stack.tail("api", 60)
    assert table_counts(live.db_url) == rows_before
    assert tree_listing(data_dir) == files_before, sorted(tree_listing(data_dir) ^ files_before)
    # still healthy, and a normal request works
    assert live.stack.api is not None and live.stack.api.poll() is None
    with live.client() as c:
        assert c.get("/healthz").status_code == 200
        assert c.get(f"/v1/outfits/{ids['outfit']}").status_code == 200
        with open(scan, "rb") as f:
            r = c.post(f"/v1/outfits/{ids['outfit']}/scans", files={"file": (scan.name, f)}, data={"split": "test"})
        assert r.status_code == 201, r.text
        c.delete(f"/v1/scans/{r.json()['scans'][0]['id']}").raise_for_status()
