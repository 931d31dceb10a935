"""Mesh and weight helpers of the body build (tools/build_default_body.py): components, mirror
symmetry, self-intersections, mesh checks, and surface smoothing of skinning weights.

Plain numpy/scipy/trimesh; no anny. Dimension legend: V vertices, F faces, E edges, J joints.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int
from scipy import sparse

from fite_core.body.joints import mirror_joint_permutation

log = logging.getLogger("build_default_body")

MIN_VERTICES, MAX_VERTICES = 5000, 15000

MIRROR_X = np.array([-1.0, 1.0, 1.0])  # the left/right mirror x -> -x (same axis in both frames)
WEIGHT_SMOOTHING_LENGTH = 0.04
WEIGHT_SMOOTHING_STEPS = 4
WEIGHT_SMOOTHING_CUTOFF = 1e-3
GRADIENT_STATS_FLOOR = 0.1  # 1/m: faces whose weights change less than this count as constant
MIN_DOUBLE_AREA = 1e-18  # m²: guards the division by twice a face's area
MIRROR_MATCH_TOLERANCE = 1e-4  # metres: a vertex's mirror image must be this close to a vertex
PARALLEL_DETERMINANT = 1e-15  # segment/triangle test: |det| below this counts as parallel (no hit)
FACE_SIZE_GROUPS = 8  # the self-intersection search groups the faces by size, each with its own radius


def largest_component(vertices: np.ndarray, faces: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """Keep the connected component with the most faces; re-index; slice per-vertex arrays."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(faces))
    keep_faces = faces[labels == np.bincount(labels).argmax()]
    used = np.unique(keep_faces)
    remap = -np.ones(len(vertices), dtype=np.int64)
    remap[used] = np.arange(len(used))
    log.info("kept %d of %d components: %d of %d vertices", 1, labels.max() + 1, len(used), len(vertices))
    return (vertices[used], remap[keep_faces], *[a[used] for a in arrays])


def mirror_correspondence(vertices: Float[np.ndarray, "V 3"]) -> Int[np.ndarray, " V"]:
    """Index of each vertex's mirror image (x -> -x); raises if the mesh is not mirror-symmetric."""
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(vertices).query(vertices * MIRROR_X)
    if dist.max() > MIRROR_MATCH_TOLERANCE or not np.array_equal(idx[idx], np.arange(len(idx))):
        raise ValueError(f"mesh is not mirror-symmetric (worst mirror match {dist.max():.2e} m)")
    return idx


def symmetrize(
    vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray, joints: np.ndarray, mirror: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    flip = MIRROR_X
    perm = mirror_joint_permutation()
    mirrored_faces = np.sort(mirror[faces], axis=1)
    if {tuple(f) for f in np.sort(faces, axis=1)} != {tuple(f) for f in mirrored_faces}:
        raise ValueError("the mirror correspondence does not map faces to faces")
    v = 0.5 * (vertices + vertices[mirror] * flip)
    w = 0.5 * (weights + weights[mirror][:, perm])
    j = 0.5 * (joints + joints[perm] * flip)
    return v, w, j


def _segment_triangle_hits(
    origin: Float[np.ndarray, "N 3"], direction: Float[np.ndarray, "N 3"], tri: Float[np.ndarray, "N 3 3"]
) -> np.ndarray:
    """Whether each segment ``origin + s direction, s in [0, 1]`` crosses its triangle (Moller-Trumbore)."""
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(direction, e2)
    det = (e1 * p).sum(1)
    valid = np.abs(det) > PARALLEL_DETERMINANT
    inv = np.where(valid, 1.0 / np.where(valid, det, 1.0), 0.0)
    t = origin - a
    u = (t * p).sum(1) * inv
    q = np.cross(t, e1)
    v = (direction * q).sum(1) * inv
    s = (e2 * q).sum(1) * inv
    return valid & (u >= 0) & (v >= 0) & (u + v <= 1) & (s >= 0) & (s <= 1)


def mesh_edges(faces: Int[np.ndarray, "F 3"]) -> Int[np.ndarray, "E 2"]:
    return np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1), axis=0)


