"""api.http.ranges: conditional and ranged download responses, from bytes and from files."""

from __future__ import annotations

import asyncio
import hashlib
import tracemalloc

import pytest
from fastapi import FastAPI, Request
from fastapi.testclient import TestClient
from starlette.responses import StreamingResponse

from api.http.errors import PROBLEM_JSON, install_error_handlers
from api.http.ranges import CHUNK_BYTES, content_disposition, download_response, parse_range, quote_etag

MEDIA = "application/octet-stream"
BODY = bytes(range(256)) * 1000 + b"tail"  # 256004 bytes: several 64 KiB chunks
SIZE = len(BODY)
TAG = hashlib.sha256(BODY).hexdigest()
QTAG = f'"{TAG}"'


@pytest.fixture(params=["data", "path"])
def source(request):
    return request.param


@pytest.fixture
def client(tmp_path):
    (tmp_path / "blob.bin").write_bytes(BODY)
    (tmp_path / "empty.bin").write_bytes(b"")
    app = FastAPI()
    install_error_handlers(app)

    @app.api_route("/data", methods=["GET", "HEAD"])
    def by_data(request: Request, name: str | None = None, cc: str | None = None):
        extra = {"cache_control": cc} if cc else {}
        return download_response(request, etag=TAG, media_type=MEDIA, data=BODY, filename=name, **extra)

    @app.api_route("/path", methods=["GET", "HEAD"])
    def by_path(request: Request, name: str | None = None, cc: str | None = None):
        extra = {"cache_control": cc} if cc else {}
        return download_response(
            request, etag=TAG, media_type=MEDIA, path=tmp_path / "blob.bin", filename=name, **extra
        )

    @app.get("/empty-data")
    def empty_data(request: Request):
        return download_response(request, etag="e", media_type=MEDIA, data=b"")

    @app.get("/empty-path")
    def empty_path(request: Request):
        return download_response(request, etag="e", media_type=MEDIA, path=tmp_path / "empty.bin")

    with TestClient(app) as c:
        yield c


def _common(r, cache="private, max-age=0, must-revalidate"):
    assert r.headers["etag"] == QTAG
    assert r.headers["accept-ranges"] == "bytes"
    assert r.headers["cache-control"] == cache


# ---- full answers ------------------------------------------------------------------------------


def test_full_body(client, source):
    r = client.get(f"/{source}")
    assert r.status_code == 200
    assert r.content == BODY
    _common(r)
    assert r.headers["content-length"] == str(SIZE)
    assert r.headers["content-type"] == MEDIA
    assert "content-range" not in r.headers
    assert "content-disposition" not in r.headers


def test_filename_and_cache_control(client, source):
    r = client.get(f"/{source}", params={"name": "frame_0007.ply", "cc": "public, max-age=3600, immutable"})
    assert r.status_code == 200
    _common(r, "public, max-age=3600, immutable")
    assert r.headers["content-disposition"] == 'attachment; filename="frame_0007.ply"'


def test_head_has_the_get_headers_and_no_body(client, source):
    r = client.head(f"/{source}", params={"name": "a.bin"})
    assert r.status_code == 200 and r.content == b""
    _common(r)
    assert r.headers["content-length"] == str(SIZE)
    r = client.head(f"/{source}", headers={"Range": "bytes=10-19"})
    assert r.status_code == 206 and r.content == b""
    assert r.headers["content-length"] == "10"
    assert r.headers["content-range"] == f"bytes 10-19/{SIZE}"


# ---- If-None-Match -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "inm",
    [QTAG, f"W/{QTAG}", "*", f'"other", {QTAG}', f'"x",W/{QTAG} , "y"', f"  {QTAG}  "],
)
def test_if_none_match_hits_give_304(client, source, inm):
    r = client.get(f"/{source}", headers={"If-None-Match": inm}, params={"name": "f.bin"})
    assert r.status_code == 304
    assert r.content == b""
    _common(r)
    assert r.headers["content-disposition"] == 'attachment; filename="f.bin"'
    assert "content-type" not in r.headers


@pytest.mark.parametrize("inm", ['"other"', f'"{TAG[:-1]}"', '"a", W/"b"', "garbage", TAG])
def test_if_none_match_misses_give_200(client, source, inm):
    r = client.get(f"/{source}", headers={"If-None-Match": inm})
    assert r.status_code == 200
    assert r.content == BODY


