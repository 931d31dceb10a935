"""Watertightness test and conservative mesh repair.

A mesh is *closed* here when every undirected edge is shared by exactly two faces that traverse it in
opposite directions (closed, edge-manifold, consistently oriented). Repairs are tried in this order,
each reported in words, and the result is re-checked: a repair is only kept as a success when the
final mesh is closed, so "repaired" always means "provably closed".

1. merge duplicate vertices (closer than ``merge_tolerance`` x bounding-box diagonal);
2. drop faces that became degenerate (a repeated vertex) and duplicate faces;
3. make the face orientation consistent (when the faces are edge-manifold);
4. fill small holes (boundary loops of at most ``max_hole_edges`` edges whose perimeter is at most
   ``max_hole_perimeter`` x the diagonal): a triangle loop by one face, larger ones by a fan around
   a new vertex at the loop's centroid, wound against the loop so the new edges pair up;
5. turn the faces outward when the enclosed volume is negative.

Dimension legend: V vertices, F faces, E edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int


@dataclass(frozen=True)
class RepairConfig:
    """Limits of :func:`repair_mesh`.

    Attributes:
        merge_tolerance: vertices closer than this fraction of the bounding-box diagonal are merged.
        max_hole_edges: holes with more boundary edges are left open.
        max_hole_perimeter: holes longer than this fraction of the diagonal are left open.
    """

    merge_tolerance: float = 1e-7
    max_hole_edges: int = 64
    max_hole_perimeter: float = 0.25


@dataclass(frozen=True)
class EdgeReport:
    """Edge statistics of a triangle mesh.

    Attributes:
        boundary_edges: edges used by one face only (hole borders).
        nonmanifold_edges: edges used by three faces or more.
        misoriented_edges: edges shared by two faces that traverse it in the same direction.
    """

    boundary_edges: int
    nonmanifold_edges: int
    misoriented_edges: int

    @property
    def closed(self) -> bool:
        return self.boundary_edges == 0 and self.nonmanifold_edges == 0 and self.misoriented_edges == 0

    def describe(self) -> str:
        return (
            f"{self.boundary_edges} boundary (hole) edges, {self.nonmanifold_edges} non-manifold edges, "
            f"{self.misoriented_edges} inconsistently oriented edges"
        )


@dataclass(frozen=True, eq=False)
class RepairResult:
    """Outcome of :func:`repair_mesh`.

    Attributes:
        vertices: repaired vertices.
        faces: repaired faces.
        actions: what was done, in words (empty when nothing was needed).
        report: edge statistics of the result.
    """

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    actions: tuple[str, ...]
    report: EdgeReport

    @property
    def watertight(self) -> bool:
        return self.report.closed


def triangle_areas(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> Float[np.ndarray, " F"]:
    tri = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def signed_volume(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> float:
    """Volume enclosed by a closed mesh, positive when the faces point outward."""
    tri = vertices[faces]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def _directed_edges(faces: Int[np.ndarray, "F 3"]) -> Int[np.ndarray, "E 2"]:
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def _undirected_keys(directed: Int[np.ndarray, "E 2"]) -> tuple[np.ndarray, np.ndarray]:
    """Each edge's index among the distinct undirected edges, and how many faces use each."""
    lo, hi = directed.min(1).astype(np.int64), directed.max(1).astype(np.int64)
    keys = lo * (int(hi.max(initial=0)) + 1) + hi
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    return inverse.reshape(-1), counts


def edge_report(faces: Int[np.ndarray, "F 3"]) -> EdgeReport:
    """Count boundary, non-manifold and inconsistently oriented edges."""
    directed = _directed_edges(faces)
    inverse, counts = _undirected_keys(directed)
    # For edges used twice, the two uses must run in opposite directions.
    forward = (directed[:, 0] < directed[:, 1]).astype(np.int64)
    forward_count = np.bincount(inverse, weights=forward, minlength=len(counts))
    pairs = counts == 2
    return EdgeReport(
        boundary_edges=int((counts == 1).sum()),
        nonmanifold_edges=int((counts > 2).sum()),
        misoriented_edges=int((pairs & (forward_count != 1)).sum()),
    )


