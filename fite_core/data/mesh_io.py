"""Meshes and point clouds in and out: PLY/OBJ meshes (read through trimesh, then validated) and
binary little-endian PLY point clouds with normals (``x y z nx ny nz``, float32).

Dimension legend: V vertices, F faces, N points.

Accepted mesh files: ``.ply`` (ASCII or binary) and ``.obj`` (text; polygons are triangulated). The
file is parsed without trimesh's processing, then :func:`fite_core.data.validate.validate_mesh`
checks it (finite, indices in range, not degenerate, a person's size in metres, closed) and applies
the repairs of :mod:`fite_core.data.repair` when they provably close it; the repairs are listed in
:attr:`LoadedMesh.repairs`.
"""

from __future__ import annotations

import io
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float, Int

from fite_core.atomic import atomic_open
from fite_core.data.validate import MeshCheckConfig, check_normals, check_vectors, validate_mesh
from fite_core.errors import InvalidInputError, ResourceLimitError, ShapeError

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".ply", ".obj")
MESH_ACCEPTED = "a triangle mesh as .ply (ASCII or binary) or .obj (text)"
POINTS_ACCEPTED = "a PLY point cloud with float properties x y z nx ny nz on its vertex element"
_PLY_POINT_FIELDS = ("x", "y", "z", "nx", "ny", "nz")
_PLY_TYPES = {
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
    "uchar": "u1",
    "uint8": "u1",
    "char": "i1",
    "int8": "i1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
}


@dataclass(frozen=True, eq=False)
class LoadedMesh:
    """A validated triangle mesh read from a file.

    Attributes:
        vertices: float64 vertices (after repair).
        faces: int64 triangles (after repair).
        repairs: what was repaired, in words (empty when nothing was).
        watertight: whether the mesh is closed.
        size: largest bounding-box side.
        source: the file it came from.
    """

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    repairs: tuple[str, ...]
    watertight: bool
    size: float
    source: str


@dataclass(frozen=True, eq=False)
class PointCloud:
    """Points with unit normals (an animation frame, a resampled scan)."""

    points: Float[np.ndarray, "N 3"]
    normals: Float[np.ndarray, "N 3"]


def _parse_with_trimesh(data: bytes, file_type: str, source: str) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    if file_type == "obj":
        if b"\x00" in data:
            raise InvalidInputError("cannot be parsed as OBJ: binary data, not text", MESH_ACCEPTED, source)
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            text = data.decode("latin-1")
        data = text.encode("utf-8")
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=file_type, process=False)
        if isinstance(loaded, trimesh.Scene):
            parts = loaded.dump() if loaded.geometry else []
            meshes = [g for g in parts if isinstance(g, trimesh.Trimesh)]
            if meshes:
                loaded = meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)
            elif parts:
                loaded = parts[0]
    except IndexError as err:
        raise InvalidInputError(
            f"face index out of range ({err})", "face indices that name existing vertices", source
        ) from None
    except Exception as err:  # trimesh raises many types on malformed files
        raise InvalidInputError(
            f"cannot be parsed as {file_type.upper()} ({type(err).__name__}: {err})", MESH_ACCEPTED, source
        ) from None
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3), dtype=np.int64)))
    if vertices.shape[0] == 0:
        raise InvalidInputError(
            f"no vertices found: the file is empty or not a {file_type.upper()} mesh", MESH_ACCEPTED, source
        )
    return vertices, faces.reshape(-1, 3) if faces.size else np.zeros((0, 3), dtype=np.int64)


PLY_HEADER_MAX_BYTES = 64 * 1024
_PLY_LIST_MIN_ITEMS = 3  # a face lists at least three vertices


def _ply_header_words(data: bytes, end: int) -> Iterator[tuple[str, list[str]]]:
    """The PLY header's lines after ``ply`` up to ``end_header`` (at ``end``), each with its words;
    blank, ``comment`` and ``obj_info`` lines left out."""
    for line in data[:end].decode("ascii", errors="replace").splitlines()[1:]:
        words = line.split()
        if words and words[0] not in ("comment", "obj_info"):
            yield line, words


def _ply_body_start(data: bytes, end: int) -> int:
    """Where the body starts: after the newline that ends the ``end_header`` line at ``end``."""
    newline = data.find(b"\n", end)
    return len(data) if newline < 0 else newline + 1


