"""Validation of arrays and meshes; every failure is one :class:`InvalidInputError` that says what is
wrong and what is accepted.

Dimension legend: V vertices, F faces, N points, T frames.

Rules (shared by every reader of fite_core.data):
- numbers must be finite (no NaN/Inf);
- a pose is 72 axis-angle values in radians (24 SMPL joints x 3); a translation is 3 values in metres;
- a mesh has at least one triangle, face indices in ``[0, V-1]`` and a positive surface area
  (not all faces degenerate);
- a person (scan or body) measures :data:`PERSON_SIZE_RANGE_M` metres along its largest bounding-box
  side; sizes 1000 or 100 times larger are reported as "millimetres?" / "centimetres?";
- a scan mesh is closed (watertight, consistently oriented); see :mod:`fite_core.data.repair` for the
  repairs tried before giving up.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np
from jaxtyping import Float, Int

from fite_core.data.repair import RepairConfig, edge_report, repair_mesh, triangle_areas
from fite_core.errors import InvalidInputError, ResourceLimitError, ShapeError

# SMPL skeleton sizes (also in fite_core.body.joints; repeated here so that fite_core.data does not
# import torch through fite_core.body).
NUM_JOINTS = 24
POSE_DIM = 3 * NUM_JOINTS
POSE_ACCEPTED = f"{POSE_DIM} axis-angle values in radians ({NUM_JOINTS} joints x 3, joint 0 = global orientation)"
TRANSL_ACCEPTED = "3 values (metres)"

PERSON_SIZE_RANGE_M = (0.5, 2.5)
MILLIMETRE_FACTOR = 1000.0
CENTIMETRE_FACTOR = 100.0
# A joint rotation whose angle exceeds this is taken for degrees (real motion stays below ~2 pi).
MAX_JOINT_ANGLE_RAD = 4.0 * np.pi
# A translation beyond this many metres is taken for centimetres or millimetres.
MAX_TRANSLATION_M = 100.0
NORMAL_LENGTH_TOLERANCE = 1e-2
# Normals shorter than this count as zero (an oriented cloud's normals are normalised, not refused).
MIN_NORMAL_LENGTH = 1e-8
# Relative area (to the squared bounding-box diagonal) under which a face counts as degenerate.
DEGENERATE_AREA_RTOL = 1e-14
# Points farther out than this fraction of the mesh's bounding-box diagonal are "outside" it.
POINTS_OUTSIDE_MESH_TOLERANCE = 0.1
# Scan normals are compared with the mesh's orientation at this many points (evenly spread over the array).
NORMAL_CHECK_SAMPLES = 10_000
# Large arrays (a scan's millions of points) are checked this many rows at a time, so that no check
# makes a temporary of the input's size (a validated upload costs about its own size in memory).
CHECK_CHUNK_ROWS = 1 << 17


def _row_chunks(arr: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
    """``(first row, rows)`` blocks of at most :data:`CHECK_CHUNK_ROWS` rows (views, no copies)."""
    for start in range(0, max(len(arr), 1), CHECK_CHUNK_ROWS):
        yield start, arr[start : start + CHECK_CHUNK_ROWS]


def check_numeric(
    name: str, value: object, source: str | None, accepted: str, keep_float32: bool = False
) -> np.ndarray:
    """``value`` as a float64 array (float32 arrays kept as they are with ``keep_float32``, without a
    copy); a non-numeric value raises."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} is not an array of numbers (ragged?)", accepted, source=source) from None
    if arr.dtype.kind not in "iuf":
        raise InvalidInputError(f"{name} is not an array of numbers (dtype {arr.dtype})", accepted, source=source)
    if keep_float32 and arr.dtype == np.float32:
        return arr
    return arr.astype(np.float64, copy=False)


def check_finite(name: str, arr: np.ndarray, source: str | None = None) -> None:
    """Raise if ``arr`` holds NaN or Inf; the message gives how many and where the first one is.

    Checked :data:`CHECK_CHUNK_ROWS` rows at a time (no temporary of the array's size)."""
    count, first = 0, None
    for start, rows in _row_chunks(arr.reshape(1) if arr.ndim == 0 else arr):
        bad = ~np.isfinite(rows)
        n = int(np.count_nonzero(bad))
        if n and first is None:
            idx = [int(i) for i in np.argwhere(bad)[0]]
            first = () if arr.ndim == 0 else (start + idx[0], *idx[1:])
        count += n
    if count:
        raise InvalidInputError(
            f"{name} contains {count} NaN/Inf value(s) (first at index {first})",
            "finite numbers only",
            source=source,
        )


