"""Checks of the evaluation's inputs: triangle meshes and (point, normal) pairs (oriented clouds are
checked by :func:`fite_core.data.validate.check_cloud`).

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
from fite_core.errors import InvalidInputError


@dataclass(frozen=True, eq=False)
class TriangleMesh:
    """A checked triangle mesh (float64 vertices, int64 faces)."""

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]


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