def _crossings(
    vertices: np.ndarray, faces: np.ndarray, edges: np.ndarray, ei: np.ndarray, fi: np.ndarray
) -> Int[np.ndarray, "N 2"]:
    touching = (faces[fi] == edges[ei, :1]).any(1) | (faces[fi] == edges[ei, 1:]).any(1)
    ei, fi = ei[~touching], fi[~touching]
    origin = vertices[edges[ei, 0]]
    hit = _segment_triangle_hits(origin, vertices[edges[ei, 1]] - origin, vertices[faces[fi]])
    return np.stack([ei[hit], fi[hit]], 1)


def self_intersections(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> Int[np.ndarray, "N 2"]:
    """(edge index into :func:`mesh_edges`, face index) of every edge crossing a face it does not touch.

    Fast path: candidate pairs from k-d trees on the face centroids, the faces grouped by size so
    that each group is searched with its own radius (bounding spheres must overlap); the exact
    segment/triangle test runs on the candidates only.
    """
    from scipy.spatial import cKDTree

    edges = mesh_edges(faces)
    tri = vertices[faces]
    centroids = tri.mean(1)
    face_radius = np.linalg.norm(tri - centroids[:, None], axis=2).max(1)
    mid = vertices[edges].mean(1)
    half = 0.5 * np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    bounds = np.quantile(face_radius, np.linspace(0.0, 1.0, FACE_SIZE_GROUPS + 1))
    found = []
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        group = np.flatnonzero((face_radius >= lo) & (face_radius <= hi))
        near = cKDTree(centroids[group]).query_ball_point(mid, half + hi)
        ei = np.repeat(np.arange(len(edges)), [len(n) for n in near])
        fi = group[np.concatenate(near).astype(np.int64)] if len(ei) else np.zeros(0, np.int64)
        found.append(_crossings(vertices, faces, edges, ei, fi))
    return np.unique(np.concatenate(found), axis=0)


def self_intersections_reference(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]
) -> Int[np.ndarray, "N 2"]:
    """Slow reference of :func:`self_intersections`: every edge against every face (small meshes only)."""
    edges = mesh_edges(faces)
    ei, fi = np.meshgrid(np.arange(len(edges)), np.arange(len(faces)), indexing="ij")
    return np.unique(_crossings(vertices, faces, edges, ei.ravel(), fi.ravel()), axis=0).reshape(-1, 2)


def check_mesh(vertices: np.ndarray, faces: np.ndarray) -> None:
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    problems = []
    if not mesh.is_watertight:
        problems.append("not watertight")
    if not mesh.is_winding_consistent:
        problems.append("inconsistent winding")
    if mesh.volume <= 0:
        problems.append(f"volume {mesh.volume:.4f} <= 0 (inward winding)")
    if len(mesh.split(only_watertight=False)) != 1:
        problems.append("more than one component")
    if not MIN_VERTICES <= len(vertices) <= MAX_VERTICES:
        problems.append(f"{len(vertices)} vertices")
    crossings = self_intersections(vertices, faces)
    if len(crossings):
        problems.append(f"{len(crossings)} self-intersecting edge/face pairs")
    if problems:
        raise ValueError("built mesh: " + ", ".join(problems))
    log.info("mesh: %d vertices, %d faces, volume %.4f m^3, watertight", len(vertices), len(faces), mesh.volume)