def check_pose(pose: object, source: str | None = None, name: str = "pose") -> Float[np.ndarray, " 72"]:
    """One SMPL pose: 72 finite axis-angle values in radians."""
    arr = check_numeric(name, pose, source, POSE_ACCEPTED).reshape(-1)
    if arr.size != POSE_DIM:
        hint = ""
        if arr.size == 3 * 22:
            hint = " (22 joints: AMASS-style npz sequences accept this and zero-pad the 2 hand joints, fits do not)"
        raise ShapeError(f"{name} has {arr.size} values{hint}", POSE_ACCEPTED, source=source)
    check_finite(name, arr, source)
    check_angles(name, arr.reshape(1, POSE_DIM), source)
    return arr


def check_angles(name: str, poses: Float[np.ndarray, "T 72"], source: str | None = None) -> None:
    """Raise if a joint angle is so large that the values are probably degrees."""
    angles = np.linalg.norm(poses.reshape(poses.shape[0], -1, 3), axis=-1)
    largest = float(angles.max()) if angles.size else 0.0
    if largest > MAX_JOINT_ANGLE_RAD:
        raise InvalidInputError(
            f"{name} has a joint rotation of {largest:.1f} (degrees?)",
            f"axis-angle values in radians (joint angles up to {MAX_JOINT_ANGLE_RAD:.2f})",
            source=source,
        )


def check_transl(transl: object, source: str | None = None, name: str = "transl") -> Float[np.ndarray, " 3"]:
    """One translation: 3 finite values in metres."""
    arr = check_numeric(name, transl, source, TRANSL_ACCEPTED).reshape(-1)
    if arr.size != 3:
        raise ShapeError(f"{name} has {arr.size} values", TRANSL_ACCEPTED, source=source)
    check_finite(name, arr, source)
    check_translation_units(name, arr.reshape(1, 3), source)
    return arr


def check_translation_units(name: str, transl: Float[np.ndarray, "T 3"], source: str | None = None) -> None:
    """Raise if a translation is so far out that it is probably not in metres."""
    largest = float(np.abs(transl).max()) if transl.size else 0.0
    if largest > MAX_TRANSLATION_M:
        raise InvalidInputError(
            f"{name} reaches {largest:.1f} units (centimetres or millimetres?)",
            f"metres (|values| <= {MAX_TRANSLATION_M:g})",
            source=source,
        )


def check_vectors(
    name: str, arr: object, source: str | None = None, min_rows: int = 1, keep_float32: bool = False
) -> Float[np.ndarray, "K 3"]:
    """A finite K x 3 float array with at least ``min_rows`` rows: float64, or the float32 input itself
    with ``keep_float32`` (for large point sets: no float64 copy)."""
    a = check_numeric(name, arr, source, f"{name} of shape K x 3 (numbers)", keep_float32)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ShapeError(f"{name} has shape {a.shape}", f"{name} of shape K x 3", source=source)
    if a.shape[0] < min_rows:
        raise InvalidInputError(f"{name} is empty ({a.shape[0]} rows)", f"at least {min_rows} row(s)", source=source)
    check_finite(name, a, source)
    return a


def check_faces(faces: object, num_vertices: int, source: str | None = None) -> Int[np.ndarray, "F 3"]:
    """Triangle indices: F x 3 integers in ``[0, num_vertices - 1]``, F >= 1."""
    f = np.asarray(faces)
    accepted = f"F x 3 integer vertex indices in [0, {num_vertices - 1}], F >= 1"
    if f.ndim != 2 or f.shape[1] != 3:
        raise ShapeError(f"faces have shape {f.shape}", f"triangles: {accepted}", source=source)
    if f.shape[0] == 0:
        raise InvalidInputError("the mesh has no faces (empty, or a point set)", f"a triangle mesh: {accepted}", source)
    if f.dtype.kind == "f":
        if not np.isfinite(f).all() or (f != np.round(f)).any():
            raise InvalidInputError("face indices are not whole numbers", accepted, source=source)
    elif f.dtype.kind not in "iu":
        raise InvalidInputError(f"face indices have dtype {f.dtype}", accepted, source=source)
    lo, hi = float(f.min()), float(f.max())
    if lo < 0 or hi >= num_vertices:
        raise InvalidInputError(
            f"face index out of range: indices span [{int(lo)}, {int(hi)}] for {num_vertices} vertices",
            accepted,
            source=source,
        )
    return f.astype(np.int64)


