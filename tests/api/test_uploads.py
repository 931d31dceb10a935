"""api.http.uploads: streaming multipart uploads to disk, limits and refusals that leave nothing behind."""

from __future__ import annotations

import asyncio
import hashlib
import random
import tracemalloc
from collections.abc import AsyncIterator, Iterable, Iterator
from pathlib import Path

import httpx
import pytest
from fastapi import FastAPI, Request
from fastapi.testclient import TestClient
from starlette.requests import ClientDisconnect

from api.http.errors import PROBLEM_JSON, install_error_handlers
from api.http.uploads import TEXT_FIELD_LIMIT, ReceivedForm, receive_form, sanitise_filename

MB = 1024 * 1024
BOUNDARY = "----fite-test-boundary-7MA4YWxkTrZu0gW"
CTYPE = f"multipart/form-data; boundary={BOUNDARY}"


# ---- building bodies ---------------------------------------------------------------------------


def _part_head(name: str, filename: str | None = None, content_type: str | None = None) -> bytes:
    disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename is not None else "")
    head = f"--{BOUNDARY}\r\nContent-Disposition: {disp}\r\n"
    if content_type:
        head += f"Content-Type: {content_type}\r\n"
    return (head + "\r\n").encode()


def body_pieces(parts: Iterable[tuple]) -> Iterator[bytes]:
    """Each part is (name, filename or None, content_type or None, bytes or an iterator of bytes)."""
    for name, filename, ctype, data in parts:
        yield _part_head(name, filename, ctype)
        if isinstance(data, bytes | bytearray):
            yield bytes(data)
        else:
            yield from data
        yield b"\r\n"
    yield f"--{BOUNDARY}--\r\n".encode()


def body_bytes(parts: Iterable[tuple]) -> bytes:
    return b"".join(body_pieces(parts))


class Counted:
    """An async body that records how many bytes the server pulled from it."""

    def __init__(self, pieces: Iterable[bytes]) -> None:
        self.pieces = pieces
        self.sent = 0
        self.yields = 0

    async def __aiter__(self) -> AsyncIterator[bytes]:
        for p in self.pieces:
            self.sent += len(p)
            self.yields += 1
            yield p


def random_chunks(total: int, seed: int, chunk: int = 64 * 1024, sha=None) -> Iterator[bytes]:
    rng = random.Random(seed)
    left = total
    while left:
        n = min(chunk, left)
        b = rng.randbytes(n)
        if sha is not None:
            sha.update(b)
        left -= n
        yield b


def make_app(dest: Path, **kw) -> FastAPI:
    app = FastAPI()
    install_error_handlers(app)

    @app.post("/upload")
    async def upload(request: Request):
        async with await receive_form(request, dest, **kw) as form:
            files = {}
            for name, f in form.files.items():
                h = hashlib.sha256()
                with f.path.open("rb") as fh:
                    while block := fh.read(MB):
                        h.update(block)
                files[name] = {
                    "filename": f.filename,
                    "content_type": f.content_type,
                    "size": f.size,
                    "sha256": f.sha256,
                    "disk_sha256": h.hexdigest(),
                    "disk_size": f.path.stat().st_size,
                    "inside": f.path.parent == form.directory and form.directory.parent == dest,
                }
            return {"files": files, "fields": form.fields}

    return app


async def _post(app: FastAPI, content, headers: dict[str, str] | None = None) -> httpx.Response:
    h = {"Content-Type": CTYPE, **(headers or {})}
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as c:
        return await c.post("/upload", content=content, headers=h)


def post(app: FastAPI, content, headers: dict[str, str] | None = None) -> httpx.Response:
    return asyncio.run(_post(app, content, headers))


@pytest.fixture
def dest(tmp_path) -> Path:
    d = tmp_path / "uploads"
    d.mkdir()
    return d


def assert_empty(d: Path) -> None:
    assert list(d.iterdir()) == [], list(d.iterdir())


