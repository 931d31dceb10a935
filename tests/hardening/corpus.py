"""A corpus of hostile inputs, generated here (no binary files are committed): truncated and garbage
PLY/OBJ/npz, NaN/Inf coordinates, meshes declaring ten million faces, zip bombs (a high ratio, a lying
size, many members), zip entries with ``../`` and absolute paths, pickled object arrays in npz, poses
of the wrong length, deeply nested JSON, wrong content types and bodies over the size limits.

Each :class:`Case` is one HTTP request: an upload to a multipart route (scans: ``file``, or ``mesh``
with ``fit``; pose sequences: ``poses``), or a JSON body (posing on demand, job creation, subjects).
:func:`build_corpus` makes them from one valid scan (a `fite synth` npz), which also gives the valid
parts that go with a hostile one (a good fit with a hostile mesh, and so on).
"""

from __future__ import annotations

import functools
import io
import json
import struct
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Route templates, filled by the test with the live service's ids.
SCANS = "/v1/outfits/{outfit}/scans"
POSES = "/v1/avatars/{avatar}/animations/upload"
POSE = "/v1/avatars/{avatar}/pose"
TEMPLATE = "/v1/outfits/{outfit}/template-jobs"
SUBJECTS = "/v1/subjects"
AVATARS = "/v1/avatars"

FileField = tuple[str, bytes, str]  # file name, content, content type


@dataclass(frozen=True)
class Case:
    """One hostile request.

    Attributes:
        name: what it is, in words (the test's id).
        route: a route template (:data:`SCANS`, ...), filled with ids by the test.
        files: multipart file parts (field -> (file name, bytes, content type)).
        data: multipart text fields.
        body: a raw request body (JSON routes, and wrong content types).
        content_type: the Content-Type of ``body``.
        chunked: send ``body`` (or the multipart body) without a Content-Length.
        expect: the acceptable statuses (all 4xx).
    """

    name: str
    route: str
    files: dict[str, FileField] = field(default_factory=dict)
    data: dict[str, str] = field(default_factory=dict)
    body: bytes | None = None
    content_type: str = "application/json"
    chunked: bool = False
    expect: tuple[int, ...] = (422,)
    method: str = "POST"


# ---------------------------------------------------------------------------------------------- builders
def npz_bytes(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def zip_bytes(members: list[tuple[str, bytes]], compression: int = zipfile.ZIP_DEFLATED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression) as zf:
        for name, data in members:
            zf.writestr(zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0)), data, compress_type=compression)
    return buf.getvalue()


BOMB_BYTES = 256 * 2**20  # what the zip bombs unpack to (their zips are about 250 KiB)


