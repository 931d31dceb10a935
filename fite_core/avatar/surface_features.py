"""Geometric features on a mesh surface: the ``pop`` baseline's analogue of POP's UV feature map.

POP keeps, per outfit, a 64-channel feature map on the body's UV layout (128², auto-decoded,
init N(0, 0.01²), lr 5e-4), smoothed by three trainable 5 x 5 convolutions shared by all outfits
(its ``GeomConvLayers``: no bias, no activation by default), and reads it bilinearly at each query
point. The default body has no UV layout, so here, per outfit (:class:`SurfaceFeatures`):

- codes: one auto-decoded code per vertex of the outfit's canonical mesh (the canonical body for
  ``pop``), ``V x C_geom``, init N(0, geom_init_std²), optimised at the geometric features' rate;
- smoothing: ``geom_smoothing_layers`` graph convolutions shared across outfits,
  ``x' = W_self x + W_nbr A x`` with ``A`` the row-normalised one-ring adjacency of the mesh (each
  row the mean over a vertex's neighbours), no bias and no activation, as POP's convolutions;
  optimised at the networks' rate;
- interpolation: each point's row is the barycentric blend of the smoothed codes at the corners of
  its face (face and coordinates found once, from the closest point of the mesh: the points of a
  ``pop`` template lie on the body's faces).

A point's row thus depends on the codes of its face's corners and, through the smoothing, of their
L-ring neighbourhood, and each code is shared by the points of every face around its vertex: a step
on a subset of points moves the rows of the others too (per-point rows are moved only when used).

The trained avatar stores the interpolated rows (one per point), so animation, fitting and exports
see per-point features either way. :func:`build_geometric_features` is the one factory of stage
two's geometric features (``per_point`` or ``body_surface``) and of their optimizer groups.

Fast paths and their slow, clear references (compared in the tests): the adjacency as a sparse
tensor with its transpose kept for the backward pass (:func:`mesh_adjacency`) vs a dense matrix
filled by a loop over faces (:func:`mesh_adjacency_reference`); interpolation by a gather
(:func:`interpolate`) vs a loop over points (:func:`interpolate_reference`).

Dimension legend: V mesh vertices, F faces, N points, G C_geom, E directed edges.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor, nn

from fite_core.avatar.artefact import OutfitEntry
from fite_core.avatar.config import AvatarNetConfig
from fite_core.avatar.decoder import GeometricFeatures
from fite_core.errors import InvalidInputError, ShapeError


@dataclass(frozen=True)
class SurfacePoints:
    """Points located on a mesh: the corners (vertex ids) of each point's face and its barycentric
    coordinates there (rows sum to one)."""

    corners: Int[np.ndarray, "N 3"]
    bary: Float[np.ndarray, "N 3"]


def _check_mesh(vertices: np.ndarray, faces: np.ndarray) -> None:
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ShapeError(f"mesh vertices have shape {vertices.shape}", "V x 3")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] < 1:
        raise ShapeError(f"mesh faces have shape {faces.shape}", "F x 3 with F >= 1")
    if faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise InvalidInputError(f"face indices span [{faces.min()}, {faces.max()}]", f"0 .. {vertices.shape[0] - 1}")


def locate_points(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], points: Float[np.ndarray, "N 3"]
) -> SurfacePoints:
    """Each point's closest face and the barycentric coordinates of its closest point on it."""
    import igl

    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    p = np.ascontiguousarray(points, dtype=np.float64)
    _check_mesh(v, f)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ShapeError(f"points have shape {p.shape}", "N x 3")
    _, face, closest = igl.point_mesh_squared_distance(p, v, f)
    tri = v[f[face]]
    b = igl.barycentric_coordinates(closest, tri[:, 0].copy(), tri[:, 1].copy(), tri[:, 2].copy())
    b = np.clip(np.nan_to_num(b, nan=1.0 / 3.0), 0.0, 1.0)  # a degenerate face: its centre
    return SurfacePoints(corners=f[face], bary=b / b.sum(1, keepdims=True))


def mesh_edges(faces: Int[np.ndarray, "F 3"]) -> Int[np.ndarray, "E 2"]:
    """The mesh's edges, each once per direction (``(i, j)`` and ``(j, i)``), sorted."""
    f = np.asarray(faces, np.int64)
    pairs = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    both = np.concatenate([pairs, pairs[:, ::-1]])
    both = both[both[:, 0] != both[:, 1]]
    return np.unique(both, axis=0)