def test_if_none_match_wins_over_range(client, source):
    r = client.get(f"/{source}", headers={"If-None-Match": QTAG, "Range": "bytes=0-9"})
    assert r.status_code == 304 and r.content == b""


# ---- Range -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "spec, first, last",
    [
        ("bytes=0-0", 0, 0),
        ("bytes=0-99", 0, 99),
        ("bytes=1000-70000", 1000, 70000),  # crosses 64 KiB chunks
        ("bytes=70000-", 70000, SIZE - 1),
        ("bytes=-4", SIZE - 4, SIZE - 1),
        ("bytes=-100000", SIZE - 100000, SIZE - 1),
        ("bytes=-999999999", 0, SIZE - 1),  # a suffix longer than the body: all of it
        (f"bytes=100-{SIZE + 50}", 100, SIZE - 1),  # last byte clamped
        (f"bytes={SIZE - 1}-", SIZE - 1, SIZE - 1),
        ("bytes=0-", 0, SIZE - 1),
        ("Bytes = 5 - 9", 5, 9),
    ],
)
def test_single_range_gives_206(client, source, spec, first, last):
    r = client.get(f"/{source}", headers={"Range": spec}, params={"name": "x.bin"})
    assert r.status_code == 206, r.text
    assert r.content == BODY[first : last + 1]
    assert r.headers["content-range"] == f"bytes {first}-{last}/{SIZE}"
    assert r.headers["content-length"] == str(last - first + 1)
    assert r.headers["content-type"] == MEDIA
    _common(r)
    assert r.headers["content-disposition"] == 'attachment; filename="x.bin"'


@pytest.mark.parametrize("spec", ["bytes=0-9,20-29", "bytes=0-0, -1", "bytes=-5,0-"])
def test_several_ranges_give_the_whole_body(client, source, spec):
    r = client.get(f"/{source}", headers={"Range": spec})
    assert r.status_code == 200
    assert r.content == BODY
    assert "content-range" not in r.headers


@pytest.mark.parametrize(
    "spec",
    [
        f"bytes={SIZE}-",  # starts at the end
        f"bytes={SIZE + 10}-{SIZE + 20}",
        "bytes=-0",  # empty suffix
        "bytes=10-5",  # last before first
        "bytes=abc",
        "bytes=1-2-3",
        "bytes=",
        "bytes=-",
        "bytes=+1-5",
        "bytes=0x10-",
        "items=0-5",
        "0-5",
        "bytes=0-9,x",  # one malformed range among several
    ],
)
def test_bad_range_gives_416_problem(client, source, spec):
    r = client.get(f"/{source}", headers={"Range": spec}, params={"name": "x.bin"})
    assert r.status_code == 416
    assert r.headers["content-type"] == PROBLEM_JSON
    assert r.headers["content-range"] == f"bytes */{SIZE}"
    assert r.headers["etag"] == QTAG
    assert "content-disposition" not in r.headers  # a problem is not the attachment
    body = r.json()
    assert body["status"] == 416 and body["title"] == "Range not satisfiable"
    assert body["accepted"].startswith(f"a byte range within 0-{SIZE - 1}")
    assert spec in body["detail"]
    assert "Traceback" not in r.text


@pytest.mark.parametrize("route", ["/empty-data", "/empty-path"])
def test_empty_content(client, route):
    r = client.get(route)
    assert r.status_code == 200 and r.content == b"" and r.headers["content-length"] == "0"
    for spec in ("bytes=0-", "bytes=-1", "bytes=0-0"):
        r = client.get(route, headers={"Range": spec})
        assert r.status_code == 416
        assert r.headers["content-range"] == "bytes */0"
        assert r.json()["accepted"] == "no Range: the content is empty"


# ---- If-Range ----------------------------------------------------------------------------------


def test_if_range_same_tag_honours_range(client, source):
    r = client.get(f"/{source}", headers={"Range": "bytes=5-9", "If-Range": QTAG})
    assert r.status_code == 206 and r.content == BODY[5:10]


@pytest.mark.parametrize("if_range", ['"other"', f"W/{QTAG}", "Wed, 21 Oct 2015 07:28:00 GMT", TAG])
def test_if_range_other_validator_sends_everything(client, source, if_range):
    r = client.get(f"/{source}", headers={"Range": "bytes=5-9", "If-Range": if_range})
    assert r.status_code == 200
    assert r.content == BODY
    assert "content-range" not in r.headers
    _common(r)