@functools.lru_cache(maxsize=4)
def zip_bomb(unpacked_bytes: int = BOMB_BYTES) -> bytes:
    """One deflated member of ``unpacked_bytes`` zeros (a ratio of about 1000:1), built in pieces."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf, zf.open("scan.npz", "w", force_zip64=True) as dst:
        chunk = bytes(1 << 20)
        for _ in range(unpacked_bytes >> 20):
            dst.write(chunk)
    return buf.getvalue()


def lying_zip_bomb(real_bytes: int = BOMB_BYTES, declared: int = 1000) -> bytes:
    """A member whose headers declare ``declared`` bytes while its deflated data unpacks to ``real_bytes``."""
    data = bytearray(zip_bomb(real_bytes))
    # the local header (offset 22: uncompressed size) and the central directory entry (offset 24)
    local = data.find(b"PK\x03\x04")
    central = data.find(b"PK\x01\x02")
    for offset in (local + 22, central + 24):
        if data[offset : offset + 4] != b"\xff\xff\xff\xff":  # not a zip64 placeholder
            data[offset : offset + 4] = struct.pack("<I", declared)
    # zip64 extra fields carry the real sizes: overwrite them too
    for marker in (b"\x01\x00\x10\x00", b"\x01\x00\x18\x00", b"\x01\x00\x08\x00"):
        start = 0
        while (at := data.find(marker, start)) >= 0:
            data[at + 4 : at + 12] = struct.pack("<Q", declared)
            start = at + 4
    return bytes(data)


def npy_header_bomb(key: str, shape: tuple[int, ...]) -> bytes:
    """An npz whose member ``key`` declares ``shape`` (terabytes) while holding a few bytes."""
    header = {"descr": "<f4", "fortran_order": False, "shape": shape}
    text = repr(header).encode("latin-1")
    text += b" " * (64 - (10 + len(text) + 1) % 64) + b"\n"
    npy = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text + b"\x00" * 16
    return zip_bytes([(f"{key}.npy", npy)], zipfile.ZIP_STORED)


def pickled_npz(key: str) -> bytes:
    """An npz whose member ``key`` is an object array (its data a pickle)."""
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    return zip_bytes([(f"{key}.npy", buf.getvalue())])


def ply_header(vertices: int, faces: int, fmt: str = "binary_little_endian") -> bytes:
    return (
        f"ply\nformat {fmt} 1.0\nelement vertex {vertices}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {faces}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()


def binary_ply(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    rows = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", 3)])
    rows["n"], rows["i"] = 3, faces
    return ply_header(len(vertices), len(faces)) + vertices.astype("<f4").tobytes() + rows.tobytes()


def obj_text(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in vertices.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces.tolist()]
    return ("\n".join(lines) + "\n").encode()


def multipart_text(fields: dict[str, str], boundary: str = "hardening") -> tuple[bytes, str]:
    """A multipart/form-data body of text fields only (and its Content-Type)."""
    parts = [
        f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode() for k, v in fields.items()
    ]
    return b"".join(parts) + f"--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


def nested_json(depth: int, inner: str = "0") -> bytes:
    return ("[" * depth + inner + "]" * depth).encode()


def write_ten_million_face_ply(path: Path, faces: int = 10_000_000) -> Path:
    """A real binary PLY of ``faces`` faces (about 130 MB), streamed to ``path`` in blocks."""
    vertices = faces // 2 + 2
    block = 1 << 20
    with open(path, "wb") as f:
        f.write(ply_header(vertices, faces))
        for start in range(0, vertices, block):
            n = min(block, vertices - start)
            f.write(np.random.default_rng(start).random((n, 3), dtype=np.float32).tobytes())
        for start in range(0, faces, block):
            n = min(block, faces - start)
            rows = np.empty(n, dtype=[("n", "u1"), ("i", "<i4", 3)])
            rows["n"] = 3
            rows["i"] = (np.arange(start, start + n)[:, None] + np.arange(3)) % vertices
            f.write(rows.tobytes())
    return path


# ---------------------------------------------------------------------------------------------- the corpus
def _valid_parts(scan_npz: Path) -> dict[str, bytes | np.ndarray]:
    with np.load(scan_npz) as z:
        arrays = {k: z[k] for k in z.files}
    fit = {"pose": arrays["pose"].astype(float).tolist(), "transl": arrays["transl"].astype(float).tolist()}
    return {
        "arrays": arrays,
        "npz": scan_npz.read_bytes(),
        "ply": binary_ply(arrays["scan_v"], arrays["scan_f"]),
        "obj": obj_text(arrays["scan_v"], arrays["scan_f"]),
        "fit": json.dumps(fit).encode(),
    }


def scan_cases(scan_npz: Path, upload_limit_bytes: int) -> Iterator[Case]:
    parts = _valid_parts(scan_npz)
    arrays: dict[str, np.ndarray] = parts["arrays"]  # type: ignore[assignment]
    good_npz: bytes = parts["npz"]  # type: ignore[assignment]
    good_fit = ("fit.json", parts["fit"], "application/json")
    good_ply = ("mesh.ply", parts["ply"], "application/octet-stream")
    octet = "application/octet-stream"

    def file(name: str, filename: str, data: bytes, expect: tuple[int, ...] = (422,)) -> Case:
        return Case(f"scan file: {name}", SCANS, files={"file": (filename, data, octet)}, expect=expect)

    def mesh(name: str, filename: str, data: bytes, expect: tuple[int, ...] = (422,)) -> Iterator[Case]:
        """The mesh with a fit, and the same mesh sent alone (a scan without a fit: its own reader)."""
        yield Case(f"scan mesh: {name}", SCANS, files={"mesh": (filename, data, octet), "fit": good_fit}, expect=expect)
        yield Case(f"bare scan mesh: {name}", SCANS, files={"mesh": (filename, data, octet)}, expect=expect)

    def fit(name: str, filename: str, data: bytes) -> Case:
        return Case(f"scan fit: {name}", SCANS, files={"mesh": good_ply, "fit": (filename, data, octet)})

    def changed(**over: np.ndarray) -> bytes:
        return npz_bytes(**{**arrays, **over})

    nan_points = arrays["scan_pc"].copy()
    nan_points[7] = np.nan
    inf_verts = arrays["scan_v"].astype(np.float64)
    inf_verts[3, 1] = np.inf
    yield file("garbage bytes", "scan.npz", bytes(range(256)) * 40)
    yield file("empty", "scan.npz", b"")
    yield file("truncated npz", "scan.npz", good_npz[: len(good_npz) // 2])
    yield file("a pickle renamed .npz", "scan.npz", b"\x80\x04\x95" + b"\x00" * 64)
    yield file("NaN in the points", "scan.npz", changed(scan_pc=nan_points))
    yield file("Inf in the vertices", "scan.npz", changed(scan_v=inf_verts))
    yield file("pose of 69 values", "scan.npz", changed(pose=arrays["pose"][:69]))
    yield file("pose of 75 values", "scan.npz", changed(pose=np.zeros(75)))
    yield file("transl of 2 values", "scan.npz", changed(transl=np.zeros(2)))
    yield file("faces out of range", "scan.npz", changed(scan_f=arrays["scan_f"] + 10**6))
    yield file("pickled object array", "scan.npz", pickled_npz("scan_v"))
    yield file("npy header declaring 4 TB", "scan.npz", npy_header_bomb("scan_v", (10**12, 3)), (413, 422))
    yield file("wrong suffix", "scan.stl", good_npz)
    yield file("no suffix", "scan", good_npz)
    yield file("garbage zip", "scans.zip", b"PK\x03\x04" + b"\xff" * 500)
    yield file("zip bomb, ratio 1000:1", "scans.zip", zip_bomb(), (413, 422))
    yield file("zip bomb, lying sizes", "scans.zip", lying_zip_bomb(), (413, 422))
    many = zip_bytes([(f"f{i:04d}.npz", b"x") for i in range(1500)], zipfile.ZIP_STORED)
    yield file("zip of 1500 members", "scans.zip", many, (413, 422))
    yield file("zip entry ../", "scans.zip", zip_bytes([("../evil.npz", good_npz)]))
    yield file("zip entry a/../../", "scans.zip", zip_bytes([("a/../../evil.npz", good_npz)]))
    yield file("zip entry absolute path", "scans.zip", zip_bytes([("/tmp/evil.npz", good_npz)]))
    yield file("zip entry drive letter", "scans.zip", zip_bytes([("C:evil.npz", good_npz)]))
    yield file("zip with a non-npz member", "scans.zip", zip_bytes([("a.npz", good_npz), ("run.sh", b"rm -rf /")]))
    yield file("zip holding a bad npz", "scans.zip", zip_bytes([("a.npz", good_npz), ("b.npz", b"garbage")]))
    yield file("zip in a zip", "scans.zip", zip_bytes([("a.npz", zip_bytes([("in.npz", good_npz)]))]))

    v, f = arrays["scan_v"], arrays["scan_f"]
    nan_v = v.astype(np.float64)
    nan_v[0, 0] = np.nan
    yield from mesh("garbage PLY", "mesh.ply", b"ply\n" + bytes(range(256)) * 8)
    yield from mesh("not a PLY at all", "mesh.ply", b"hello")
    yield from mesh("truncated binary PLY", "mesh.ply", parts["ply"][: len(parts["ply"]) // 3])  # type: ignore[index]
    yield from mesh("PLY header only", "mesh.ply", ply_header(len(v), len(f)))
    yield from mesh(
        "PLY declaring 10M faces", "mesh.ply", ply_header(5_000_002, 10_000_000) + b"\x00" * 4096, (413, 422)
    )
    yield from mesh("PLY declaring -1 vertices", "mesh.ply", ply_header(-1, 1))
    yield from mesh("PLY with a NaN vertex", "mesh.ply", binary_ply(nan_v, f))
    yield from mesh("PLY with faces out of range", "mesh.ply", binary_ply(v, f + len(v)))
    yield from mesh("OBJ with a NaN vertex", "mesh.obj", obj_text(nan_v, f))
    inf_v = v.astype(np.float64)
    inf_v[5, 2] = np.inf
    yield from mesh("OBJ with an Inf vertex", "mesh.obj", obj_text(inf_v, f))
    yield from mesh("binary garbage as OBJ", "mesh.obj", b"\x00\x01\x02" * 300)
    yield from mesh("OBJ face index 0", "mesh.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n")
    yield from mesh("OBJ of 10M faces declared", "mesh.obj", b"v 0 0 0\n" + b"f 1 1 1\n" * 10 + b"\n", (413, 422))
    yield from mesh("a mesh of a few cm (units)", "mesh.ply", binary_ply(v * 0.01, f))
    yield from mesh("wrong suffix", "mesh.stl", parts["ply"])  # type: ignore[arg-type]
    yield Case("bare scan: unknown units", SCANS, files={"mesh": good_ply}, data={"units": "furlong"})
    yield Case("bare scan: unknown up axis", SCANS, files={"mesh": good_ply}, data={"up": "w"})
    yield Case("scan: units sent with a fit", SCANS, files={"mesh": good_ply, "fit": good_fit}, data={"units": "mm"})
    no_normals = (
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    yield Case(
        "bare scan: points without normals",
        SCANS,
        files={"mesh": ("p.ply", no_normals + b"0 0 0\n1 0 0\n0 1 0\n", octet)},
    )
    body, ctype = multipart_text({"split": "train"})
    yield Case("scan: nothing sent", SCANS, body=body, content_type=ctype)
    yield Case("scan: split with a NUL", SCANS, files={"file": ("s.npz", good_npz, octet)}, data={"split": "tr\x00ain"})
    yield Case("scan: bad split", SCANS, files={"file": ("s.npz", good_npz, octet)}, data={"split": "../x"})

    fit_of = json.loads(parts["fit"])  # type: ignore[arg-type]
    yield fit("pose of 69 values", "fit.json", json.dumps({**fit_of, "pose": fit_of["pose"][:69]}).encode())
    yield fit("NaN in the pose", "fit.json", json.dumps({**fit_of, "pose": [float("nan")] * 72}).encode())
    yield fit(
        "1e400 in the transl",
        "fit.json",
        b'{"pose": ' + json.dumps([0] * 72).encode() + b', "transl": [1e400, 0, 0]}',
    )
    yield fit("deeply nested JSON", "fit.json", nested_json(100_000))
    yield fit("JSON of the wrong type", "fit.json", b'"a string"')
    yield fit("not UTF-8", "fit.json", b"\xff\xfe{\x00")
    yield fit("pickled object array", "fit.npz", pickled_npz("pose"))
    yield fit("npz pose of 69", "fit.npz", npz_bytes(pose=np.zeros(69), transl=np.zeros(3)))
    yield fit("garbage npz", "fit.npz", b"garbage")


def pose_cases() -> Iterator[Case]:
    octet = "application/octet-stream"

    def poses(name: str, filename: str, data: bytes, expect: tuple[int, ...] = (422,)) -> Case:
        return Case(
            f"poses: {name}", POSES, files={"poses": (filename, data, octet)}, data={"outfit": "skirt"}, expect=expect
        )

    frame = np.zeros(72)
    yield poses("JSON frames of 69 values", "p.json", json.dumps({"poses": [[0.0] * 69] * 3}).encode())
    yield poses("JSON frames of mixed lengths", "p.json", json.dumps({"poses": [[0.0] * 72, [0.0] * 71]}).encode())
    yield poses("JSON with NaN", "p.json", json.dumps({"poses": [[float("nan")] * 72]}).encode())
    yield poses("JSON with Infinity", "p.json", json.dumps({"poses": [[float("inf")] * 72]}).encode())
    yield poses("JSON deeply nested", "p.json", nested_json(100_000))
    yield poses("JSON empty", "p.json", b"")
    yield poses("JSON no frames", "p.json", b'{"poses": []}')
    yield poses(
        "AMASS npz poses of 60",
        "p.npz",
        npz_bytes(poses=np.zeros((4, 60)), trans=np.zeros((4, 3)), mocap_framerate=np.array(30.0)),
    )
    yield poses(
        "AMASS npz trans of 2",
        "p.npz",
        npz_bytes(poses=np.zeros((4, 156)), trans=np.zeros((4, 2)), mocap_framerate=np.array(30.0)),
    )
    yield poses("npz with NaN", "p.npz", npz_bytes(poses=np.full((2, 72), np.nan), trans=np.zeros((2, 3))))
    yield poses("npz pickled object array", "p.npz", pickled_npz("poses"))
    yield poses("npz header declaring 4 TB", "p.npz", npy_header_bomb("poses", (10**12, 72)), (413, 422))
    yield poses("garbage npz", "p.npz", b"\x00" * 100)
    yield poses("truncated npz", "p.npz", npz_bytes(poses=np.zeros((50, 72)), trans=np.zeros((50, 3)))[:300])
    frame_npz = npz_bytes(pose=frame, transl=np.zeros(3))
    yield poses("frames zip entry ../", "p.zip", zip_bytes([("../f0.npz", frame_npz)]))
    yield poses("frames zip entry absolute", "p.zip", zip_bytes([("/f0.npz", frame_npz)]))
    yield poses(
        "frames zip of 69-value poses",
        "p.zip",
        zip_bytes([("f0.npz", npz_bytes(pose=np.zeros(69), transl=np.zeros(3)))]),
    )
    yield poses("frames zip bomb", "p.zip", zip_bomb(), (413, 422))
    yield poses("wrong suffix", "p.txt", b"0 0 0")
    yield Case(
        "poses: unknown outfit", POSES, files={"poses": ("p.json", b'{"poses": [[0]]}', octet)}, data={"outfit": "nope"}
    )
    body, ctype = multipart_text({"outfit": "skirt"})
    yield Case("poses: missing file", POSES, body=body, content_type=ctype)
    good = json.dumps({"poses": [[0.0] * 72]}).encode()
    yield Case(
        "poses: webhook_url with a NUL",
        POSES,
        files={"poses": ("p.json", good, octet)},
        data={"outfit": "skirt", "webhook_url": "https://example.com/\x00"},
    )


def json_cases() -> Iterator[Case]:
    def body(name: str, route: str, value: object | bytes, expect: tuple[int, ...] = (422,), **kw) -> Case:
        data = value if isinstance(value, bytes) else json.dumps(value).encode()
        return Case(f"json: {name}", route, body=data, expect=expect, **kw)

    yield body("pose of 69 values", POSE, {"outfit": "skirt", "poses": [[0.0] * 69]})
    yield body("pose of 73 values", POSE, {"outfit": "skirt", "poses": [[0.0] * 73]})
    yield body("transl of 2 values", POSE, {"outfit": "skirt", "poses": [[0.0] * 72], "transl": [[0, 0]]})
    yield body("NaN in a pose", POSE, b'{"outfit": "skirt", "poses": [[NaN' + b", 0" * 71 + b"]]}")
    yield body("Infinity in a pose", POSE, b'{"outfit": "skirt", "poses": [[Infinity' + b", 0" * 71 + b"]]}")
    yield body("1e400 in a pose", POSE, b'{"outfit": "skirt", "poses": [[1e400' + b", 0" * 71 + b"]]}")
    yield body("100 poses", POSE, {"outfit": "skirt", "poses": [[0.0] * 72] * 100})
    yield body("no poses", POSE, {"outfit": "skirt", "poses": []})
    yield body("deeply nested poses", POSE, b'{"outfit": "skirt", "poses": ' + nested_json(20_000) + b"}", (400, 422))
    yield body("deeply nested body", SUBJECTS, nested_json(30_000), (400, 422))
    yield body("nested objects", TEMPLATE, ('{"a":' * 10_000 + "1" + "}" * 10_000).encode(), (400, 422))
    yield body("not UTF-8", SUBJECTS, b'{"name": "\xff\xfe"}', (400, 422))
    yield body("not JSON", SUBJECTS, b"{name: 1", (400, 422))
    yield body("a name with NUL", SUBJECTS, {"name": "a\x00b", "body": "default"})
    yield body("an outfit name with NUL", "/v1/subjects/{subject}/outfits", {"name": "o\x00"})
    yield body("an idempotent job with a NUL webhook", TEMPLATE, {"preset": "tiny", "webhook_url": "http://a/\x00"})
    yield Case("url: a NUL in an id", "/v1/subjects/a%00b", method="GET")
    yield Case("url: a NUL in a query", "/v1/jobs?target_id=%00", method="GET")
    yield Case("url: a NUL in a DELETE", "/v1/scans/%00", method="DELETE")
    yield body("steps of 10^30", TEMPLATE, b'{"preset": "tiny", "steps": 1000000000000000000000000000000}')
    yield body("unknown body model", SUBJECTS, {"name": "x", "body": "../../etc/passwd"})
    yield body("webhook to a file URL", TEMPLATE, {"preset": "tiny", "webhook_url": "file:///etc/passwd"})
    yield body("wrong content type", SUBJECTS, b"name=x&body=default", content_type="application/x-www-form-urlencoded")
    yield body("text/plain JSON", SUBJECTS, b'{"name": "x", "body": "nope"}', content_type="text/plain")


def limit_cases(upload_limit_bytes: int, json_limit_bytes: int) -> Iterator[Case]:
    big = b"\x00" * (upload_limit_bytes + 1024)
    octet = "application/octet-stream"
    yield Case("oversized scan upload", SCANS, files={"file": ("s.npz", big, octet)}, expect=(413,))
    yield Case(
        "oversized scan upload, chunked", SCANS, files={"file": ("s.npz", big, octet)}, chunked=True, expect=(413,)
    )
    yield Case(
        "oversized mesh upload",
        SCANS,
        files={"mesh": ("m.ply", big, octet), "fit": ("f.json", b"{}", octet)},
        expect=(413,),
    )
    yield Case(
        "oversized pose upload", POSES, files={"poses": ("p.npz", big, octet)}, data={"outfit": "skirt"}, expect=(413,)
    )
    yield Case(
        "oversized pose upload, chunked",
        POSES,
        files={"poses": ("p.npz", big, octet)},
        data={"outfit": "skirt"},
        chunked=True,
        expect=(413,),
    )
    padding = json.dumps({"name": "x" * (json_limit_bytes + 10), "body": "default"}).encode()
    yield Case("oversized JSON body", SUBJECTS, body=padding, expect=(413,))
    yield Case("oversized JSON body, chunked", SUBJECTS, body=padding, chunked=True, expect=(413,))
    yield Case(
        "oversized JSON poses",
        POSE,
        body=json.dumps({"outfit": "skirt", "poses": [[0.123456789] * 72] * 400}).encode(),
        expect=(413,),
    )
    yield Case("JSON sent to an upload route", SCANS, body=b'{"file": "x"}', expect=(415,))
    yield Case(
        "multipart without a boundary", SCANS, body=b"--x\r\n", content_type="multipart/form-data", expect=(415,)
    )
    yield Case(
        "multipart truncated",
        SCANS,
        body=b'--b\r\nContent-Disposition: form-data; name="file"; filename="a.npz"\r\n\r\nabc',
        content_type="multipart/form-data; boundary=b",
        expect=(400,),
    )
    yield Case("multipart unknown field", SCANS, files={"evil": ("e.npz", b"x", octet)})
    yield Case("multipart to a JSON route", SUBJECTS, files={"file": ("s.npz", b"x" * 100, octet)}, expect=(422,))


def build_corpus(scan_npz: Path, upload_limit_bytes: int, json_limit_bytes: int) -> list[Case]:
    """Every case (about a hundred), from one valid scan npz."""
    return [
        *scan_cases(scan_npz, upload_limit_bytes),
        *pose_cases(),
        *json_cases(),
        *limit_cases(upload_limit_bytes, json_limit_bytes),
    ]
