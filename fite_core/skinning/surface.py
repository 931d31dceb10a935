"""The canonical body surface: validation, tangential weight gradients and surface samples.

Dimension legend: V vertices, F faces, J joints, M samples.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import scipy.sparse as sp
from jaxtyping import Float, Int

from fite_core.body.canonical import CanonicalBody
from fite_core.body.model import WEIGHT_SUM_TOLERANCE, BodyModel
from fite_core.data.sampling import area_weighted_barycentric
from fite_core.errors import InvalidInputError

_NEGATIVE_WEIGHT_TOLERANCE = 1e-6
_TINY = 1e-30


def check_body(body: BodyModel) -> None:
    """Raise :class:`InvalidInputError` unless the body's mesh is watertight and its weights sum to one."""
    if not body.is_watertight():
        raise InvalidInputError(
            f"body {body.name!r} has a mesh that is not watertight (open or non-manifold edges)",
            "a closed, edge-manifold body mesh (the diffused skinning needs an inside and an outside)",
        )
    err = body.weight_sum_error()
    if err > WEIGHT_SUM_TOLERANCE:
        raise InvalidInputError(
            f"body {body.name!r} has skinning weights whose per-vertex sums deviate from 1 by up to {err:.3g}",
            f"weights summing to one per vertex (within {WEIGHT_SUM_TOLERANCE:g})",
        )
    low = float(body.weights.min())
    if low < -_NEGATIVE_WEIGHT_TOLERANCE:
        raise InvalidInputError(f"body {body.name!r} has negative skinning weights (min {low:.3g})", "weights >= 0")


def face_areas_normals(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]
) -> tuple[Float[np.ndarray, " F"], Float[np.ndarray, "F 3"]]:
    """Area and unit normal of each triangle."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    return 0.5 * norm, cross / np.maximum(norm, _TINY)[:, None]


def face_gradient_operator(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> sp.csr_matrix:
    """The per-face gradient of piecewise-linear vertex functions, (3F x V): rows x of all faces, then y, z.

    Same layout as libigl's ``grad``; written out here so the maths is explicit: on a triangle
    with area A and unit normal n, ∇φ_i = n x e_i / (2A) with e_i the edge opposite vertex i.
    """
    nf = faces.shape[0]
    area, normal = face_areas_normals(vertices, faces)
    tri = vertices[faces]
    rows, cols, vals = [], [], []
    for i in range(3):
        edge = tri[:, (i + 2) % 3] - tri[:, (i + 1) % 3]  # opposite vertex i, counter-clockwise
        g = np.cross(normal, edge) / np.maximum(2.0 * area, _TINY)[:, None]
        for a in range(3):
            rows.append(a * nf + np.arange(nf))
            cols.append(faces[:, i])
            vals.append(g[:, a])
    return sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * nf, vertices.shape[0])
    )


def vertex_weight_gradients(mesh: CanonicalBody) -> Float[np.ndarray, "V 3 J"]:
    """Tangential gradient of each joint's weight at each vertex, metres⁻¹.

    Per-face gradients of the piecewise-linear weights (exact on each face), averaged to the
    vertices with the incident faces' areas as weights, then projected onto the tangent plane of
    the area-weighted vertex normal (so the normal derivative target is exactly zero).
    """
    v, f = mesh.vertices, mesh.faces
    nf, nv = f.shape[0], v.shape[0]
    grad = face_gradient_operator(v, f)
    per_face = (grad @ mesh.weights).reshape(3, nf, -1).transpose(1, 0, 2)  # F x 3 x J
    area, normal = face_areas_normals(v, f)
    incidence = sp.csr_matrix(
        (np.repeat(area, 3), (f.reshape(-1), np.repeat(np.arange(nf), 3))), shape=(nv, nf)
    )  # V x F, area-weighted
    total = np.asarray(incidence.sum(1)).ravel()
    g = (incidence @ per_face.reshape(nf, -1)).reshape(nv, 3, -1) / np.maximum(total, _TINY)[:, None, None]
    vn = incidence @ normal
    vn /= np.maximum(np.linalg.norm(vn, axis=1), _TINY)[:, None]
    return g - vn[:, :, None] * np.einsum("vc,vcj->vj", vn, g)[:, None, :]


def vertex_areas(mesh: CanonicalBody) -> Float[np.ndarray, " V"]:
    """A third of the area of each vertex's incident faces (sums to the surface area)."""
    area, _ = face_areas_normals(mesh.vertices, mesh.faces)
    return np.bincount(mesh.faces.reshape(-1), weights=np.repeat(area / 3.0, 3), minlength=mesh.vertices.shape[0])


@dataclass(frozen=True)
class SurfaceSamples:
    """Points on the body surface with their ground truth.

    Attributes:
        points: sample positions, metres.
        normals: unit outward normals (of the face, or the vertex normal for vertex samples).
        weights: skinning weights (barycentric interpolation of the vertex weights).
        gradients: tangential weight gradients, metres⁻¹ (interpolated vertex gradients,
            projected onto the tangent plane).
        areas: surface area each sample stands for (the on-surface samples' areas sum to the
            surface area).
        faces: the face each sample lies on (-1 for vertex samples).
        offsets: distance off the surface along the normal, metres (0 for surface samples; see
            :func:`normal_offset_samples`).
        scales: extra factor on the sample's terms (1 for surface samples).
    """

    points: Float[np.ndarray, "M 3"]
    normals: Float[np.ndarray, "M 3"]
    weights: Float[np.ndarray, "M J"]
    gradients: Float[np.ndarray, "M 3 J"]
    areas: Float[np.ndarray, " M"]
    faces: Int[np.ndarray, " M"]
    offsets: Float[np.ndarray, " M"]
    scales: Float[np.ndarray, " M"]

    @property
    def count(self) -> int:
        return int(self.points.shape[0])

    @property
    def surface_area(self) -> float:
        """Total area of the on-surface samples (the surface area of the body)."""
        return float(self.areas[self.offsets == 0.0].sum())

    def concat(self, other: SurfaceSamples) -> SurfaceSamples:
        return SurfaceSamples(
            *(np.concatenate([getattr(self, f.name), getattr(other, f.name)], axis=0) for f in fields(self))
        )


