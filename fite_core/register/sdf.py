"""The scan's signed distance on a regular grid, sampled differentiably.

Dimension legend: N scan points, Q query points, K neighbours, D H W grid cells along z, y, x.

The signed distance at a point x is estimated from the scan's oriented points (a mesh's surface
samples or a depth camera's points with normals) as the average of the K nearest points' plane
distances ``(x - p_k) . n_k``, weighted by ``1 / (|x - p_k|^2 + eps^2)`` (an implicit moving
least-squares surface): positive outside the scan, negative inside, about the true distance near
the surface, and defined across holes. It is evaluated once per scan at the grid's nodes
(:func:`build_sdf_grid`) and read by trilinear interpolation (:func:`sample_sdf`, torch's
``grid_sample``; :func:`sample_sdf_reference` is the same by explicit corner weights). Outside the
grid the border value plus the distance to the grid grows without bound, so a body point that leaves
the grid is pulled back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Float
from scipy.spatial import cKDTree
from torch import Tensor

from fite_core.errors import InvalidInputError, ResourceLimitError, ShapeError

PLANE_EPS_M = 0.002  # eps of the neighbour weights: points closer than this weigh alike
MAX_GRID_NODES = 8_000_000
QUERY_CHUNK = 200_000


@dataclass(frozen=True, eq=False)
class SDFGrid:
    """Signed distances at the nodes of a regular grid of cubic cells.

    Attributes:
        values: signed distance at each node, metres, indexed [z, y, x].
        origin: position of node [0, 0, 0], metres.
        voxel: side of a cell, metres.
    """

    values: Float[Tensor, "D H W"]
    origin: Float[Tensor, " 3"]
    voxel: float

    @property
    def upper(self) -> Float[Tensor, " 3"]:
        """Position of the last node (x, y, z)."""
        d, h, w = self.values.shape
        return self.origin + self.voxel * torch.tensor([w - 1, h - 1, d - 1], dtype=self.origin.dtype)

    def to(self, device: str | torch.device, dtype: torch.dtype = torch.float32) -> SDFGrid:
        return SDFGrid(self.values.to(device, dtype), self.origin.to(device, dtype), self.voxel)


def signed_distance_points(
    points: Float[np.ndarray, "N 3"],
    normals: Float[np.ndarray, "N 3"],
    queries: Float[np.ndarray, "Q 3"],
    neighbours: int = 8,
    tree: cKDTree | None = None,
) -> Float[np.ndarray, " Q"]:
    """The moving-least-squares signed distance of the module docstring at ``queries`` (float64)."""
    if points.ndim != 2 or points.shape[1] != 3 or normals.shape != points.shape:
        raise ShapeError(f"points {points.shape}, normals {normals.shape}", "N x 3 points with N x 3 normals")
    k = int(min(neighbours, len(points)))
    if k < 1:
        raise InvalidInputError("no scan points", "a scan with points")
    tree = tree or cKDTree(points)
    out = np.empty(len(queries))
    for start in range(0, len(queries), QUERY_CHUNK):
        q = np.asarray(queries[start : start + QUERY_CHUNK], np.float64)
        dist, idx = tree.query(q, k=k)
        if k == 1:
            dist, idx = dist[:, None], idx[:, None]
        plane = np.einsum("qkc,qkc->qk", q[:, None, :] - points[idx], normals[idx])
        weight = 1.0 / (dist**2 + PLANE_EPS_M**2)
        out[start : start + len(q)] = (plane * weight).sum(1) / weight.sum(1)
    return out


def grid_nodes(lower: Float[np.ndarray, " 3"], counts: tuple[int, int, int], voxel: float) -> Float[np.ndarray, "Q 3"]:
    """Node positions (x, y, z) in the order of :attr:`SDFGrid.values` flattened ([z, y, x])."""
    nx, ny, nz = counts
    xs, ys, zs = (lower[d] + voxel * np.arange(n) for d, n in enumerate((nx, ny, nz)))
    z, y, x = np.meshgrid(zs, ys, xs, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], 1)


def build_sdf_grid(
    points: Float[np.ndarray, "N 3"],
    normals: Float[np.ndarray, "N 3"],
    voxel: float,
    margin: float,
    neighbours: int = 8,
) -> SDFGrid:
    """The scan's signed-distance grid: the points' bounding box grown by ``margin``, cells of ``voxel``."""
    pts = np.asarray(points, np.float64)
    lower = pts.min(0) - margin
    extent = pts.max(0) + margin - lower
    counts = tuple(int(math.ceil(e / voxel)) + 1 for e in extent)
    total = counts[0] * counts[1] * counts[2]
    if total > MAX_GRID_NODES:
        raise ResourceLimitError(
            f"a {counts[0]} x {counts[1]} x {counts[2]} distance grid "
            f"({extent.round(2).tolist()} m at {voxel} m cells)",
            f"at most {MAX_GRID_NODES} nodes: a person-sized scan in metres, or larger cells",
        )
    nodes = grid_nodes(lower, counts, voxel)  # type: ignore[arg-type]
    values = signed_distance_points(pts, np.asarray(normals, np.float64), nodes, neighbours)
    nx, ny, nz = counts
    return SDFGrid(
        values=torch.as_tensor(values.reshape(nz, ny, nx), dtype=torch.float32),
        origin=torch.as_tensor(lower, dtype=torch.float32),
        voxel=float(voxel),
    )


def _outside_box(grid: SDFGrid, x: Float[Tensor, "Q 3"]) -> tuple[Float[Tensor, "Q 3"], Float[Tensor, " Q"]]:
    """Points clamped into the grid's box and their distance to it."""
    clamped = torch.maximum(torch.minimum(x, grid.upper), grid.origin)
    return clamped, (x - clamped).norm(dim=-1)


def sample_sdf(grid: SDFGrid, x: Float[Tensor, "Q 3"]) -> Float[Tensor, " Q"]:
    """Trilinear signed distance at ``x`` (differentiable in ``x``); outside the grid, the border's
    value plus the distance to the grid."""
    if x.ndim != 2 or x.shape[1] != 3:
        raise ShapeError(f"query points have shape {tuple(x.shape)}", "Q x 3")
    clamped, beyond = _outside_box(grid, x)
    norm = (clamped - grid.origin) / (grid.upper - grid.origin) * 2.0 - 1.0
    value = F.grid_sample(
        grid.values[None, None], norm.reshape(1, 1, 1, -1, 3), mode="bilinear", align_corners=True
    ).reshape(-1)
    return value + beyond


def sample_sdf_reference(grid: SDFGrid, x: Float[Tensor, "Q 3"]) -> Float[Tensor, " Q"]:
    """:func:`sample_sdf` by explicit corner weights (slow and plain; the tests compare the two)."""
    clamped, beyond = _outside_box(grid, x)
    d, h, w = grid.values.shape
    sizes = torch.tensor([w, h, d], device=x.device)
    cell = (clamped - grid.origin) / grid.voxel
    base = torch.minimum(cell.floor().long(), sizes - 2).clamp(min=0)
    frac = cell - base
    value = torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                wx = frac[:, 0] if dx else 1 - frac[:, 0]
                wy = frac[:, 1] if dy else 1 - frac[:, 1]
                wz = frac[:, 2] if dz else 1 - frac[:, 2]
                corner = grid.values[base[:, 2] + dz, base[:, 1] + dy, base[:, 0] + dx]
                value = value + wx * wy * wz * corner
    return value + beyond