class _SparseMatmul(torch.autograd.Function):
    """``A x`` with the transpose of ``A`` given, so the backward pass (``Aᵀ g``) transposes nothing."""

    @staticmethod
    def forward(ctx: Any, a: Tensor, a_t: Tensor, x: Tensor) -> Tensor:
        ctx.a_t = a_t
        return torch.sparse.mm(a, x)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[None, None, Tensor]:
        return None, None, torch.sparse.mm(ctx.a_t, grad)


@dataclass(frozen=True)
class Adjacency:
    """A sparse ``V x V`` matrix and its transpose; calling it on ``x`` (``V x G``) gives ``A x``."""

    matrix: Tensor
    transpose: Tensor

    def __call__(self, x: Float[Tensor, "V G"]) -> Float[Tensor, "V G"]:
        return _SparseMatmul.apply(self.matrix, self.transpose, x)


def mesh_adjacency(faces: Int[np.ndarray, "F 3"], num_vertices: int, device: str = "cpu") -> Adjacency:
    """The row-normalised one-ring adjacency (sparse): ``(A x)_i`` is the mean of ``x`` over i's
    neighbours (0 for a vertex on no edge)."""
    e = mesh_edges(faces)
    degree = np.bincount(e[:, 0], minlength=num_vertices).astype(np.float64)
    values = torch.as_tensor(1.0 / degree[e[:, 0]], dtype=torch.float32)

    def sparse(rows: np.ndarray, cols: np.ndarray) -> Tensor:
        idx = torch.as_tensor(np.stack([rows, cols]))
        shape = (num_vertices, num_vertices)
        return torch.sparse_coo_tensor(idx, values, shape, check_invariants=True).coalesce().to(device)

    return Adjacency(matrix=sparse(e[:, 0], e[:, 1]), transpose=sparse(e[:, 1], e[:, 0]))


def mesh_adjacency_reference(faces: Int[np.ndarray, "F 3"], num_vertices: int) -> Float[np.ndarray, "V V"]:
    """Slow, clear reference of :func:`mesh_adjacency`: a dense matrix, one face at a time."""
    a = np.zeros((num_vertices, num_vertices))
    for tri in np.asarray(faces):
        for k in range(3):
            i, j = int(tri[k]), int(tri[(k + 1) % 3])
            if i != j:
                a[i, j] = a[j, i] = 1.0
    degree = a.sum(1, keepdims=True)
    return np.divide(a, degree, out=np.zeros_like(a), where=degree > 0)


def interpolate(
    values: Float[Tensor, "V G"], corners: Int[Tensor, "N 3"], bary: Float[Tensor, "N 3"]
) -> Float[Tensor, "N G"]:
    """Barycentric interpolation of per-vertex values at points (a gather: differentiable in ``values``)."""
    return (values[corners] * bary[..., None]).sum(1)


def interpolate_reference(
    values: Float[Tensor, "V G"], corners: Int[Tensor, "N 3"], bary: Float[Tensor, "N 3"]
) -> Float[Tensor, "N G"]:
    """Slow, clear reference of :func:`interpolate`: one point and one corner at a time."""
    rows = []
    for c, b in zip(corners.tolist(), bary, strict=True):
        row = values.new_zeros(values.shape[1])
        for k in range(3):
            row = row + b[k] * values[c[k]]
        rows.append(row)
    return torch.stack(rows)


class MeshConv(nn.Module):
    """One smoothing layer ``x' = W_self x + W_nbr A x`` (no bias, no activation: POP's conv layers)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.self_weight = nn.Linear(dim, dim, bias=False)
        self.neighbour_weight = nn.Linear(dim, dim, bias=False)

    def forward(self, x: Float[Tensor, "V G"], neighbours: Callable[[Tensor], Tensor]) -> Float[Tensor, "V G"]:
        """``neighbours(x)`` is ``A x``: an :class:`Adjacency` (fast) or a dense product (the reference)."""
        return self.self_weight(x) + self.neighbour_weight(neighbours(x))


@dataclass(frozen=True)
class OutfitSurface:
    """What :class:`SurfaceFeatures` needs of one outfit: its canonical mesh and its points on it."""

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    points: Float[np.ndarray, "N 3"]


class _Bound:
    """One outfit's constant tensors: adjacency, corners and barycentric coordinates of its points."""

    def __init__(self, surface: OutfitSurface, device: str) -> None:
        located = locate_points(surface.vertices, surface.faces, surface.points)
        self.num_vertices = int(np.asarray(surface.vertices).shape[0])
        self.adjacency = mesh_adjacency(surface.faces, self.num_vertices, device)
        self.corners = torch.as_tensor(located.corners, device=device)
        self.bary = torch.as_tensor(located.bary, dtype=torch.float32, device=device)