def random_surface_points(
    mesh: CanonicalBody, count: int, rng: np.random.Generator
) -> tuple[Int[np.ndarray, " M"], Float[np.ndarray, "M 3"]]:
    """Area-uniform random points: their faces and barycentric coordinates
    (:func:`fite_core.data.sampling.area_weighted_barycentric`)."""
    area, _ = face_areas_normals(mesh.vertices, mesh.faces)
    u = np.stack([rng.random(count) for _ in range(3)], axis=1)  # face, then the two barycentric draws
    return area_weighted_barycentric(area, u)


def barycentric_matrix(
    corners: Int[np.ndarray, "M 3"], bary: Float[np.ndarray, "M 3"], num_vertices: int
) -> sp.csr_matrix:
    """Sparse (M x V) matrix interpolating vertex values at barycentric points."""
    m = corners.shape[0]
    return sp.csr_matrix((bary.reshape(-1), (np.repeat(np.arange(m), 3), corners.reshape(-1))), shape=(m, num_vertices))


def sample_surface(
    mesh: CanonicalBody,
    num_random: int,
    include_vertices: bool,
    rng: np.random.Generator,
    vertex_gradients: Float[np.ndarray, "V 3 J"] | None = None,
) -> SurfaceSamples:
    """Vertex samples (optional) plus ``num_random`` area-uniform samples, with their ground truth.

    Each set is a quadrature of the surface; they are combined with weights proportional to their
    counts, so ``areas`` sums to the surface area.
    """
    v, f, w = mesh.vertices, mesh.faces, mesh.weights
    grads = vertex_weight_gradients(mesh) if vertex_gradients is None else vertex_gradients
    area, normal = face_areas_normals(v, f)
    total_area = float(area.sum())
    parts: list[tuple[np.ndarray, ...]] = []
    n_vert = v.shape[0] if include_vertices else 0
    n_all = n_vert + num_random
    if include_vertices:
        incidence_normal = np.zeros_like(v)
        np.add.at(incidence_normal, f.reshape(-1), np.repeat(normal * area[:, None], 3, axis=0))
        vn = incidence_normal / np.maximum(np.linalg.norm(incidence_normal, axis=1), _TINY)[:, None]
        va = vertex_areas(mesh) * n_vert / n_all
        parts.append((v, vn, w, grads, va, np.full(n_vert, -1, dtype=np.int64), np.zeros(n_vert), np.ones(n_vert)))
    if num_random > 0:
        face, bary = random_surface_points(mesh, num_random, rng)
        interp = barycentric_matrix(f[face], bary, v.shape[0])
        pts, wts = interp @ v, interp @ w
        g = (interp @ grads.reshape(v.shape[0], -1)).reshape(num_random, 3, -1)
        n = normal[face]
        g -= n[:, :, None] * np.einsum("mc,mcj->mj", n, g)[:, None, :]
        areas = np.full(num_random, total_area / n_all)
        parts.append((pts, n, wts, g, areas, face, np.zeros(num_random), np.ones(num_random)))
    cols = list(zip(*parts, strict=True))
    return SurfaceSamples(*(np.concatenate(c, axis=0) for c in cols))


def normal_offset_samples(
    mesh: CanonicalBody,
    surface: SurfaceSamples,
    offsets_m: tuple[float, ...],
    scale: float,
    distance_tolerance: float,
) -> SurfaceSamples:
    """Copies of the on-surface samples moved outward along their normals, keeping their targets.

    "Diffused along the normal" (FITE) means the weights do not change along the surface normal.
    The gradient term asks that of the field only on the surface; these samples ask it at the
    given distances off the surface: sample p + d·n gets p's weights and tangential gradients as
    targets, with its terms multiplied by ``scale``. A moved point is kept only where that target
    is right: outside the body (winding number < 0.5) and with no other part of the body nearer
    than ``(1 - distance_tolerance)·d`` (between the legs, under the arms, the normal ray soon
    meets another body part, whose weights should win there).
    """
    import igl

    base = surface.offsets == 0.0
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    src = SurfaceSamples(*(getattr(surface, fld.name)[base] for fld in fields(surface)))
    keeps = []
    for d in offsets_m:
        pts = src.points + d * src.normals
        inside = igl.fast_winding_number(v, f, pts) >= 0.5
        sq, _, _ = igl.point_mesh_squared_distance(pts, v, f)
        keeps.append(np.flatnonzero(~inside & (np.sqrt(sq) >= (1.0 - distance_tolerance) * d)))
    idx = np.concatenate(keeps)
    dist = np.concatenate([np.full(k.size, float(d)) for k, d in zip(keeps, offsets_m, strict=True)])
    return SurfaceSamples(
        points=src.points[idx] + dist[:, None] * src.normals[idx],
        normals=src.normals[idx],
        weights=src.weights[idx],
        gradients=src.gradients[idx],
        areas=src.areas[idx],
        faces=src.faces[idx],
        offsets=dist,
        scales=np.full(idx.size, float(scale)),
    )