def assert_problem(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM_JSON
    assert "Traceback" not in r.text
    body = r.json()
    assert body["status"] == status and body["detail"]
    return body


# ---- receiving ---------------------------------------------------------------------------------


def test_20mb_streamed_upload_arrives_byte_exact(dest):
    sha = hashlib.sha256()
    size = 20 * MB + 12345
    body = Counted(
        body_pieces(
            [
                ("note", None, None, "été 2024".encode()),
                ("mesh", "scan.ply", "application/x-ply", random_chunks(size, seed=1, sha=sha)),
            ]
        )
    )
    app = make_app(dest, limit_bytes=30 * MB, file_fields={"mesh", "fit"}, text_fields={"note"})
    r = post(app, body)  # an async iterator: sent chunked, with no Content-Length
    assert r.status_code == 200, r.text
    out = r.json()
    mesh = out["files"]["mesh"]
    assert mesh["size"] == size and mesh["disk_size"] == size
    assert mesh["sha256"] == sha.hexdigest() == mesh["disk_sha256"]
    assert mesh["filename"] == "scan.ply" and mesh["content_type"] == "application/x-ply"
    assert mesh["inside"]
    assert out["fields"] == {"note": "été 2024"}
    assert "fit" not in out["files"]
    assert body.yields > 300  # it really was streamed in many pieces
    assert_empty(dest)  # the context manager removed the folder


def _request(pieces: Iterable[bytes], headers: dict[str, str] | None = None, disconnect_after: int | None = None):
    it = iter(pieces)
    sent = 0

    async def receive():
        nonlocal sent
        if disconnect_after is not None and sent >= disconnect_after:
            return {"type": "http.disconnect"}
        try:
            chunk = next(it)
        except StopIteration:
            return {"type": "http.request", "body": b"", "more_body": False}
        sent += 1
        return {"type": "http.request", "body": chunk, "more_body": True}

    h = {"content-type": CTYPE, **(headers or {})}
    scope = {
        "type": "http",
        "method": "POST",
        "path": "/upload",
        "headers": [(k.lower().encode(), v.encode()) for k, v in h.items()],
        "query_string": b"",
    }
    return Request(scope, receive)


def test_50mb_upload_peak_memory_stays_small(dest):
    sha = hashlib.sha256()
    size = 50 * MB
    req = _request(body_pieces([("mesh", "big.bin", None, random_chunks(size, seed=2, sha=sha))]))

    async def go() -> tuple[ReceivedForm, int]:
        tracemalloc.start()
        try:
            form = await receive_form(req, dest, limit_bytes=size + MB, file_fields={"mesh"})
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        return form, peak

    form, peak = asyncio.run(go())
    with form:
        f = form.files["mesh"]
        assert f.size == size == f.path.stat().st_size
        assert f.sha256 == sha.hexdigest()
        assert f.content_type == "application/octet-stream"
    assert peak < 10 * MB, f"peak {peak / MB:.1f} MiB while receiving {size / MB:.0f} MiB"
    assert_empty(dest)


def test_tiny_chunks_and_boundary_lookalikes_in_the_data(dest):
    # file data holding fragments of the delimiter, split at every possible place
    nasty = b"".join(
        [b"\r\n--", BOUNDARY[:10].encode(), b"\r", b"\r\n-", b"\r\n--" + BOUNDARY.encode()[:-1], b"\n--\r\n", b"x"]
    ) * 50 + bytes(range(256))
    body = body_bytes(
        [("a", "a.bin", "application/octet-stream", nasty), ("b", "b.bin", None, b""), ("t", None, None, b"x\r\ny")]
    )
    rng = random.Random(3)
    pieces, i = [], 0
    while i < len(body):
        n = rng.randint(1, 7)
        pieces.append(body[i : i + n])
        i += n

    async def go():
        form = await receive_form(_request(pieces), dest, limit_bytes=MB, file_fields={"a", "b"}, text_fields={"t"})
        try:
            assert form.files["a"].path.read_bytes() == nasty
            assert form.files["a"].sha256 == hashlib.sha256(nasty).hexdigest()
            assert form.files["b"].size == 0 and form.files["b"].path.read_bytes() == b""
            assert form.files["b"].sha256 == hashlib.sha256(b"").hexdigest()
            assert form.fields == {"t": "x\r\ny"}
        finally:
            form.cleanup()

    asyncio.run(go())
    assert_empty(dest)


def test_httpx_multipart_encoding_through_testclient(dest):
    app = make_app(dest, limit_bytes=MB, file_fields={"mesh", "fit"}, text_fields={"name"}, required_files={"mesh"})
    with TestClient(app) as c:
        r = c.post(
            "/upload",
            files={
                "mesh": ("body.obj", b"v 0 0 0\n" * 100, "model/obj"),
                "fit": ("fit.json", b"{}", "application/json"),
            },
            data={"name": "dress"},
        )
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["fields"] == {"name": "dress"}
    assert out["files"]["mesh"]["size"] == 800 and out["files"]["mesh"]["content_type"] == "model/obj"
    assert out["files"]["mesh"]["sha256"] == hashlib.sha256(b"v 0 0 0\n" * 100).hexdigest()
    assert out["files"]["fit"]["filename"] == "fit.json"
    assert_empty(dest)


def test_file_field_without_filename_is_still_a_file(dest):
    app = make_app(dest, limit_bytes=MB, file_fields={"fit"})
    r = post(app, body_bytes([("fit", None, None, b'{"pose": []}')]))
    assert r.status_code == 200
    assert r.json()["files"]["fit"]["filename"] == "" and r.json()["files"]["fit"]["size"] == 12


def test_empty_browser_file_input_counts_as_not_sent(dest):
    body = body_bytes([("mesh", "", "application/octet-stream", b""), ("fit", "f.json", None, b"{}")])
    r = post(make_app(dest, limit_bytes=MB, file_fields={"mesh", "fit"}), body)
    assert r.status_code == 200 and set(r.json()["files"]) == {"fit"}
    r = post(make_app(dest, limit_bytes=MB, file_fields={"mesh", "fit"}, required_files={"mesh"}), body)
    assert assert_problem(r, 422)["field"] == "mesh"
    assert_empty(dest)


@pytest.mark.parametrize(
    "raw, shown",
    [
        ("scan.ply", "scan.ply"),
        ("../../etc/passwd", "passwd"),
        ("C:\\Users\\me\\scan 01.ply", "scan 01.ply"),
        ("dir/sub\\x.npz", "x.npz"),
        ("a\x00b\x1fc\u202e.ply", "abc.ply"),
        ("..", ""),
        ("  spaced.ply  ", "spaced.ply"),
        ("é" * 300, "é" * 255),
    ],
)
def test_sanitise_filename(raw, shown):
    assert sanitise_filename(raw) == shown


def test_client_filename_never_chooses_the_disk_path(dest):
    app = make_app(dest, limit_bytes=MB, file_fields={"mesh"})
    r = post(app, body_bytes([("mesh", "../../../escape.ply", None, b"ply")]))
    assert r.status_code == 200
    assert r.json()["files"]["mesh"]["filename"] == "escape.ply" and r.json()["files"]["mesh"]["inside"]
    assert not (dest.parent / "escape.ply").exists() and not (dest / "escape.ply").exists()


def test_cleanup_and_context_managers(dest):
    body = body_bytes([("mesh", "m.ply", None, b"abc")])

    async def go():
        form = await receive_form(_request([body]), dest, limit_bytes=MB, file_fields={"mesh"})
        assert form.directory.parent == dest and form.files["mesh"].path.exists()
        form.cleanup()
        assert not form.directory.exists()
        form.cleanup()  # idempotent
        async with await receive_form(_request([body]), dest, limit_bytes=MB, file_fields={"mesh"}) as f2:
            assert f2.files["mesh"].path.read_bytes() == b"abc"
        assert not f2.directory.exists()
        with await receive_form(_request([body]), dest, limit_bytes=MB, file_fields={"mesh"}) as f3:
            pass
        assert not f3.directory.exists()

    asyncio.run(go())
    assert_empty(dest)


def test_dest_dir_is_created(tmp_path):
    d = tmp_path / "not" / "yet"

    async def go():
        body = body_bytes([("mesh", "m", None, b"1")])
        async with await receive_form(_request([body]), d, limit_bytes=MB, file_fields={"mesh"}) as f:
            assert f.directory.parent == d

    asyncio.run(go())
    assert_empty(d)


# ---- refusals ----------------------------------------------------------------------------------


def test_declared_content_length_over_the_limit_is_refused_before_reading(dest):
    body = Counted(body_pieces([("mesh", "m.ply", None, random_chunks(2 * MB, seed=4))]))
    app = make_app(dest, limit_bytes=MB, file_fields={"mesh"})
    r = post(app, body, headers={"Content-Length": str(2 * MB + 500)})
    p = assert_problem(r, 413)
    assert str(MB) in p["accepted"]
    assert body.sent == 0, "the body was read"
    assert_empty(dest)


def test_streamed_body_over_the_limit_is_refused_at_once(dest):
    limit = 3 * MB
    body = Counted(body_pieces([("mesh", "m.ply", None, random_chunks(20 * MB, seed=5))]))
    app = make_app(dest, limit_bytes=limit, file_fields={"mesh"})
    r = post(app, body)  # no Content-Length
    assert_problem(r, 413)
    assert limit < body.sent <= limit + 64 * 1024, body.sent  # stopped at the first chunk over the limit
    assert_empty(dest)


def test_lying_content_length_is_caught_while_streaming(dest):
    limit = MB
    body = Counted(body_pieces([("mesh", "m.ply", None, random_chunks(4 * MB, seed=6))]))
    r = post(make_app(dest, limit_bytes=limit, file_fields={"mesh"}), body, headers={"Content-Length": "1000"})
    assert_problem(r, 413)
    assert body.sent <= limit + 64 * 1024
    assert_empty(dest)


def test_body_of_exactly_the_limit_is_accepted(dest):
    body = body_bytes([("mesh", "m.ply", None, b"z" * 1000)])
    r = post(make_app(dest, limit_bytes=len(body), file_fields={"mesh"}), body)
    assert r.status_code == 200
    r = post(make_app(dest, limit_bytes=len(body) - 1, file_fields={"mesh"}), body)
    assert_problem(r, 413)
    assert_empty(dest)


@pytest.mark.parametrize(
    "ctype",
    [
        "application/json",
        "application/x-www-form-urlencoded",
        "multipart/form-data",
        "multipart/form-data; boundary=",
        "multipart/mixed; boundary=abc",
        "text/plain; boundary=abc",
        "multipart/form-data; boundary=" + "b" * 300,
        None,
    ],
)
def test_wrong_content_type_is_415(dest, ctype):
    app = make_app(dest, limit_bytes=MB, file_fields={"mesh"})
    body = body_bytes([("mesh", "m.ply", None, b"abc")])

    async def go():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as c:
            req = c.build_request("POST", "/upload", content=body)
            if ctype is None:
                req.headers.pop("content-type", None)
            else:
                req.headers["content-type"] = ctype
            return await c.send(req)

    p = assert_problem(asyncio.run(go()), 415)
    assert "multipart/form-data" in p["accepted"]
    assert_empty(dest)


def test_content_type_is_case_insensitive_and_quoted_boundary_works(dest):
    body = body_bytes([("mesh", "m.ply", None, b"abc")])
    r = post(
        make_app(dest, limit_bytes=MB, file_fields={"mesh"}),
        body,
        headers={"Content-Type": f'Multipart/Form-Data; charset=utf-8; boundary="{BOUNDARY}"'},
    )
    assert r.status_code == 200, r.text


def test_unknown_field_is_422_naming_the_accepted_ones(dest):
    big = random_chunks(2 * MB, seed=7)
    body = body_pieces([("mesh", "m.ply", None, big), ("colour", None, None, b"red")])
    app = make_app(dest, limit_bytes=10 * MB, file_fields={"mesh", "fit"}, text_fields={"name"})
    p = assert_problem(post(app, Counted(body)), 422)
    assert "'colour'" in p["detail"] and p["field"] == "colour"
    for name in ("'mesh'", "'fit'", "'name'"):
        assert name in p["accepted"]
    assert_empty(dest)  # the 2 MB already written is gone


def test_same_file_field_twice_is_422(dest):
    body = body_bytes([("mesh", "a.ply", None, b"1" * 70000), ("mesh", "b.ply", None, b"2")])
    p = assert_problem(post(make_app(dest, limit_bytes=MB, file_fields={"mesh"}), body), 422)
    assert "more than once" in p["detail"] and p["field"] == "mesh"
    assert_empty(dest)


def test_same_text_field_twice_is_422(dest):
    body = body_bytes([("name", None, None, b"a"), ("name", None, None, b"b")])
    p = assert_problem(post(make_app(dest, limit_bytes=MB, file_fields={"mesh"}, text_fields={"name"}), body), 422)
    assert "more than once" in p["detail"]
    assert_empty(dest)


def test_missing_required_files_are_422(dest):
    body = body_bytes([("fit", "f.json", None, b"{}")])
    app = make_app(dest, limit_bytes=MB, file_fields={"mesh", "fit", "extra"}, required_files={"mesh", "extra"})
    p = assert_problem(post(app, body), 422)
    assert "'mesh'" in p["detail"] and "'extra'" in p["detail"]
    assert_empty(dest)


def test_text_field_over_64k_is_413(dest):
    body = body_bytes([("mesh", "m", None, b"x"), ("note", None, None, b"a" * (TEXT_FIELD_LIMIT + 1))])
    app = make_app(dest, limit_bytes=MB, file_fields={"mesh"}, text_fields={"note"})
    p = assert_problem(post(app, body), 413)
    assert p["field"] == "note"
    assert_empty(dest)
    body = body_bytes([("note", None, None, b"a" * TEXT_FIELD_LIMIT)])
    r = post(app, body)
    assert r.status_code == 200 and len(r.json()["fields"]["note"]) == TEXT_FIELD_LIMIT


def test_text_field_not_utf8_is_422(dest):
    body = body_bytes([("note", None, None, b"\xff\xfe")])
    p = assert_problem(post(make_app(dest, limit_bytes=MB, file_fields={"m"}, text_fields={"note"}), body), 422)
    assert "UTF-8" in p["detail"]
    assert_empty(dest)


def _malformed_bodies() -> dict[str, bytes]:
    good = body_bytes([("mesh", "m.ply", None, b"abc" * 1000)])
    no_disp = f"--{BOUNDARY}\r\nContent-Type: text/plain\r\n\r\nabc\r\n--{BOUNDARY}--\r\n".encode()
    no_name = f'--{BOUNDARY}\r\nContent-Disposition: form-data; filename="a"\r\n\r\nabc\r\n--{BOUNDARY}--\r\n'
    attach = f'--{BOUNDARY}\r\nContent-Disposition: attachment; name="mesh"\r\n\r\nabc\r\n--{BOUNDARY}--\r\n'
    return {
        "garbage": b"this is not multipart at all",
        "wrong boundary": good.replace(BOUNDARY.encode(), b"other-boundary-xyz"),
        "truncated in data": good[: len(good) // 2],
        "truncated before closing": good[: -len(f"--{BOUNDARY}--\r\n")],
        "truncated in headers": good[:30],
        "empty": b"",
        "no content-disposition": no_disp,
        "no name": no_name.encode(),
        "not form-data": attach.encode(),
        "bad header line": f"--{BOUNDARY}\r\nnot a header\r\n\r\nabc\r\n--{BOUNDARY}--\r\n".encode(),
    }


@pytest.mark.parametrize("case", list(_malformed_bodies()))
def test_malformed_body_is_400(dest, case):
    body = _malformed_bodies()[case]
    p = assert_problem(post(make_app(dest, limit_bytes=MB, file_fields={"mesh"}), body), 400)
    assert p["accepted"]
    assert_empty(dest)


def test_bad_content_length_is_400(dest):
    body = body_bytes([("mesh", "m", None, b"x")])
    app = make_app(dest, limit_bytes=MB, file_fields={"mesh"})

    async def go():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as c:
            req = c.build_request("POST", "/upload", content=body, headers={"Content-Type": CTYPE})
            req.headers["content-length"] = "12abc"
            return await c.send(req)

    assert_problem(asyncio.run(go()), 400)
    assert_empty(dest)


def test_client_disconnect_leaves_nothing(dest):
    pieces = list(body_pieces([("mesh", "m.ply", None, random_chunks(MB, seed=8))]))
    req = _request(pieces, disconnect_after=5)
    with pytest.raises(ClientDisconnect):
        asyncio.run(receive_form(req, dest, limit_bytes=10 * MB, file_fields={"mesh"}))
    assert_empty(dest)


def test_programming_errors():
    async def go(**kw):
        await receive_form(_request([b""]), Path("/nonexistent-never-created"), **kw)

    with pytest.raises(ValueError, match="limit_bytes"):
        asyncio.run(go(limit_bytes=0, file_fields={"a"}))
    with pytest.raises(ValueError, match="both"):
        asyncio.run(go(limit_bytes=1, file_fields={"a"}, text_fields={"a"}))
    with pytest.raises(ValueError, match="required"):
        asyncio.run(go(limit_bytes=1, file_fields={"a"}, required_files={"b"}))
    assert not Path("/nonexistent-never-created").exists()
