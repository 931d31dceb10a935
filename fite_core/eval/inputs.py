"""Checks of the evaluation's inputs: oriented point clouds and triangle meshes.

Dimension legend: N points, V vertices, F faces.

Every failure raises :class:`~fite_core.errors.InvalidInputError` (or :class:`ShapeError`) naming
the frame (``source``), what is wrong and what is accepted. Normals need not be unit length (they
are normalised) but must not be zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int

from fite_core.data.validate import check_faces, check_not_degenerate, check_vectors
from fite_core.errors import InvalidInputError, ShapeError

MIN_NORMAL_LENGTH = 1e-8


@dataclass(frozen=True, eq=False)
class OrientedCloud:
    """A checked point cloud with unit normals."""

    points: Float[np.ndarray, "N 3"]
    normals: Float[np.ndarray, "N 3"]


@dataclass(frozen=True, eq=False)
class TriangleMesh:
    """A checked triangle mesh (float64 vertices, int64 faces)."""

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]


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


def check_mesh(vertices: object, faces: object, source: str | None = None) -> TriangleMesh:
    """A triangle mesh: finite V x 3 vertices, F x 3 indices in range (F >= 1), positive area."""
    v = check_vectors("vertices", vertices, source, min_rows=3)
    f = check_faces(faces, len(v), source)
    check_not_degenerate(v, f, source)
    return TriangleMesh(vertices=v, faces=f)


def split_pair(item: object, names: tuple[str, str], source: str) -> tuple[object, object]:
    """``item`` as a pair (e.g. ``(points, normals)``); anything else raises."""
    if isinstance(item, np.ndarray) or not isinstance(item, tuple | list) or len(item) != 2:
        raise InvalidInputError(f"a frame is a {type(item).__name__}", f"a pair ({names[0]}, {names[1]})", source)
    return item[0], item[1]