# ----------------------------------------------------------------------------- weight smoothing
def cotangent_laplacian(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]
) -> tuple[sparse.csr_matrix, Float[np.ndarray, " V"]]:
    """The cotangent stiffness matrix L (symmetric, positive semi-definite, rows sum to 0) and the
    lumped (barycentric, a third of each incident face's area) vertex areas M of a triangle mesh.

    ``w @ L @ w`` is the Dirichlet energy ∫ |∇w|² of the piecewise-linear function ``w``, so
    ``M⁻¹ L`` approximates -Δ (the Laplace-Beltrami operator, 1/m² for a mesh in metres).
    """
    tri = vertices[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rows, cols, vals = [], [], []
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        a, b = tri[:, j] - tri[:, i], tri[:, k] - tri[:, i]
        cot = (a * b).sum(1) / np.maximum(area2, MIN_DOUBLE_AREA)  # the angle at corner i faces edge (j, k)
        rows += [faces[:, j], faces[:, k]]
        cols += [faces[:, k], faces[:, j]]
        vals += [-0.5 * cot, -0.5 * cot]
    n = len(vertices)
    off = sparse.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    stiffness = (off - sparse.diags(np.asarray(off.sum(1)).ravel())).tocsr()
    mass = np.bincount(faces.ravel(), weights=np.repeat(area2 / 6.0, 3), minlength=n)
    return stiffness, mass


def smooth_weights(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    weights: Float[np.ndarray, "V J"],
    length: float = WEIGHT_SMOOTHING_LENGTH,
    steps: int = WEIGHT_SMOOTHING_STEPS,
    cutoff: float = WEIGHT_SMOOTHING_CUTOFF,
) -> Float[np.ndarray, "V J"]:
    """Diffuse the skinning weights over the body surface (heat flow), all joints at once.

    Heat flow ∂w/∂τ = Δ_S w for the time τ = length² / 2 (its kernel, a Gaussian on a flat
    surface, has standard deviation ``length`` along each surface direction; a sharp switch
    between two joints becomes a ramp whose 10-90 % width is about 2.6 x ``length``), integrated
    by ``steps`` implicit Euler steps (M + (τ / steps) L) w' = M w with the cotangent stiffness L
    and lumped areas M (:func:`cotangent_laplacian`): one sparse factorisation serves every step
    and every joint. Several steps instead of one keep the kernel's tails Gaussian (one implicit
    step has exponential tails). Diffusion follows the surface: parts that no mesh path joins
    within a few ``length`` (a hand and a thigh) exchange nothing. The flow keeps each row's sum;
    the result is clipped to >= 0 (obtuse faces make cotangent weights negative), its weights
    below ``cutoff`` are dropped (the flow's kernel reaches every vertex with a tiny weight: this
    keeps the weights local) and the rows are renormalised to sum to one.
    """
    if length <= 0.0:
        return weights
    from scipy.sparse.linalg import splu

    stiffness, mass = cotangent_laplacian(vertices, faces)
    step = 0.5 * length**2 / steps
    system = splu((sparse.diags(mass) + step * stiffness).tocsc())
    w = np.asarray(weights, dtype=np.float64)
    for _ in range(steps):
        w = system.solve(mass[:, None] * w)
    w = np.clip(w, 0.0, None)
    w[w < cutoff] = 0.0
    return w / w.sum(1, keepdims=True)


@dataclass(frozen=True)
class GradientStats:
    """Surface gradient magnitudes |∇w_j| (1/m) of piecewise-linear weights, per face the largest
    over the joints, over the faces where the weights change (that largest value above
    ``GRADIENT_STATS_FLOOR``): median, 99th percentile, maximum; and those faces' share of the area."""

    p50: float
    p99: float
    max: float
    transition_area_fraction: float


def weight_gradient_stats(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], weights: Float[np.ndarray, "V J"]
) -> GradientStats:
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.maximum(np.linalg.norm(normal, axis=1), MIN_DOUBLE_AREA)
    unit = normal / area2[:, None]
    grad = np.zeros((len(faces), 3, weights.shape[1]))
    for i in range(3):
        edge = tri[:, (i + 2) % 3] - tri[:, (i + 1) % 3]  # the edge facing corner i
        grad += (np.cross(unit, edge) / area2[:, None])[:, :, None] * weights[faces[:, i]][:, None, :]
    largest = np.linalg.norm(grad, axis=1).max(1)
    changing = largest > GRADIENT_STATS_FLOOR
    p50, p99 = np.percentile(largest[changing], [50.0, 99.0])
    return GradientStats(float(p50), float(p99), float(largest.max()), float(area2[changing].sum() / area2.sum()))