def degenerate_faces(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> np.ndarray:
    """Boolean mask of faces with (numerically) zero area."""
    diag = float(np.linalg.norm(np.ptp(vertices, axis=0))) if len(vertices) else 0.0
    return triangle_areas(vertices, faces) <= DEGENERATE_AREA_RTOL * max(diag, np.finfo(float).tiny) ** 2


def check_not_degenerate(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], source: str | None) -> None:
    """Raise if the mesh has zero area (every face degenerate)."""
    mask = degenerate_faces(vertices, faces)
    if mask.all():
        raise InvalidInputError(
            f"the mesh is degenerate: all {len(faces)} faces have zero area",
            "a triangle mesh with a positive surface area",
            source=source,
        )


def person_size(vertices: Float[np.ndarray, "V 3"]) -> float:
    """Largest side of the bounding box (the height of a standing person)."""
    return float(np.ptp(vertices, axis=0).max())


def check_person_size(vertices: Float[np.ndarray, "V 3"], source: str | None = None, what: str = "mesh") -> float:
    """Raise unless the largest bounding-box side is a person's size in metres; returns it."""
    size = person_size(vertices)
    lo, hi = PERSON_SIZE_RANGE_M
    if lo <= size <= hi:
        return size
    if lo * MILLIMETRE_FACTOR <= size <= hi * MILLIMETRE_FACTOR:
        guess = " (millimetres?)"
    elif lo * CENTIMETRE_FACTOR <= size <= hi * CENTIMETRE_FACTOR:
        guess = " (centimetres?)"
    else:
        guess = ""
    raise InvalidInputError(
        f"the {what} is {size:.4g} units tall{guess}",
        f"metres: a person {lo:g}-{hi:g} m tall (largest bounding-box side)",
        source=source,
    )


def check_normals(normals: Float[np.ndarray, "N 3"], source: str | None = None, name: str = "normals") -> None:
    """Raise unless every normal has unit length (within :data:`NORMAL_LENGTH_TOLERANCE`).

    Lengths are computed in float64, :data:`CHECK_CHUNK_ROWS` normals at a time."""
    count, first, first_length = 0, -1, 0.0
    for start, rows in _row_chunks(normals):
        lengths = np.linalg.norm(rows.astype(np.float64, copy=False), axis=1)
        bad = np.abs(lengths - 1.0) > NORMAL_LENGTH_TOLERANCE
        n = int(np.count_nonzero(bad))
        if n and first < 0:
            i = int(np.argmax(bad))
            first, first_length = start + i, float(lengths[i])
        count += n
    if count:
        raise InvalidInputError(
            f"{count} of {len(normals)} {name} are not unit length (e.g. #{first} has length {first_length:.4g})",
            f"unit normals (length 1 +- {NORMAL_LENGTH_TOLERANCE:g})",
            source=source,
        )


@dataclass(frozen=True, eq=False)
class OrientedCloud:
    """A checked point cloud with unit normals."""

    points: Float[np.ndarray, "N 3"]
    normals: Float[np.ndarray, "N 3"]


def check_cloud(points: object, normals: object, source: str | None = None) -> OrientedCloud:
    """Points and normals: finite N x 3 arrays (N >= 1, the same N), no zero normal; normals made unit."""
    p = check_vectors("points", points, source)
    n = check_vectors("normals", normals, source)
    if p.shape != n.shape:
        raise ShapeError(f"points {p.shape} and normals {n.shape} differ", "one normal per point", source=source)
    length = np.linalg.norm(n, axis=1)
    bad = length < MIN_NORMAL_LENGTH
    if bad.any():
        raise InvalidInputError(
            f"{int(bad.sum())} of {len(n)} normals have zero length (first: #{int(np.argmax(bad))})",
            "a non-zero normal per point (it is normalised)",
            source=source,
        )
    return OrientedCloud(points=p, normals=n / length[:, None])


