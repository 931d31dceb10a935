"""Signed distance helpers for building clothed shapes: grids, the body's SDF, primitives and
smooth Boolean operations.

Convention: negative inside, positive outside, metres. Dimension legend:
    N  query points           V  mesh vertices        F  mesh faces
    M  query points near the mesh                      C  channels of per-vertex values
    K  profile levels of a loft                        X, Y, Z  grid samples per axis
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import igl
import numpy as np
from jaxtyping import Float, Int
from scipy.spatial import cKDTree

from fite_core.errors import InvalidInputError

# A winding number above this marks a point as inside a closed mesh (it is ~1 inside, ~0 outside).
INSIDE_WINDING = 0.5
# Cells of padding around a shape's bounding box so that marching cubes sees a closed surface.
DEFAULT_PADDING_CELLS = 3


# ----------------------------------------------------------------------------- grid
@dataclass(frozen=True)
class Grid:
    """A regular grid of sample points (cell centres not used: samples sit on the lattice).

    Attributes:
        origin: position of sample (0, 0, 0).
        spacing: distance between neighbouring samples, metres.
        shape: samples per axis (X, Y, Z).
    """

    origin: Float[np.ndarray, " 3"]
    spacing: float
    shape: tuple[int, int, int]

    @classmethod
    def around(
        cls,
        lower: Float[np.ndarray, " 3"],
        upper: Float[np.ndarray, " 3"],
        resolution: int,
        padding_cells: int = DEFAULT_PADDING_CELLS,
    ) -> Grid:
        """A grid covering the box [lower, upper] with ``resolution`` cells along its longest side."""
        lower, upper = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
        if resolution < 8:
            raise InvalidInputError(f"grid resolution {resolution}", "a resolution of at least 8 cells")
        extent = upper - lower
        spacing = float(extent.max()) / resolution
        cells = np.ceil(extent / spacing).astype(np.int64) + 2 * padding_cells
        centre = 0.5 * (lower + upper)
        origin = centre - 0.5 * cells * spacing
        shape = tuple(int(c) + 1 for c in cells)
        return cls(origin=origin, spacing=spacing, shape=(shape[0], shape[1], shape[2]))

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def points(self) -> Float[np.ndarray, "N 3"]:
        """All sample positions in C order of (x, y, z) indices."""
        axes = [self.origin[i] + self.spacing * np.arange(self.shape[i]) for i in range(3)]
        gx, gy, gz = np.meshgrid(*axes, indexing="ij")
        return np.stack([gx.ravel(), gy.ravel(), gz.ravel()], 1)

    def to_world(self, index_coords: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "N 3"]:
        """Continuous grid index coordinates (e.g. marching-cubes vertices) to positions."""
        return self.origin + self.spacing * np.asarray(index_coords, np.float64)


# ----------------------------------------------------------------------------- body SDF
@dataclass(frozen=True)
class BodySDF:
    """The signed distance of a closed body mesh sampled at points, truncated far from it.

    Attributes:
        values: signed distance, exact where ``|d| < band``; elsewhere the sign is exact and the
            value is ``±band`` (a truncated SDF), which is all a union with nearby shapes needs.
        band: truncation distance, metres.
        near: indices of the points within ``near_band`` of the surface (for closest-point data).
        near_face: closest body face of each ``near`` point.
        near_closest: closest body surface point of each ``near`` point.
    """

    values: Float[np.ndarray, " N"]
    band: float
    near: Int[np.ndarray, " M"]
    near_face: Int[np.ndarray, " M"]
    near_closest: Float[np.ndarray, "M 3"]


def _max_edge(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> float:
    tri = vertices[faces]
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=-1)
    return float(edges.max())


def body_sdf(
    points: Float[np.ndarray, "N 3"],
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    band: float,
    near_band: float,
) -> BodySDF:
    """Narrow-band signed distance of a closed mesh (fast path).

    The sign comes from libigl's fast winding number at every point; the exact unsigned distance
    (libigl's point-to-mesh distance) is computed only for points whose nearest *vertex* is
    closer than ``band`` plus the longest edge (the nearest vertex is never closer than the
    nearest surface point, and never farther than it by more than one edge length).
    """
    if near_band > band:
        raise InvalidInputError(f"near_band {near_band} > band {band}", "near_band <= band")
    points = np.ascontiguousarray(points, np.float64)
    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    winding = igl.fast_winding_number(v, f, points)
    sign = np.where(winding > INSIDE_WINDING, -1.0, 1.0)
    reach = band + _max_edge(v, f)
    vertex_dist, _ = cKDTree(v).query(points, k=1, distance_upper_bound=reach)
    candidates = np.flatnonzero(np.isfinite(vertex_dist))
    unsigned = np.full(points.shape[0], band)
    sq, face, closest = igl.point_mesh_squared_distance(points[candidates], v, f)
    dist = np.sqrt(sq)
    unsigned[candidates] = np.minimum(dist, band)
    near_mask = dist < near_band
    return BodySDF(
        values=sign * unsigned,
        band=band,
        near=candidates[near_mask],
        near_face=face[near_mask].astype(np.int64),
        near_closest=closest[near_mask],
    )


def body_sdf_reference(
    points: Float[np.ndarray, "N 3"],
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    band: float,
) -> Float[np.ndarray, " N"]:
    """Slow, clear reference of :func:`body_sdf`: libigl's exact signed distance at every point
    (sign by the exact winding number), then truncated to ``±band``."""
    s, _, _, _ = igl.signed_distance(
        np.ascontiguousarray(points, np.float64),
        np.ascontiguousarray(vertices, np.float64),
        np.ascontiguousarray(faces, np.int64),
        sign_type=igl.SIGNED_DISTANCE_TYPE_WINDING_NUMBER,
    )
    return np.clip(s, -band, band)


def closest_point_weights(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    vertex_values: Float[np.ndarray, "V C"],
    face: Int[np.ndarray, " M"],
    closest: Float[np.ndarray, "M 3"],
) -> Float[np.ndarray, "M C"]:
    """Values at closest surface points, interpolated barycentrically from the face's corners."""
    tri = vertices[faces[face]]
    bary = igl.barycentric_coordinates(
        np.ascontiguousarray(closest, np.float64),
        np.ascontiguousarray(tri[:, 0], np.float64),
        np.ascontiguousarray(tri[:, 1], np.float64),
        np.ascontiguousarray(tri[:, 2], np.float64),
    )
    bary = np.clip(bary, 0.0, 1.0)
    bary /= np.maximum(bary.sum(1, keepdims=True), np.finfo(np.float64).tiny)
    corner = vertex_values[faces[face]]  # M x 3 x C
    return np.einsum("mk,mkc->mc", bary, corner)


# ----------------------------------------------------------------------------- primitives
def capsule_sdf(
    points: Float[np.ndarray, "N 3"], a: Float[np.ndarray, " 3"], b: Float[np.ndarray, " 3"], radius: float
) -> Float[np.ndarray, " N"]:
    """Exact SDF of a capsule: the segment a-b dilated by ``radius``."""
    ab = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    ap = points - a
    t = np.clip(ap @ ab / max(float(ab @ ab), np.finfo(np.float64).tiny), 0.0, 1.0)
    return np.linalg.norm(ap - t[:, None] * ab, axis=1) - radius


def round_cone_sdf(
    points: Float[np.ndarray, "N 3"],
    a: Float[np.ndarray, " 3"],
    b: Float[np.ndarray, " 3"],
    radius_a: float,
    radius_b: float,
) -> Float[np.ndarray, " N"]:
    """Approximate SDF of a tapered capsule (frustum with rounded ends): the radius varies
    linearly along the segment. Exact when the radii are equal; close when the taper is mild."""
    ab = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    ap = points - a
    t = np.clip(ap @ ab / max(float(ab @ ab), np.finfo(np.float64).tiny), 0.0, 1.0)
    radius = radius_a + t * (radius_b - radius_a)
    return np.linalg.norm(ap - t[:, None] * ab, axis=1) - radius


def ellipse_sdf_2d(
    u: Float[np.ndarray, " N"], v: Float[np.ndarray, " N"], a: Float[np.ndarray, " N"], b: Float[np.ndarray, " N"]
) -> Float[np.ndarray, " N"]:
    """Approximate signed distance to an axis-aligned ellipse with semi-axes (a, b), per point.

    Uses d = k0 (k0 - 1) / k1 with k0 = |(u/a, v/b)|, k1 = |(u/a², v/b²)|: exact on the
    ellipse, first-order accurate near it, the right sign everywhere.
    """
    k0 = np.hypot(u / a, v / b)
    k1 = np.hypot(u / (a * a), v / (b * b))
    centre = k1 < np.finfo(np.float64).eps
    safe_k1 = np.where(centre, 1.0, k1)
    return np.where(centre, -np.minimum(a, b), k0 * (k0 - 1.0) / safe_k1)


@dataclass(frozen=True)
class EllipseLoft:
    """A solid lofted through horizontal ellipses (skirts, dresses), top to bottom.

    Attributes:
        heights: y of each profile level, strictly decreasing (top first).
        centres: (x, z) centre of each level's ellipse.
        semi_axes: (a along x, b along z) of each level.
        fold_count: vertical folds around the loft (0: none).
        fold_depth: radial depth of the folds at each level, metres.
        edge_radius: rounding radius of the top and bottom rims, metres.
    """

    heights: Float[np.ndarray, " K"]
    centres: Float[np.ndarray, "K 2"]
    semi_axes: Float[np.ndarray, "K 2"]
    fold_count: int
    fold_depth: Float[np.ndarray, " K"]
    edge_radius: float

    @property
    def top(self) -> float:
        return float(self.heights[0])

    @property
    def bottom(self) -> float:
        return float(self.heights[-1])

    def at(self, y: Float[np.ndarray, " N"]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centre (N x 2), semi-axes (N x 2) and fold depth (N) interpolated at heights y."""
        ys = -self.heights  # increasing for np.interp
        centre = np.stack([np.interp(-y, ys, self.centres[:, i]) for i in range(2)], 1)
        semi = np.stack([np.interp(-y, ys, self.semi_axes[:, i]) for i in range(2)], 1)
        depth = np.interp(-y, ys, self.fold_depth)
        return centre, semi, depth


def loft_sdf(points: Float[np.ndarray, "N 3"], loft: EllipseLoft) -> Float[np.ndarray, " N"]:
    """Approximate SDF of an :class:`EllipseLoft` with rounded rims."""
    y = points[:, 1]
    centre, semi, depth = loft.at(y)
    u = points[:, 0] - centre[:, 0]
    v = points[:, 2] - centre[:, 1]
    if loft.fold_count > 0:
        phi = np.arctan2(v, u)
        scale = 1.0 + depth / np.minimum(semi[:, 0], semi[:, 1]) * np.sin(loft.fold_count * phi)
        semi = semi * scale[:, None]
    r = loft.edge_radius
    radial = ellipse_sdf_2d(u, v, semi[:, 0], semi[:, 1]) + r
    vertical = np.maximum(y - loft.top, loft.bottom - y) + r
    outside = np.hypot(np.maximum(radial, 0.0), np.maximum(vertical, 0.0))
    return outside + np.minimum(np.maximum(radial, vertical), 0.0) - r


# ----------------------------------------------------------------------------- operations
def smooth_union(a: Float[np.ndarray, " N"], b: Float[np.ndarray, " N"], k: float) -> Float[np.ndarray, " N"]:
    """Polynomial smooth minimum: min(a, b) with a fillet of size ``k`` where they meet."""
    if k <= 0.0:
        return np.minimum(a, b)
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k * 0.25


def smoothstep(x: Float[np.ndarray, " N"], edge0: float = 0.0, edge1: float = 1.0) -> Float[np.ndarray, " N"]:
    """Hermite ramp from 0 (x <= edge0) to 1 (x >= edge1)."""
    t = np.clip((np.asarray(x, np.float64) - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def sigmoid(x: Float[np.ndarray, " N"]) -> Float[np.ndarray, " N"]:
    """Logistic function, numerically safe for large |x|."""
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, np.float64)))


def wave(t: Float[np.ndarray, " N"], wavelength: float, phase: float) -> Float[np.ndarray, " N"]:
    """sin(2π t / wavelength + phase)."""
    return np.sin(2.0 * math.pi * t / wavelength + phase)