def test_if_range_mismatch_ignores_even_a_bad_range(client, source):
    r = client.get(f"/{source}", headers={"Range": f"bytes={SIZE}-", "If-Range": '"other"'})
    assert r.status_code == 200 and r.content == BODY


def test_if_range_without_range_is_ignored(client, source):
    r = client.get(f"/{source}", headers={"If-Range": '"other"'})
    assert r.status_code == 200 and r.content == BODY


# ---- the function itself -----------------------------------------------------------------------


def _request(headers: dict[str, str] | None = None, method: str = "GET") -> Request:
    raw = [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    return Request({"type": "http", "method": method, "path": "/", "headers": raw, "query_string": b""})


def test_exactly_one_of_path_and_data(tmp_path):
    f = tmp_path / "a"
    f.write_bytes(b"x")
    with pytest.raises(ValueError, match="exactly one"):
        download_response(_request(), etag="t", media_type=MEDIA)
    with pytest.raises(ValueError, match="exactly one"):
        download_response(_request(), etag="t", media_type=MEDIA, path=f, data=b"x")


def test_etag_quoting():
    assert quote_etag("abc") == '"abc"'
    assert quote_etag('"abc"') == '"abc"'
    for bad in ('W/"abc"', "", '""', "a b", 'a"b', "a\nb"):
        with pytest.raises(ValueError):
            quote_etag(bad)
    r = download_response(_request(), etag='"abc"', media_type=MEDIA, data=b"x")
    assert r.headers["etag"] == '"abc"'


def test_parse_range_unit():
    assert parse_range("bytes=0-9", 5).content_range() == "bytes 0-4/5"
    assert parse_range("bytes=0-1,3-4", 5) is None
    assert parse_range("bytes=-2", 5).length == 2


def test_content_disposition_escapes():
    assert content_disposition("a.ply") == 'attachment; filename="a.ply"'
    v = content_disposition('évé "x".ply')
    assert v.startswith("attachment; filename=\"_v_ _x_.ply\"; filename*=UTF-8''")
    assert "%C3%A9v%C3%A9%20%22x%22.ply" in v
    assert "\n" not in content_disposition("a\r\nSet-Cookie: x=1")
    assert content_disposition("../../etc/passwd") == 'attachment; filename=".._.._etc_passwd"'


async def _drain(resp: StreamingResponse) -> tuple[int, int, int, str]:
    total, biggest, n = 0, 0, 0
    h = hashlib.sha256()
    async for chunk in resp.body_iterator:
        total += len(chunk)
        biggest = max(biggest, len(chunk))
        n += 1
        h.update(chunk)
    return total, biggest, n, h.hexdigest()


def test_file_is_streamed_in_chunks_without_reading_it_whole(tmp_path):
    size = 20 * 1024 * 1024 + 123
    f = tmp_path / "big.bin"
    with f.open("wb") as out:
        block = bytes(range(256)) * 4096  # 1 MiB
        for _ in range(20):
            out.write(block)
        out.write(block[:123])
    want = hashlib.sha256(f.read_bytes()).hexdigest()

    resp = download_response(_request(), etag="big", media_type=MEDIA, path=f)
    assert isinstance(resp, StreamingResponse)
    tracemalloc.start()
    try:
        total, biggest, n, digest = asyncio.run(_drain(resp))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert total == size and digest == want
    assert biggest <= CHUNK_BYTES and n >= size // CHUNK_BYTES
    assert peak < 4 * 1024 * 1024, f"peak {peak / 1e6:.1f} MB while streaming a {size / 1e6:.0f} MB file"

    resp = download_response(_request({"Range": "bytes=1000000-1200000"}), etag="big", media_type=MEDIA, path=f)
    total, biggest, _, digest = asyncio.run(_drain(resp))
    assert total == 200001 and biggest <= CHUNK_BYTES
    assert digest == hashlib.sha256(f.read_bytes()[1000000:1200001]).hexdigest()


def test_head_does_not_open_the_file(tmp_path, monkeypatch):
    f = tmp_path / "a.bin"
    f.write_bytes(b"12345")
    import anyio

    def boom(*a, **k):
        raise AssertionError("opened")

    monkeypatch.setattr(anyio, "open_file", boom)
    r = download_response(_request(method="HEAD"), etag="t", media_type=MEDIA, path=f)
    assert r.status_code == 200 and r.body == b"" and r.headers["content-length"] == "5"
