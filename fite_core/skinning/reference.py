"""Slow, clear references: nearest-surface-point skinning and a direct solve of the same system.

* :func:`nearest_point_skinning` is the baseline the diffusion is measured against: every point
  takes the weights of the closest point of the body surface (barycentric on the closest face).
  It is discontinuous wherever two body parts are equally near (between the legs, at the armpits).
* :func:`data_term_reference` builds the data term's matrix and right-hand sides from explicit
  least-squares rows (trilinear weights from :func:`fite_core.skinning.grid.trilinear_stencil`),
  the reference of the compiled 27-point stencil accumulation.
* :func:`solve_direct` assembles the full sparse matrix of the fast solver's normal equations
  and solves it with a sparse LU: the reference the multigrid solve is tested against (small
  grids only).

Dimension legend: N points, J joints, R resolution.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from jaxtyping import Float

from fite_core.body.canonical import CanonicalBody
from fite_core.errors import ShapeError
from fite_core.skinning.config import SkinningConfig
from fite_core.skinning.grid import GridCube, trilinear_stencil
from fite_core.skinning.surface import SurfaceSamples
from fite_core.skinning.system import LevelSystem, assemble_matrix, sample_factors

_CHUNK = 200_000


def closest_surface_points(
    mesh: CanonicalBody, points: Float[np.ndarray, "N 3"]
) -> tuple[Float[np.ndarray, " N"], np.ndarray, Float[np.ndarray, "N 3"]]:
    """Distance to the surface, closest face and barycentric coordinates on it, per point."""
    import igl

    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ShapeError(f"points have shape {pts.shape}", "N x 3")
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    dist = np.empty(pts.shape[0])
    face = np.empty(pts.shape[0], dtype=np.int64)
    bary = np.empty((pts.shape[0], 3))
    for lo in range(0, pts.shape[0], _CHUNK):
        sl = slice(lo, lo + _CHUNK)
        sq, idx, closest = igl.point_mesh_squared_distance(pts[sl], v, f)
        tri = v[f[idx]]
        b = igl.barycentric_coordinates(closest, tri[:, 0].copy(), tri[:, 1].copy(), tri[:, 2].copy())
        b = np.clip(np.nan_to_num(b, nan=1.0 / 3.0), 0.0, 1.0)
        dist[sl], face[sl], bary[sl] = np.sqrt(sq), idx, b / b.sum(1, keepdims=True)
    return dist, face, bary


def nearest_point_skinning(mesh: CanonicalBody, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "N J"]:
    """Weights of the closest body surface point (barycentric on the closest face) for each point."""
    _, face, bary = closest_surface_points(mesh, points)
    return np.einsum("nk,nkj->nj", bary, mesh.weights[mesh.faces[face]])


def solve_direct(level: LevelSystem) -> Float[np.ndarray, "R R R J"]:
    """Solve a level's system exactly (sparse LU of the assembled matrix); channel-last result."""
    lu = spla.splu(assemble_matrix(level))
    sol = lu.solve(level.rhs.reshape(-1, level.num_columns).astype(np.float64))
    return sol.reshape(level.rhs.shape)


def data_term_reference(
    samples: SurfaceSamples, cube: GridCube, config: SkinningConfig
) -> tuple[sp.csr_matrix, Float[np.ndarray, "N J"]]:
    """D and b of the data term from explicit rows: |S w - t|² with D = SᵀS, b = Sᵀt (N = all nodes)."""
    st = trilinear_stencil(cube, samples.points)
    m = samples.count
    vw, gw = sample_factors(samples, config)
    sv, sg = np.sqrt(vw), np.sqrt(gw)
    vals = [st.weights * sv[:, None]] + [st.grad_weights[:, a] * sg[:, None] for a in range(3)]
    rows = np.repeat(np.arange(4 * m), 8)
    cols = np.tile(st.nodes.reshape(-1), 4)
    s = sp.csr_matrix((np.concatenate([v.reshape(-1) for v in vals]), (rows, cols)), shape=(4 * m, cube.num_nodes))
    g = samples.gradients * cube.side  # unit-cube units
    targets = np.concatenate([samples.weights * sv[:, None]] + [g[:, a, :] * sg[:, None] for a in range(3)])
    return (s.T @ s).tocsr(), np.asarray(s.T @ targets)