def merge_close_vertices(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], tolerance: float
) -> tuple[Float[np.ndarray, "V 3"], Int[np.ndarray, "F 3"], int]:
    """Merge vertices closer than ``tolerance`` (absolute); returns new arrays and how many merged."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(vertices).query_pairs(tolerance, output_type="ndarray")
    if len(pairs) == 0:
        return vertices, faces, 0
    n = len(vertices)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    num, labels = connected_components(graph, directed=False)
    # Keep the first vertex of each group, in the original order.
    first = np.full(num, n, dtype=np.int64)
    np.minimum.at(first, labels, np.arange(n))
    order = np.argsort(first)
    new_index = np.empty(num, dtype=np.int64)
    new_index[order] = np.arange(num)
    return vertices[first[order]], new_index[labels][faces], n - num


def drop_bad_faces(faces: Int[np.ndarray, "F 3"]) -> tuple[Int[np.ndarray, "F 3"], int, int]:
    """Remove faces with a repeated vertex and duplicate faces (same three vertices)."""
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    kept = faces[~repeated]
    rows = np.sort(kept, axis=1)
    order = np.lexsort((rows[:, 2], rows[:, 1], rows[:, 0]))
    same_as_previous = np.zeros(len(kept), dtype=bool)
    same_as_previous[order[1:]] = (rows[order[1:]] == rows[order[:-1]]).all(1)
    deduped = kept[~same_as_previous]
    return deduped, int(repeated.sum()), len(kept) - len(deduped)


def drop_unreferenced(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]
) -> tuple[Float[np.ndarray, "V 3"], Int[np.ndarray, "F 3"]]:
    used = np.unique(faces)
    if len(used) == len(vertices):
        return vertices, faces
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces]


def boundary_loops(faces: Int[np.ndarray, "F 3"]) -> list[list[int]]:
    """Boundary loops as vertex lists in the faces' direction; loops through a vertex with several
    outgoing boundary edges (not a simple hole) are skipped."""
    directed = _directed_edges(faces)
    inverse, counts = _undirected_keys(directed)
    boundary = directed[counts[inverse] == 1]
    starts, n_out = np.unique(boundary[:, 0], return_counts=True)
    ambiguous = set(starts[n_out > 1].tolist())
    nxt = {int(a): int(b) for a, b in boundary if int(a) not in ambiguous}
    loops, seen = [], set()
    for start in list(nxt):
        if start in seen:
            continue
        loop, v = [], start
        while v in nxt and v not in seen:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        if v == start and len(loop) >= 3:
            loops.append(loop)
    return loops


def fill_small_holes(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], config: RepairConfig, diagonal: float
) -> tuple[Float[np.ndarray, "V 3"], Int[np.ndarray, "F 3"], int]:
    """Fill each small simple hole; returns new arrays and how many holes were filled."""
    new_vertices, new_faces, filled = [vertices], [faces], 0
    next_index = len(vertices)
    for loop in boundary_loops(faces):
        ring = np.asarray(loop)
        perimeter = float(np.linalg.norm(vertices[ring] - vertices[np.roll(ring, -1)], axis=1).sum())
        if len(ring) > config.max_hole_edges or perimeter > config.max_hole_perimeter * diagonal:
            continue
        if len(ring) == 3:
            new_faces.append(ring[::-1][None])
        else:
            centre = next_index
            next_index += 1
            new_vertices.append(vertices[ring].mean(0, keepdims=True))
            # The loop runs u -> w in its faces; the filling face runs w -> u.
            new_faces.append(np.stack([np.roll(ring, -1), ring, np.full_like(ring, centre)], 1))
        filled += 1
    return np.concatenate(new_vertices), np.concatenate(new_faces), filled


def orient_consistently(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> Int[np.ndarray, "F 3"]:
    """Faces re-wound so that neighbours agree (trimesh's traversal of the face adjacency)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    trimesh.repair.fix_winding(mesh)
    return np.asarray(mesh.faces, dtype=np.int64)


def repair_mesh(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    config: RepairConfig | None = None,
    report: EdgeReport | None = None,
) -> RepairResult:
    """Try the repairs of this module's docstring; the result says whether the mesh is now closed.

    ``report`` is :func:`edge_report` of ``faces`` when the caller already has it.
    """
    config = config or RepairConfig()
    v, f = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    report = report or edge_report(f)
    actions: list[str] = []
    diagonal = float(np.linalg.norm(np.ptp(v, axis=0)))
    if not report.closed:
        v, f, merged = merge_close_vertices(v, f, config.merge_tolerance * diagonal)
        if merged:
            actions.append(f"merged {merged} duplicate vertices")
        f, repeated, duplicates = drop_bad_faces(f)
        if repeated:
            actions.append(f"removed {repeated} faces with a repeated vertex")
        if duplicates:
            actions.append(f"removed {duplicates} duplicate faces")
        report = edge_report(f)
        if report.misoriented_edges and not report.nonmanifold_edges:
            f = orient_consistently(v, f)
            new_report = edge_report(f)
            if new_report.misoriented_edges < report.misoriented_edges:
                actions.append("made the face orientation consistent")
            report = new_report
        if report.boundary_edges:
            v, f, filled = fill_small_holes(v, f, config, diagonal)
            if filled:
                actions.append(f"filled {filled} small hole(s)")
            report = edge_report(f)
        v, f = drop_unreferenced(v, f)
    if report.closed and signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
        actions.append("turned inward-facing faces outward")
    return RepairResult(vertices=v, faces=f, actions=tuple(actions), report=report)
