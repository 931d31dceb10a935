"""Uniform (area-weighted) surface samples with unit normals, seeded.

Dimension legend: V vertices, F faces, N points.

Each sample takes three uniform numbers ``u`` from ``numpy.random.default_rng(seed)`` (an N x 3
block, drawn once): ``u0`` picks a face with probability proportional to its area (inverse of the
cumulative area), ``u1, u2`` give uniform barycentric coordinates ``(1 - sqrt(u1), sqrt(u1) (1 - u2),
sqrt(u1) u2)``. Zero-area faces are never picked. Normals are the unit face normals (``"face"``,
as the reference data uses) or barycentric interpolations of area-weighted vertex normals
(``"interpolated"``), normalised (falling back to the face normal where they cancel).

:func:`sample_surface` is the vectorised path; :func:`sample_surface_reference` does the same one
point at a time, for tests.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from jaxtyping import Float, Int

from fite_core.data.validate import check_faces, check_not_degenerate, check_vectors
from fite_core.errors import InvalidInputError, ResourceLimitError

NormalMode = Literal["face", "interpolated"]
NORMAL_MODES: tuple[str, ...] = ("face", "interpolated")
MAX_SAMPLES = 10_000_000
_TINY = 1e-30


@dataclass(frozen=True, eq=False)
class SurfaceSamples:
    """Points on a surface with their unit normals.

    Attributes:
        points: sample positions.
        normals: unit normals at the samples.
        face_index: the face each sample lies on (``-1`` for samples not drawn from a mesh).
    """

    points: Float[np.ndarray, "N 3"]
    normals: Float[np.ndarray, "N 3"]
    face_index: Int[np.ndarray, " N"]


def _checked(
    vertices: object, faces: object, num_points: int, normals: str
) -> tuple[Float[np.ndarray, "V 3"], Int[np.ndarray, "F 3"]]:
    if not 1 <= num_points <= MAX_SAMPLES:
        cls = ResourceLimitError if num_points > MAX_SAMPLES else InvalidInputError
        raise cls(f"num_points = {num_points}", f"1 to {MAX_SAMPLES} points")
    if normals not in NORMAL_MODES:
        raise InvalidInputError(f"normals = {normals!r}", f"one of {NORMAL_MODES}")
    v = check_vectors("vertices", vertices, min_rows=3)
    f = check_faces(faces, len(v))
    check_not_degenerate(v, f, None)
    return v, f


def _face_frames(v: Float[np.ndarray, "V 3"], f: Int[np.ndarray, "F 3"]) -> tuple[np.ndarray, np.ndarray]:
    """Cross products of each face (twice the area times the unit normal) and the areas."""
    tri = v[f]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return cross, 0.5 * np.linalg.norm(cross, axis=1)


def vertex_normals(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> Float[np.ndarray, "V 3"]:
    """Area-weighted vertex normals, unit length (zero for vertices of no face with area)."""
    cross, _ = _face_frames(vertices, faces)
    acc = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(acc, faces[:, k], cross)
    length = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.where(length > _TINY, acc / np.maximum(length, _TINY), 0.0)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), _TINY)


def area_weighted_barycentric(
    areas: Float[np.ndarray, " F"], u: Float[np.ndarray, "N 3"]
) -> tuple[Int[np.ndarray, " N"], Float[np.ndarray, "N 3"]]:
    """Faces and barycentric coordinates of area-uniform samples from uniform numbers ``u`` in [0, 1)
    (the one area-weighted draw of the library; see the module docstring). Needs a face with area."""
    cumulative = np.cumsum(areas)
    positive = np.flatnonzero(areas > 0)
    if positive.size == 0:
        raise InvalidInputError("every face has zero area", "a mesh with at least one face of positive area")
    idx = np.searchsorted(cumulative, u[:, 0] * cumulative[-1], side="right")
    idx = np.where(idx >= len(areas), positive[-1], idx)
    r = np.sqrt(u[:, 1])
    bary = np.stack([1.0 - r, r * (1.0 - u[:, 2]), r * u[:, 2]], 1)
    return idx.astype(np.int64), bary


def sample_surface(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    num_points: int,
    seed: int = 0,
    normals: NormalMode = "face",
) -> SurfaceSamples:
    """``num_points`` area-uniform samples with unit normals (see the module docstring)."""
    v, f = _checked(vertices, faces, num_points, normals)
    u = np.random.default_rng(seed).random((num_points, 3))
    cross, area = _face_frames(v, f)
    idx, bary = area_weighted_barycentric(area, u)
    points = np.einsum("nk,nkc->nc", bary, v[f[idx]])
    face_n = _unit(cross[idx])
    if normals == "face":
        n = face_n
    else:
        vn = vertex_normals(v, f)
        interp = np.einsum("nk,nkc->nc", bary, vn[f[idx]])
        length = np.linalg.norm(interp, axis=1, keepdims=True)
        n = np.where(length > _TINY, interp / np.maximum(length, _TINY), face_n)
    return SurfaceSamples(points=points, normals=n, face_index=idx.astype(np.int64))


def sample_surface_reference(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    num_points: int,
    seed: int = 0,
    normals: NormalMode = "face",
) -> SurfaceSamples:
    """The same samples as :func:`sample_surface`, computed one point at a time (slow, for tests)."""
    v, f = _checked(vertices, faces, num_points, normals)
    u = np.random.default_rng(seed).random((num_points, 3))
    areas, running, cumulative = [], 0.0, []
    for a, b, c in v[f]:
        area = 0.5 * float(np.linalg.norm(np.cross(b - a, c - a)))
        areas.append(area)
        running += area
        cumulative.append(running)
    vn = vertex_normals(v, f) if normals == "interpolated" else None
    pts, nrm, idx = [], [], []
    for u0, u1, u2 in u:
        target = u0 * cumulative[-1]
        face = next((i for i, c in enumerate(cumulative) if c > target), None)
        if face is None:
            face = max(i for i, a in enumerate(areas) if a > 0)
        a, b, c = v[f[face]]
        r = np.sqrt(u1)
        w = (1.0 - r, r * (1.0 - u2), r * u2)
        pts.append(w[0] * a + w[1] * b + w[2] * c)
        face_normal = np.cross(b - a, c - a)
        face_normal = face_normal / np.linalg.norm(face_normal)
        if vn is None:
            nrm.append(face_normal)
        else:
            i0, i1, i2 = f[face]
            blended = w[0] * vn[i0] + w[1] * vn[i1] + w[2] * vn[i2]
            length = np.linalg.norm(blended)
            nrm.append(blended / length if length > _TINY else face_normal)
        idx.append(face)
    return SurfaceSamples(points=np.array(pts), normals=np.array(nrm), face_index=np.array(idx, dtype=np.int64))


def resample_points(
    points: Float[np.ndarray, "M 3"], normals: Float[np.ndarray, "M 3"], num_points: int, seed: int = 0
) -> SurfaceSamples:
    """A fixed-size subset of a point set (without replacement; with replacement only beyond M)."""
    p = check_vectors("points", points)
    n = check_vectors("normals", normals)
    if p.shape != n.shape:
        raise InvalidInputError(f"points {p.shape} and normals {n.shape} differ", "one normal per point")
    if not 1 <= num_points <= MAX_SAMPLES:
        raise InvalidInputError(f"num_points = {num_points}", f"1 to {MAX_SAMPLES} points")
    rng = np.random.default_rng(seed)
    m = len(p)
    if num_points <= m:
        idx = rng.choice(m, size=num_points, replace=False)
    else:
        idx = np.concatenate([rng.permutation(m), rng.integers(0, m, size=num_points - m)])
    return SurfaceSamples(points=p[idx], normals=_unit(n[idx]), face_index=np.full(num_points, -1, dtype=np.int64))