class SurfaceFeatures(nn.Module):
    """Per outfit, vertex codes smoothed by shared graph layers and read at its points (module docstring).

    ``forward(outfit)`` is the outfit's ``N x G`` rows, like :class:`GeometricFeatures`; the codes are
    :meth:`code_parameters`, the shared layers :meth:`network_parameters`. The meshes' tensors are
    built on ``device`` and not part of the state dict (they follow from the outfits' templates).
    """

    def __init__(
        self, surfaces: Mapping[str, OutfitSurface], dim: int, init_std: float, num_layers: int, device: str = "cpu"
    ) -> None:
        super().__init__()
        if not surfaces:
            raise InvalidInputError("no outfits", "at least one outfit with its mesh and points")
        self.dim = dim
        self._bound = {name: _Bound(s, device) for name, s in surfaces.items()}
        self.codes = nn.ParameterDict(
            {
                name: nn.Parameter(torch.randn(b.num_vertices, dim, device=device) * init_std)
                for name, b in self._bound.items()
            }
        )
        self.layers = nn.ModuleList([MeshConv(dim) for _ in range(num_layers)]).to(device)

    @property
    def outfits(self) -> list[str]:
        return list(self.codes.keys())

    def _outfit(self, outfit: str) -> _Bound:
        if outfit not in self._bound:
            raise InvalidInputError(f"unknown outfit {outfit!r}", " | ".join(self.outfits))
        return self._bound[outfit]

    def smoothed(self, outfit: str, neighbours: Callable[[Tensor], Tensor] | None = None) -> Float[Tensor, "V G"]:
        """The outfit's vertex codes after the shared layers (``neighbours``: its mesh's adjacency by default)."""
        b = self._outfit(outfit)
        a = b.adjacency if neighbours is None else neighbours
        x = self.codes[outfit]
        for layer in self.layers:
            x = layer(x, a)
        return x

    def forward(self, outfit: str) -> Float[Tensor, "N G"]:
        b = self._outfit(outfit)
        return interpolate(self.smoothed(outfit), b.corners, b.bary)

    def located(self, outfit: str) -> tuple[Int[Tensor, "N 3"], Float[Tensor, "N 3"]]:
        """Corners and barycentric coordinates of the outfit's points."""
        b = self._outfit(outfit)
        return b.corners, b.bary

    def code_parameters(self) -> Iterator[nn.Parameter]:
        return iter(self.codes.values())

    def network_parameters(self) -> Iterator[nn.Parameter]:
        return self.layers.parameters()


@dataclass(frozen=True)
class GeometricFeatureSetup:
    """Stage two's geometric features (``forward(outfit) -> N x G``) and their Adam parameter groups."""

    module: nn.Module
    param_groups: list[dict[str, Any]]


def build_geometric_features(
    entries: Sequence[OutfitEntry], net: AvatarNetConfig, lr_geom: float, lr_net: float, device: str = "cpu"
) -> GeometricFeatureSetup:
    """The geometric features ``net.geom_features`` selects for the outfits ``entries``.

    ``per_point``: :class:`GeometricFeatures`, one group at ``lr_geom``. ``body_surface``:
    :class:`SurfaceFeatures` on each entry's canonical mesh, the codes at ``lr_geom`` and the shared
    smoothing layers at ``lr_net`` (POP: the feature map at its rate, the conv layers with the networks).
    """
    if net.geom_features == "per_point":
        module: nn.Module = GeometricFeatures(
            {e.name: e.num_points for e in entries}, net.geom_dim, net.geom_init_std, device
        )
        return GeometricFeatureSetup(module, [{"params": list(module.parameters()), "lr": lr_geom}])
    surfaces = {e.name: OutfitSurface(e.vertices, e.faces, e.points) for e in entries}
    sf = SurfaceFeatures(surfaces, net.geom_dim, net.geom_init_std, net.geom_smoothing_layers, device)
    groups = [{"params": list(sf.code_parameters()), "lr": lr_geom}]
    layers = list(sf.network_parameters())
    if layers:
        groups.append({"params": layers, "lr": lr_net})
    return GeometricFeatureSetup(sf, groups)


__all__ = [
    "Adjacency",
    "GeometricFeatureSetup",
    "MeshConv",
    "OutfitSurface",
    "SurfaceFeatures",
    "SurfacePoints",
    "build_geometric_features",
    "interpolate",
    "interpolate_reference",
    "locate_points",
    "mesh_adjacency",
    "mesh_adjacency_reference",
    "mesh_edges",
]