def _ply_declared(data: bytes, source: str) -> tuple[str, dict[str, int], int, int]:
    """Format, element counts, the least body size the header implies, and where the body starts."""
    end = data.find(b"end_header", 0, PLY_HEADER_MAX_BYTES)
    if not data.startswith(b"ply") or end < 0:
        raise InvalidInputError(
            f"cannot be parsed as PLY (no 'ply' magic, or no 'end_header' in its first {PLY_HEADER_MAX_BYTES} bytes)",
            MESH_ACCEPTED,
            source,
        )
    body_start = _ply_body_start(data, end)
    fmt, counts, row_bytes, element = "", {}, {}, None
    line = ""
    try:
        for line, words in _ply_header_words(data, end):
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                element = words[1]
                counts[element] = int(words[2])
                row_bytes[element] = 0
                if counts[element] < 0:
                    raise ValueError(line)
            elif words[0] == "property" and element is not None:
                if words[1] == "list":  # count type, item type, name
                    size = (
                        np.dtype(_PLY_TYPES[words[2]]).itemsize
                        + _PLY_LIST_MIN_ITEMS * np.dtype(_PLY_TYPES[words[3]]).itemsize
                    )
                else:
                    size = np.dtype(_PLY_TYPES[words[1]]).itemsize
                row_bytes[element] += size
    except (ValueError, IndexError, KeyError):
        raise InvalidInputError(f"malformed PLY header line {line.strip()!r}", MESH_ACCEPTED, source) from None
    least = sum(counts[e] * row_bytes[e] for e in counts) if fmt.startswith("binary") else sum(counts.values())
    return fmt, counts, least, body_start


def check_declared_size(data: bytes, file_type: str, max_faces: int, source: str, file_size: int | None = None) -> None:
    """Refuse a mesh file by what it declares, before it is parsed: more than ``max_faces`` faces (or
    vertices), or a PLY body shorter than its header's counts need (a truncated file). A PLY header
    declaring ten million faces costs a few bytes to send and would cost gigabytes to parse.

    ``data`` may be the file's first bytes only (a PLY's header), with ``file_size`` its whole size.
    """
    complete = file_size is None or file_size == len(data)
    if file_type == "ply":
        fmt, counts, least, body_start = _ply_declared(data, source)
        faces, vertices = counts.get("face", 0), counts.get("vertex", 0)
        if fmt.startswith("binary"):
            short = (len(data) if file_size is None else file_size) - body_start < least
        else:  # ASCII: one line per vertex and per face at least (counted when the whole file is there)
            short = complete and data.count(b"\n", body_start) + (0 if data.endswith(b"\n") else 1) < least
    elif file_type == "obj":
        faces = data.count(b"\nf ") + data.startswith(b"f ")
        vertices = data.count(b"\nv ") + data.startswith(b"v ")
        short, least = False, 0
    else:
        return
    if faces > max_faces or vertices > max_faces:
        raise ResourceLimitError(
            f"the mesh declares {faces} faces and {vertices} vertices",
            f"at most {max_faces} faces and as many vertices (decimate it first)",
            source,
        )
    if short:
        raise InvalidInputError(
            f"cannot be parsed as PLY: truncated, its header declares {vertices} vertices and {faces} faces, "
            f"which need at least {least} {'bytes' if fmt.startswith('binary') else 'lines'}; the file ends before",
            MESH_ACCEPTED,
            source,
        )


def mesh_file_type(path: str | Path) -> str:
    """``"ply"`` or ``"obj"`` from the suffix; raises for other suffixes."""
    suffix = Path(path).suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InvalidInputError(
            f"unknown mesh file type {suffix or '(no suffix)'!r}", f"{', '.join(MESH_SUFFIXES)} files", str(path)
        )
    return suffix[1:]


def load_mesh(path: str | Path, config: MeshCheckConfig | None = None) -> LoadedMesh:
    """Read and validate a PLY/OBJ triangle mesh; raises one :class:`InvalidInputError`."""
    path = Path(path)
    source = str(path)
    file_type = mesh_file_type(path)
    max_faces = (config or MeshCheckConfig()).max_faces
    try:
        if file_type == "ply":  # the header first: a mesh declared too large is refused before it is read
            with open(path, "rb") as f:
                check_declared_size(f.read(PLY_HEADER_MAX_BYTES), file_type, max_faces, source, path.stat().st_size)
        data = path.read_bytes()
    except FileNotFoundError:
        raise InvalidInputError("file not found", MESH_ACCEPTED, source) from None
    except OSError as err:
        raise InvalidInputError(f"cannot read the file ({err.strerror or err})", MESH_ACCEPTED, source) from None
    check_declared_size(data, file_type, max_faces, source)
    vertices, faces = _parse_with_trimesh(data, file_type, source)
    mesh = validate_mesh(vertices, faces, source, config)
    if mesh.repairs:
        log.info("%s: repaired (%s)", source, "; ".join(mesh.repairs))
    return LoadedMesh(mesh.vertices, mesh.faces, mesh.repairs, mesh.watertight, mesh.size, source)


