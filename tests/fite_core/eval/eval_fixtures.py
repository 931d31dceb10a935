"""Analytic shapes for the evaluation tests: sphere and box meshes and clouds sampled from them."""

from __future__ import annotations

import numpy as np
import trimesh

from fite_core.data.sampling import sample_surface
from fite_core.data.validate import OrientedCloud
from fite_core.eval.inputs import TriangleMesh

RADIUS = 0.5


def sphere(radius: float = RADIUS, subdivisions: int = 5) -> TriangleMesh:
    """An icosphere around the origin (vertices on the sphere, outward faces)."""
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return TriangleMesh(vertices=np.asarray(s.vertices, dtype=np.float64), faces=np.asarray(s.faces, dtype=np.int64))


def box(extents: tuple[float, float, float] = (0.4, 0.8, 0.3), subdivisions: int = 3) -> TriangleMesh:
    """A closed box, its faces subdivided so that triangles are small."""
    b = trimesh.creation.box(extents=extents)
    v, f = np.asarray(b.vertices), np.asarray(b.faces)
    for _ in range(subdivisions):
        v, f = trimesh.remesh.subdivide(v, f)
    return TriangleMesh(vertices=np.asarray(v, dtype=np.float64), faces=np.asarray(f, dtype=np.int64))


def scaled(mesh: TriangleMesh, factor: float) -> TriangleMesh:
    return TriangleMesh(vertices=mesh.vertices * factor, faces=mesh.faces)


def cloud(mesh: TriangleMesh, n: int, seed: int = 7) -> OrientedCloud:
    """Area-uniform samples with face normals."""
    s = sample_surface(mesh.vertices, mesh.faces, n, seed=seed)
    return OrientedCloud(points=s.points, normals=s.normals)


def sphere_chamfer(epsilon: float) -> float:
    """Analytic Chamfer-L2 of a sphere against the sphere scaled by (1 + epsilon).

    Every point is epsilon r from the other surface, both ways; the ground truth's bounding-box
    diagonal is 2 r sqrt(3): ((epsilon r) / (2 r sqrt 3))² = epsilon² / 12 in both directions.
    """
    return epsilon**2 / 12.0