def check_points_near_mesh(
    points: Float[np.ndarray, "N 3"], vertices: Float[np.ndarray, "V 3"], source: str | None, name: str = "points"
) -> None:
    """Raise if samples lie outside the mesh's (enlarged) bounding box, e.g. in other units.

    Checked :data:`CHECK_CHUNK_ROWS` points at a time (compared in float64)."""
    lo, hi = vertices.min(0), vertices.max(0)
    margin = POINTS_OUTSIDE_MESH_TOLERANCE * float(np.linalg.norm(hi - lo))
    low, high = np.asarray(lo - margin, np.float64), np.asarray(hi + margin, np.float64)
    outside = 0
    for _, rows in _row_chunks(points):
        outside += int(np.count_nonzero(((rows < low) | (rows > high)).any(1)))
    if outside:
        raise InvalidInputError(
            f"{outside} of {len(points)} {name} lie outside the mesh's bounding box (other units or frame?)",
            f"samples on the mesh surface, in its units (within {POINTS_OUTSIDE_MESH_TOLERANCE:g} x its diagonal)",
            source=source,
        )


def normals_agreement(
    points: Float[np.ndarray, "N 3"],
    normals: Float[np.ndarray, "N 3"],
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
) -> float:
    """Mean cosine between ``normals`` and the mesh's normal at the vertex nearest each point (area-weighted
    face normals, so following the faces' winding), over at most :data:`NORMAL_CHECK_SAMPLES` points
    spread evenly over the array: about +1 when the normals agree with the faces' orientation, about -1
    when they point the other way, about 0 for normals unrelated to the mesh."""
    from scipy.spatial import cKDTree

    sample = np.unique(np.linspace(0, len(points) - 1, min(len(points), NORMAL_CHECK_SAMPLES)).astype(np.int64))
    _, nearest = cKDTree(vertices).query(np.asarray(points[sample], np.float64))
    wanted = np.unique(nearest)
    local = np.full(len(vertices), -1, dtype=np.int64)
    local[wanted] = np.arange(len(wanted))
    around = faces[(local[faces] >= 0).any(1)]  # only the faces touching the vertices needed
    tri = vertices[around]
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 x area
    vertex_normals = np.zeros((len(wanted), 3))
    for corner in range(3):
        idx = local[around[:, corner]]
        keep = idx >= 0
        np.add.at(vertex_normals, idx[keep], face_normals[keep])
    vertex_normals /= np.maximum(np.linalg.norm(vertex_normals, axis=1, keepdims=True), np.finfo(float).tiny)
    cosines = np.einsum("ij,ij->i", vertex_normals[local[nearest]], np.asarray(normals[sample], np.float64))
    return float(cosines.mean())


# ---------------------------------------------------------------------------------------------- meshes


@dataclass(frozen=True)
class MeshCheckConfig:
    """What :func:`validate_mesh` requires of a mesh.

    Attributes:
        require_watertight: raise if the mesh is not closed (after repair, when repair is on).
        repair: try the repairs of :mod:`fite_core.data.repair` (each reported) on an open mesh.
        check_units: require a person's size in metres (:data:`PERSON_SIZE_RANGE_M`).
        max_faces: larger meshes are refused (:class:`ResourceLimitError`).
        repair_config: limits of the repairs (hole size, merge tolerance).
    """

    require_watertight: bool = True
    repair: bool = True
    check_units: bool = True
    max_faces: int = 5_000_000
    repair_config: RepairConfig = field(default_factory=RepairConfig)


MESH_CHECK_PRESETS: dict[str, MeshCheckConfig] = {
    "default": MeshCheckConfig(),
    "strict": MeshCheckConfig(repair=False),
    "any-mesh": MeshCheckConfig(require_watertight=False, repair=False, check_units=False),
}


@dataclass(frozen=True, eq=False)
class ValidMesh:
    """A mesh that passed :func:`validate_mesh`.

    Attributes:
        vertices: vertices (after repair), float64.
        faces: triangles (after repair), int64.
        repairs: what was repaired, in words (empty when nothing was).
        watertight: whether the mesh is closed and consistently oriented.
        size: largest bounding-box side (height of a standing person).
    """

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    repairs: tuple[str, ...]
    watertight: bool
    size: float


