"""Closed meshes from sampled signed distance fields: marching cubes, largest component, checks.

Dimension legend: V vertices, F faces, X, Y, Z grid samples per axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse
from jaxtyping import Float, Int
from scipy.sparse.csgraph import connected_components
from skimage.measure import marching_cubes

from fite_core.data.repair import signed_volume
from fite_core.errors import FiteError
from fite_core.synthetic.sdf import Grid


class SynthesisError(FiteError):
    """A synthetic shape could not be built as required (e.g. not a closed surface)."""


@dataclass(frozen=True, eq=False)
class ClosedMesh:
    """A closed, consistently oriented triangle mesh (outward normals).

    Attributes:
        vertices: positions, metres.
        faces: triangles, counter-clockwise seen from outside.
        volume: enclosed volume, cubic metres (positive).
        dropped_components: small pieces removed to keep the largest one.
    """

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    volume: float
    dropped_components: int


def largest_component(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]
) -> tuple[Float[np.ndarray, "V 3"], Int[np.ndarray, "F 3"], int]:
    """The connected piece (through shared vertices) with the most faces, re-indexed.

    Returns vertices, faces and the number of pieces dropped.
    """
    n = vertices.shape[0]
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    graph = scipy.sparse.coo_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(n, n))
    count, labels = connected_components(graph, directed=False)
    face_label = labels[faces[:, 0]]
    sizes = np.bincount(face_label, minlength=count)
    keep_label = int(np.argmax(sizes))
    kept = faces[face_label == keep_label]
    used = np.unique(kept)
    remap = np.full(n, -1, np.int64)
    remap[used] = np.arange(used.size)
    dropped = int((sizes > 0).sum()) - 1
    return vertices[used], remap[kept], dropped


def open_edge_count(faces: Int[np.ndarray, "F 3"]) -> tuple[int, int]:
    """(edges not shared by exactly two faces, directed edges used twice: inconsistent winding)."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    _, counts = np.unique(undirected, axis=0, return_counts=True)
    _, dcounts = np.unique(directed, axis=0, return_counts=True)
    return int((counts != 2).sum()), int((dcounts > 1).sum())


def extract_closed_mesh(values: Float[np.ndarray, "X Y Z"], grid: Grid, what: str) -> ClosedMesh:
    """Zero level set of an SDF (negative inside) as a closed mesh; keeps the largest piece.

    Raises :class:`SynthesisError` when the surface is empty, open, inconsistently wound or
    encloses no volume.
    """
    if values.shape != grid.shape:
        raise SynthesisError(f"{what}: field of shape {values.shape} on a grid of shape {grid.shape}")
    if not (values.min() < 0.0 < values.max()):
        raise SynthesisError(f"{what}: the field has no zero crossing on the grid")
    border = np.concatenate([values[[0, -1]].ravel(), values[:, [0, -1]].ravel(), values[:, :, [0, -1]].ravel()])
    if border.min() <= 0.0:
        raise SynthesisError(f"{what}: the shape touches the grid border (the surface would be cut open)")
    verts_idx, faces, _, _ = marching_cubes(values, level=0.0, gradient_direction="ascent", allow_degenerate=False)
    vertices = grid.to_world(verts_idx)
    faces = faces.astype(np.int64)
    vertices, faces, dropped = largest_component(vertices, faces)
    volume = signed_volume(vertices, faces)
    if volume < 0.0:  # marching cubes' orientation convention differs: flip to outward normals
        faces = faces[:, ::-1].copy()
        volume = -volume
    open_edges, bad_winding = open_edge_count(faces)
    if open_edges or bad_winding:
        raise SynthesisError(
            f"{what}: marching cubes gave a surface with {open_edges} open or non-manifold edges "
            f"and {bad_winding} inconsistently wound edges"
        )
    if volume <= 0.0:
        raise SynthesisError(f"{what}: the surface encloses no volume")
    return ClosedMesh(vertices=vertices, faces=faces, volume=volume, dropped_components=dropped)


def section_loops(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], height: float, axis: int = 1
) -> int:
    """Closed loops in which the plane ``x[axis] = height`` cuts a closed mesh (exact topology).

    Vertices on the plane count as above it, so every face is crossed by zero or two edges; the
    crossing edges, linked through the faces they share, form one cycle per loop.
    """
    above = vertices[:, axis] >= height
    edges = np.sort(np.stack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], 1), axis=2)  # F x 3 x 2
    crosses = above[edges[..., 0]] != above[edges[..., 1]]  # F x 3
    cut = crosses.any(1)
    if not cut.any():
        return 0
    cut_edges = edges[cut][crosses[cut]].reshape(-1, 2, 2)  # two crossing edges per cut face
    _, ids = np.unique(cut_edges.reshape(-1, 2), axis=0, return_inverse=True)
    ids = ids.reshape(-1, 2)
    n = int(ids.max()) + 1
    graph = scipy.sparse.coo_matrix((np.ones(ids.shape[0], np.int8), (ids[:, 0], ids[:, 1])), shape=(n, n))
    count, _ = connected_components(graph, directed=False)
    return int(count)
