"""Exact point-to-surface distances and nearest neighbours, each with a slow reference.

Dimension legend: N query points, V vertices, F faces, K reference points.

- :class:`MeshDistance`: libigl's AABB tree built once on a triangle mesh, queried in chunks of
  ``chunk_size`` points (exact point-to-triangle distances, the closest face and the closest
  point). Cancellation is checked between chunks.
- :func:`point_mesh_distance_reference`: the same by brute force, one query point at a time
  against every triangle: the distance to a triangle is the distance to its plane where the
  point projects inside it, else the smallest distance to its three edges (segments).
- :func:`nearest_neighbours`: scipy's KD-tree; :func:`nearest_neighbours_reference`: brute force.

Every function takes float64 arrays that are already checked (see :mod:`fite_core.eval.inputs`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int
from scipy.spatial import cKDTree

from fite_core.progress import NULL_PROGRESS, Progress

DEFAULT_CHUNK = 50_000
ALL_WORKERS = -1
_TINY = 1e-300
_REFERENCE_CHUNK = 1024


@dataclass(frozen=True, eq=False)
class ClosestPoints:
    """Closest points of a set of query points on a surface (or in a point set).

    Attributes:
        sq_distances: squared Euclidean distance of each query point to its closest point.
        index: the closest face (meshes) or the nearest reference point (point sets).
        points: the closest points themselves.
    """

    sq_distances: Float[np.ndarray, " N"]
    index: Int[np.ndarray, " N"]
    points: Float[np.ndarray, "N 3"]


class MeshDistance:
    """Point-to-surface distances to one triangle mesh (AABB tree built once)."""

    def __init__(self, vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> None:
        import igl  # libigl: C++ AABB tree, imported here so that importing fite_core.eval stays light

        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        self._tree = igl.AABB()
        self._tree.init(self.vertices, self.faces)

    def query(
        self,
        points: Float[np.ndarray, "N 3"],
        chunk_size: int = DEFAULT_CHUNK,
        progress: Progress = NULL_PROGRESS,
    ) -> ClosestPoints:
        """Closest surface points of ``points``, ``chunk_size`` at a time."""
        p = np.ascontiguousarray(points, dtype=np.float64)
        sq = np.empty(len(p))
        idx = np.empty(len(p), dtype=np.int64)
        closest = np.empty_like(p)
        for start in range(0, len(p), chunk_size):
            progress.check_cancelled()
            stop = start + chunk_size
            d, i, c = self._tree.squared_distance(self.vertices, self.faces, p[start:stop])
            sq[start:stop], idx[start:stop], closest[start:stop] = d, i, c
        return ClosestPoints(sq_distances=sq, index=idx, points=closest)


def point_mesh_distance(
    points: Float[np.ndarray, "N 3"],
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    chunk_size: int = DEFAULT_CHUNK,
    progress: Progress = NULL_PROGRESS,
) -> ClosestPoints:
    """Exact closest points of ``points`` on the mesh (vertices, faces); see :class:`MeshDistance`."""
    return MeshDistance(vertices, faces).query(points, chunk_size, progress)


def _segment_closest(
    p: Float[np.ndarray, " 3"], u: Float[np.ndarray, "F 3"], v: Float[np.ndarray, "F 3"]
) -> Float[np.ndarray, "F 3"]:
    """Closest point to ``p`` on each segment [u, v]."""
    d = v - u
    length2 = np.einsum("fc,fc->f", d, d)
    t = np.einsum("fc,fc->f", p - u, d) / np.maximum(length2, _TINY)
    return u + np.clip(t, 0.0, 1.0)[:, None] * d


def _closest_on_triangles(p: Float[np.ndarray, " 3"], tri: Float[np.ndarray, "F 3 3"]) -> Float[np.ndarray, "F 3"]:
    """Closest point to ``p`` on each triangle: its projection where inside, else the nearest edge point."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n2 = np.einsum("fc,fc->f", n, n)
    height = np.einsum("fc,fc->f", p - a, n) / np.maximum(n2, _TINY)
    q = p - height[:, None] * n
    # q is inside when it lies on the inner side of the three edges (same side as the normal)
    inside = n2 > 0
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("fc,fc->f", np.cross(v - u, q - u), n) >= 0
    edges = np.stack([_segment_closest(p, a, b), _segment_closest(p, b, c), _segment_closest(p, c, a)])
    edge_d2 = np.einsum("efc,efc->ef", edges - p, edges - p)
    on_edge = edges[np.argmin(edge_d2, axis=0), np.arange(len(tri))]
    return np.where(inside[:, None], q, on_edge)


def point_mesh_distance_reference(
    points: Float[np.ndarray, "N 3"], vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]
) -> ClosestPoints:
    """Brute-force closest points (every query point against every triangle; slow, for tests)."""
    tri = vertices[faces]
    sq = np.empty(len(points))
    idx = np.empty(len(points), dtype=np.int64)
    closest = np.empty_like(points)
    for k, p in enumerate(points):
        c = _closest_on_triangles(p, tri)
        d2 = np.einsum("fc,fc->f", c - p, c - p)
        best = int(np.argmin(d2))
        sq[k], idx[k], closest[k] = d2[best], best, c[best]
    return ClosestPoints(sq_distances=sq, index=idx, points=closest)


def nearest_neighbours(
    query: Float[np.ndarray, "N 3"], ref: Float[np.ndarray, "K 3"], workers: int = ALL_WORKERS
) -> ClosestPoints:
    """Nearest reference point of each query point (KD-tree on ``ref``)."""
    dist, idx = cKDTree(ref).query(query, k=1, workers=workers)
    idx = np.asarray(idx, dtype=np.int64)
    return ClosestPoints(sq_distances=np.asarray(dist) ** 2, index=idx, points=ref[idx])


def nearest_neighbours_reference(query: Float[np.ndarray, "N 3"], ref: Float[np.ndarray, "K 3"]) -> ClosestPoints:
    """Nearest reference point by brute force over all pairs, in chunks (slow, for tests)."""
    sq = np.empty(len(query))
    idx = np.empty(len(query), dtype=np.int64)
    for start in range(0, len(query), _REFERENCE_CHUNK):
        q = query[start : start + _REFERENCE_CHUNK]
        d2 = ((q[:, None, :] - ref[None, :, :]) ** 2).sum(-1)
        best = np.argmin(d2, axis=1)
        idx[start : start + len(q)] = best
        sq[start : start + len(q)] = d2[np.arange(len(q)), best]
    return ClosestPoints(sq_distances=sq, index=idx, points=ref[idx])