def validate_mesh(
    vertices: object, faces: object, source: str | None = None, config: MeshCheckConfig | None = None
) -> ValidMesh:
    """Check a triangle mesh (finite, indices in range, not degenerate, units, closed) and repair it
    when that provably closes it; raises one :class:`InvalidInputError` otherwise."""
    config = config or MeshCheckConfig()
    v = check_vectors("vertices", vertices, source, min_rows=3)
    f = check_faces(faces, v.shape[0], source)
    if f.shape[0] > config.max_faces:
        raise ResourceLimitError(
            f"the mesh has {f.shape[0]} faces", f"at most {config.max_faces} faces (decimate it first)", source
        )
    check_not_degenerate(v, f, source)
    size = check_person_size(v, source) if config.check_units else person_size(v)
    report = edge_report(f)
    if report.closed and not config.require_watertight:
        return ValidMesh(v, f, (), True, size)
    if not config.repair:
        if report.closed or not config.require_watertight:
            return ValidMesh(v, f, (), report.closed, size)
        raise InvalidInputError(f"the mesh is not watertight: {report.describe()} (repair is off)", _CLOSED, source)
    result = repair_mesh(v, f, config.repair_config, report)
    if not result.watertight and config.require_watertight:
        tried = "; ".join(result.actions) if result.actions else "nothing applicable"
        raise InvalidInputError(
            f"the mesh is not watertight: {result.report.describe()}; repairs tried: {tried}; still not closed",
            _CLOSED + f" (holes of up to {config.repair_config.max_hole_edges} edges are filled automatically)",
            source=source,
        )
    if not result.actions:
        return ValidMesh(v, f, (), result.watertight, size)
    check_not_degenerate(result.vertices, result.faces, source)
    return ValidMesh(result.vertices, result.faces, result.actions, result.watertight, size)


_CLOSED = "a closed (watertight), edge-manifold, consistently oriented triangle mesh"
NORMALS_FLIPPED = "normals flipped with the faces (they pointed inward, as the file's faces did)"
OUTWARD_NORMALS_ACCEPTED = "unit normals pointing out of the closed mesh, as its (outward-facing) faces do"


def orient_normals(
    points: Float[np.ndarray, "N 3"],
    normals: Float[np.ndarray, "N 3"],
    mesh: ValidMesh,
    file_vertices: object,
    file_faces: object,
    source: str | None = None,
    name: str = "normals",
) -> tuple[Float[np.ndarray, "N 3"], tuple[str, ...]]:
    """Normals at ``points`` (samples of ``mesh``) made to agree with the mesh's orientation.

    :func:`validate_mesh` may turn a closed mesh's faces outward (or re-wind them); normals sampled
    from the file's own mesh then point inward. They are compared (:func:`normals_agreement`) with
    ``mesh`` as validated and, when they disagree, with the file's mesh (``file_vertices``,
    ``file_faces``, already checked by :func:`validate_mesh`):

    - agreeing with ``mesh``: kept as they are;
    - disagreeing with ``mesh`` but agreeing with the file's faces (which the repair turned): flipped
      too, in place when the array is writeable, and :data:`NORMALS_FLIPPED` is returned as a repair;
    - disagreeing with both (normals that point into the mesh the file describes): refused.

    Open meshes (no inside, no outward) are not compared. Returns the normals and the repairs done.
    """
    if not mesh.watertight or len(points) == 0:
        return normals, ()
    agreement = normals_agreement(points, normals, mesh.vertices, mesh.faces)
    if agreement >= 0:
        return normals, ()
    v_file = np.asarray(file_vertices, dtype=np.float64)
    f_file = np.asarray(file_faces).astype(np.int64)
    if mesh.repairs and normals_agreement(points, normals, v_file, f_file) > 0:
        flipped = np.negative(normals, out=normals) if normals.flags.writeable else -normals
        return flipped, (NORMALS_FLIPPED,)
    raise InvalidInputError(
        f"{name} point into the mesh (mean cosine {agreement:.2f} with the outward mesh normals near the points)",
        OUTWARD_NORMALS_ACCEPTED,
        source=source,
    )


def with_config(config: MeshCheckConfig | None, **changes: object) -> MeshCheckConfig:
    """``config`` (or the default) with some fields changed."""
    return replace(config or MeshCheckConfig(), **changes)
