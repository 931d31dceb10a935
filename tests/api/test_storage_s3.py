"""The artefact store's contract, run on both stores: LocalStore (a directory) and S3Store against a
real S3 server on loopback (moto's server mode, over HTTP through boto3). Plus what only the S3
store has: its local download cache, prefixes inside a bucket, an unreachable endpoint, and the
API serving downloads (ETag, Range) from an S3 store."""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from api.core.errors import StoreUnavailableError
from api.core.services import Services
from api.core.settings import Settings
from api.core.storage import ArtefactStore, LocalStore, S3Store, file_sha256, open_store
from api.http.errors import as_api_error
from testkit.ports import free_port
from tests.api.routes_support import add_template, assert_problem, client_for
from tests.s3_fixtures import S3Server, s3_bucket, s3_server  # noqa: F401

MB = 1 << 20


def make_s3(server: S3Server, bucket: str, cache: Path, **kw: object) -> S3Store:
    return S3Store(bucket, endpoint_url=server.endpoint_url, region="us-east-1", cache_dir=cache, **kw)  # type: ignore[arg-type]


@pytest.fixture(params=["local", "s3"])
def store(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[ArtefactStore]:
    if request.param == "local":
        yield LocalStore(tmp_path / "artefacts")
    else:
        server: S3Server = request.getfixturevalue("s3_server")
        yield make_s3(server, server.new_bucket(), tmp_path / "cache", multipart_mb=5)


def random_file(path: Path, size: int, seed: int = 0) -> Path:
    import numpy as np

    path.write_bytes(np.random.default_rng(seed).bytes(size))
    return path


# ---- the contract ------------------------------------------------------------------------------


def test_put_bytes_and_read_back(store: ArtefactStore) -> None:
    data = b"weights " * 1000
    obj = store.put_bytes("avatars/ava_1/job_1.pt", data)
    assert (obj.key, obj.size, obj.sha256) == ("avatars/ava_1/job_1.pt", len(data), hashlib.sha256(data).hexdigest())
    assert store.exists("avatars/ava_1/job_1.pt")
    assert store.size("avatars/ava_1/job_1.pt") == len(data)
    path = store.local_path("avatars/ava_1/job_1.pt")
    assert path.read_bytes() == data
    assert path.name == "job_1.pt"  # the key's file name: readers that look at the suffix keep working


def test_put_file_copy_and_move(store: ArtefactStore, tmp_path: Path) -> None:
    src = random_file(tmp_path / "in.npz", 12345)
    sha = file_sha256(src)
    obj = store.put_file("scans/ab/one.npz", src)
    assert src.exists() and obj.sha256 == sha and obj.size == 12345
    obj = store.put_file("scans/ab/two.npz", src, move=True)
    assert not src.exists(), "move consumes the source"
    assert file_sha256(store.local_path("scans/ab/two.npz")) == sha == obj.sha256


def test_empty_object(store: ArtefactStore) -> None:
    store.put_bytes("x/empty.bin", b"")
    assert store.size("x/empty.bin") == 0
    assert store.local_path("x/empty.bin").read_bytes() == b""


def test_overwrite_is_seen_by_the_next_read(store: ArtefactStore) -> None:
    store.put_bytes("t/a.npz", b"first version...")
    assert store.local_path("t/a.npz").read_bytes() == b"first version..."
    store.put_bytes("t/a.npz", b"second version..")  # same size: a size check alone would not notice
    assert store.local_path("t/a.npz").read_bytes() == b"second version.."


def test_missing_keys(store: ArtefactStore) -> None:
    assert not store.exists("nope/x.ply")
    with pytest.raises(FileNotFoundError):
        store.size("nope/x.ply")
    with pytest.raises(FileNotFoundError):
        store.local_path("nope/x.ply")
    store.delete("nope/x.ply")  # no error
    store.delete_prefix("nope")
    assert list(store.list("nope")) == []


def test_delete_then_read_is_missing(store: ArtefactStore) -> None:
    store.put_bytes("d/a.bin", b"abc")
    assert store.local_path("d/a.bin").read_bytes() == b"abc"  # now cached by the S3 store
    store.delete("d/a.bin")
    assert not store.exists("d/a.bin")
    with pytest.raises(FileNotFoundError):
        store.local_path("d/a.bin")


def test_list_and_delete_prefix_treat_the_prefix_as_a_folder(store: ArtefactStore) -> None:
    keys = ["ani/b/frame_0000.ply", "ani/b/frame_0001.ply", "ani/b/sub/frames.zip", "ani/bc/frame_0000.ply", "z.bin"]
    for k in keys:
        store.put_bytes(k, k.encode())
    assert list(store.list("ani/b")) == ["ani/b/frame_0000.ply", "ani/b/frame_0001.ply", "ani/b/sub/frames.zip"]
    assert list(store.list("ani/b/")) == list(store.list("ani/b"))
    assert list(store.list("ani")) == sorted(keys[:4])
    store.local_path("ani/b/frame_0001.ply")
    store.delete_prefix("ani/b")
    assert list(store.list("ani")) == ["ani/bc/frame_0000.ply"], "a sibling with a longer name stays"
    with pytest.raises(FileNotFoundError):
        store.local_path("ani/b/frame_0001.ply")
    store.delete_prefix("ani/bc/frame_0000.ply")  # a prefix naming one object deletes it
    assert list(store.list("ani")) == [] and store.exists("z.bin")


def test_delete_prefix_of_many_objects(store: ArtefactStore) -> None:
    for i in range(1100):  # more than one S3 DeleteObjects batch (1000)
        store.put_bytes(f"many/{i:05d}.ply", b"x")
    assert len(list(store.list("many"))) == 1100
    store.delete_prefix("many")
    assert list(store.list("many")) == []


@pytest.mark.parametrize("key", ["", "/abs/x", "a/../b", "a//b", "./a", "a/"])
def test_bad_keys_are_refused(store: ArtefactStore, key: str) -> None:
    with pytest.raises(ValueError, match="invalid storage key"):
        store.put_bytes(key, b"x")


def test_large_file_multipart(store: ArtefactStore, tmp_path: Path) -> None:
    src = random_file(tmp_path / "big.bin", 23 * MB + 17, seed=3)
    sha = file_sha256(src)
    obj = store.put_file("avatars/big/weights.pt", src)
    assert (obj.size, obj.sha256) == (23 * MB + 17, sha)
    assert store.size("avatars/big/weights.pt") == 23 * MB + 17
    assert file_sha256(store.local_path("avatars/big/weights.pt")) == sha
    if isinstance(store, S3Store):
        head = store._head("avatars/big/weights.pt")
        assert head["ETag"].strip('"').endswith("-5"), f"not a 5-part multipart upload: {head['ETag']}"
        assert head["Metadata"]["sha256"] == sha


def test_ping(store: ArtefactStore) -> None:
    store.ping()


# ---- the S3 store only -------------------------------------------------------------------------


def test_cache_reuses_and_survives_another_process(s3_server: S3Server, s3_bucket: str, tmp_path: Path) -> None:  # noqa: F811
    a = make_s3(s3_server, s3_bucket, tmp_path / "cache")
    a.put_bytes("k/a.bin", b"12345")
    first = a.local_path("k/a.bin")
    assert a.local_path("k/a.bin") == first
    mtime = first.stat().st_mtime_ns
    b = make_s3(s3_server, s3_bucket, tmp_path / "cache")  # a second process sharing the data dir
    assert b.local_path("k/a.bin") == first and first.stat().st_mtime_ns >= mtime
    assert not any((tmp_path / "cache" / ".tmp").iterdir()), "no temporary file left behind"


def test_cache_corruption_is_fetched_again(s3_server: S3Server, s3_bucket: str, tmp_path: Path) -> None:  # noqa: F811
    st = make_s3(s3_server, s3_bucket, tmp_path / "cache")
    st.put_bytes("k/a.bin", b"0123456789")
    path = st.local_path("k/a.bin")
    path.write_bytes(b"01234")  # truncated (a crash of someone else's copy): wrong size
    assert st.local_path("k/a.bin").read_bytes() == b"0123456789"


def test_cache_evicts_least_recently_used(s3_server: S3Server, s3_bucket: str, tmp_path: Path) -> None:  # noqa: F811
    st = make_s3(s3_server, s3_bucket, tmp_path / "cache", cache_bytes=2500, cache_grace_s=0.0)
    for i in range(3):
        st.put_bytes(f"e/{i}.bin", bytes([i]) * 1000)
    p0, p1 = st.local_path("e/0.bin"), st.local_path("e/1.bin")
    past = time.time() - 100
    os.utime(p0, (past, past))
    os.utime(p1, (past + 1, past + 1))
    p2 = st.local_path("e/2.bin")  # 3000 bytes > 2500: the oldest (0) goes
    assert not p0.exists() and p1.exists() and p2.exists()
    assert st.local_path("e/0.bin").read_bytes() == bytes([0]) * 1000  # fetched again when needed
    assert not p1.exists(), "then 1 was the least recently used"


def test_cache_keeps_recently_used_files_over_the_limit(s3_server: S3Server, s3_bucket: str, tmp_path: Path) -> None:  # noqa: F811
    st = make_s3(s3_server, s3_bucket, tmp_path / "cache", cache_bytes=100, cache_grace_s=3600.0)
    paths = [st.local_path(st.put_bytes(f"g/{i}.bin", b"y" * 1000).key) for i in range(3)]
    assert all(p.exists() for p in paths), "files handed out within the grace period are never pulled"


def test_prefixes_share_a_bucket_without_seeing_each_other(s3_server: S3Server, s3_bucket: str, tmp_path: Path) -> None:  # noqa: F811
    a = make_s3(s3_server, s3_bucket, tmp_path / "ca", prefix="tenant-a/")
    b = make_s3(s3_server, s3_bucket, tmp_path / "cb", prefix="tenant-b")
    a.put_bytes("x/1.bin", b"a")
    b.put_bytes("x/1.bin", b"b")
    assert list(a.list("x")) == ["x/1.bin"] == list(b.list("x"))
    assert a.local_path("x/1.bin").read_bytes() == b"a" and b.local_path("x/1.bin").read_bytes() == b"b"
    a.delete_prefix("x")
    assert not a.exists("x/1.bin") and b.exists("x/1.bin")
    names = [o["Key"] for o in s3_server.client().list_objects_v2(Bucket=s3_bucket)["Contents"]]
    assert names == ["tenant-b/x/1.bin"]


def test_unreachable_endpoint(tmp_path: Path, s3_server: S3Server) -> None:  # noqa: F811
    port = free_port()  # a port nobody listens on
    st = S3Store("fite-x", endpoint_url=f"http://127.0.0.1:{port}", cache_dir=tmp_path, timeout_s=0.5)
    with pytest.raises(OSError, match=r"S3 bucket s3://fite-x/ at http://127\.0\.0\.1"):
        st.ping()
    with pytest.raises(StoreUnavailableError) as info:
        st.local_path("a/b.bin")
    assert info.value.retry_after_s == 5 and "artefact store" in info.value.detail
    assert as_api_error(info.value).status == 503 and as_api_error(info.value).headers == {"Retry-After": "5"}


def test_missing_bucket_is_unready(s3_server: S3Server, tmp_path: Path) -> None:  # noqa: F811
    st = make_s3(s3_server, "fite-no-such-bucket", tmp_path)
    with pytest.raises(OSError, match="fite-no-such-bucket"):
        st.ping()


def test_open_store_follows_the_settings(s3_server: S3Server, s3_bucket: str, tmp_path: Path) -> None:  # noqa: F811
    assert isinstance(open_store(Settings(data_dir=tmp_path)), LocalStore)
    st = open_store(
        Settings(data_dir=tmp_path, store="s3", s3_bucket=s3_bucket, s3_endpoint_url=s3_server.endpoint_url)
    )
    assert isinstance(st, S3Store) and st.cache_dir == (tmp_path / "cache" / "s3").resolve()
    st.ping()


# ---- the API on an S3 store --------------------------------------------------------------------


@pytest.fixture
def s3_services(make_services, s3_server: S3Server, s3_bucket: str) -> Services:  # noqa: F811
    return make_services(store="s3", s3_bucket=s3_bucket, s3_endpoint_url=s3_server.endpoint_url, auth_mode="open")


def test_api_downloads_from_s3_with_etag_and_range(s3_services: Services) -> None:
    with client_for(s3_services) as c:
        sub = c.post("/v1/subjects", json={"name": "s3"}).json()
        out = c.post(f"/v1/subjects/{sub['id']}/outfits", json={"name": "skirt"}).json()
        art_id = add_template(s3_services, out["id"])
        meta = c.get(f"/v1/artefacts/{art_id}").json()
        r = c.get(meta["download_url"])
        assert r.status_code == 200 and hashlib.sha256(r.content).hexdigest() == meta["sha256"]
        assert r.headers["etag"] == f'"{meta["sha256"]}"'
        r = c.get(meta["download_url"], headers={"Range": "bytes=2-5"})
        assert r.status_code == 206 and r.content == b"template of "[2:6]
        assert c.get(meta["download_url"], headers={"If-None-Match": r.headers["etag"]}).status_code == 304
        assert c.get("/readyz").json()["checks"]["storage"]["ok"]


def test_api_with_the_store_down_answers_503(s3_services: Services, tmp_path: Path) -> None:
    port = free_port()
    with client_for(s3_services) as c:
        sub = c.post("/v1/subjects", json={"name": "s3"}).json()
        out = c.post(f"/v1/subjects/{sub['id']}/outfits", json={"name": "skirt"}).json()
        art_id = add_template(s3_services, out["id"])
    down = S3Store("fite-down", endpoint_url=f"http://127.0.0.1:{port}", cache_dir=tmp_path / "c", timeout_s=0.5)
    broken = Services(s3_services.settings, s3_services.db, down)
    with client_for(broken) as c:
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json()["status"] == "unavailable: storage"
        assert r.json()["checks"]["storage"]["detail"] == "the artefact store is not usable"  # details: the log
        r = c.get(f"/v1/artefacts/{art_id}/content")
        assert_problem(r, 503, "artefact store", "unreachable")
        assert r.headers["retry-after"] == "5"