def save_mesh_ply(path: str | Path, vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> Path:
    """Write a binary little-endian PLY triangle mesh (float32 vertices, int32 indices) atomically."""
    v = np.ascontiguousarray(vertices, dtype="<f4")
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ShapeError(f"vertices {v.shape}, faces {f.shape}", "vertices V x 3 and faces F x 3")
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    face_rec = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face_rec["n"] = 3
    face_rec["idx"] = f
    with atomic_open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(v.tobytes())
        fh.write(face_rec.tobytes())
    return Path(path)


def save_points_ply(path: str | Path, points: Float[np.ndarray, "N 3"], normals: Float[np.ndarray, "N 3"]) -> Path:
    """Write points with normals as a binary little-endian PLY (``x y z nx ny nz`` float32), atomically."""
    p, n = np.asarray(points), np.asarray(normals)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape != n.shape:
        raise ShapeError(f"points {p.shape}, normals {n.shape}", "points and normals of the same shape N x 3")
    rec = np.empty(len(p), dtype=[(k, "<f4") for k in _PLY_POINT_FIELDS])
    for i, k in enumerate(_PLY_POINT_FIELDS):
        rec[k] = (p if i < 3 else n)[:, i % 3]
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(p)}\n"
    header += "".join(f"property float {k}\n" for k in _PLY_POINT_FIELDS) + "end_header\n"
    with atomic_open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(rec.tobytes())
    return Path(path)


def points_ply_bytes(points: Float[np.ndarray, "N 3"], normals: Float[np.ndarray, "N 3"]) -> bytes:
    """The bytes :func:`save_points_ply` writes (for serving a frame without a file)."""
    buf = io.BytesIO()
    p, n = np.asarray(points, dtype="<f4"), np.asarray(normals, dtype="<f4")
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(p)}\n"
    header += "".join(f"property float {k}\n" for k in _PLY_POINT_FIELDS) + "end_header\n"
    buf.write(header.encode("ascii"))
    buf.write(np.ascontiguousarray(np.concatenate([p, n], 1), dtype="<f4").tobytes())
    return buf.getvalue()


@dataclass(frozen=True)
class _PlyHeader:
    fmt: str
    count: int
    props: tuple[tuple[str, str], ...]
    body_start: int


def _points_header(data: bytes, source: str) -> _PlyHeader:
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InvalidInputError("cannot be parsed as PLY (no 'ply' magic or 'end_header')", POINTS_ACCEPTED, source)
    body_start = _ply_body_start(data, end)
    fmt, count, props, element = "", 0, [], None
    try:
        for line, words in _ply_header_words(data, end):
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                if element is None and words[1] != "vertex":
                    raise InvalidInputError(f"the first element is {words[1]!r}, not 'vertex'", POINTS_ACCEPTED, source)
                element = words[1]
                if element == "vertex":
                    count = int(words[2])
            elif words[0] == "property" and element == "vertex":
                if words[1] == "list" or words[1] not in _PLY_TYPES:
                    raise InvalidInputError(f"unsupported vertex property {line.strip()!r}", POINTS_ACCEPTED, source)
                props.append((words[2], _PLY_TYPES[words[1]]))
    except (ValueError, IndexError):
        raise InvalidInputError(f"malformed PLY header line {line.strip()!r}", POINTS_ACCEPTED, source) from None
    names = [p[0] for p in props]
    if any(k not in names for k in _PLY_POINT_FIELDS):
        raise InvalidInputError(f"vertex properties are {names}", POINTS_ACCEPTED, source)
    return _PlyHeader(fmt, count, tuple(props), body_start)


def load_points_ply(path: str | Path) -> PointCloud:
    """Read a PLY point cloud with normals (binary little-endian or ASCII; vertex element first)."""
    source = str(path)
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise InvalidInputError("file not found", POINTS_ACCEPTED, source) from None
    except OSError as err:
        raise InvalidInputError(f"cannot read the file ({err.strerror or err})", POINTS_ACCEPTED, source) from None
    head = _points_header(data, source)
    names = [p[0] for p in head.props]
    if head.fmt == "binary_little_endian":
        dtype = np.dtype([(k, "<" + t) for k, t in head.props])
        if len(data) - head.body_start < head.count * dtype.itemsize:
            raise InvalidInputError("the file is truncated", POINTS_ACCEPTED, source)
        rec = np.frombuffer(data, dtype=dtype, count=head.count, offset=head.body_start)
        table = np.stack([rec[k].astype(np.float64) for k in _PLY_POINT_FIELDS], 1)
    elif head.fmt == "ascii":
        try:
            rows = np.loadtxt(io.BytesIO(data[head.body_start :]), ndmin=2, max_rows=head.count)
        except ValueError as err:
            raise InvalidInputError(f"cannot parse the ASCII body ({err})", POINTS_ACCEPTED, source) from None
        if rows.shape[0] < head.count or (head.count and rows.shape[1] < len(names)):
            raise InvalidInputError("the file is truncated", POINTS_ACCEPTED, source)
        table = rows[:, [names.index(k) for k in _PLY_POINT_FIELDS]] if head.count else np.zeros((0, 6))
    else:
        raise InvalidInputError(f"PLY format {head.fmt!r}", "binary_little_endian or ascii PLY", source)
    points = check_vectors("points", table[:, :3], source)
    normals = check_vectors("normals", table[:, 3:], source)
    check_normals(normals, source)
    return PointCloud(points, normals)
