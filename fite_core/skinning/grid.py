"""The grid cube and its trilinear maths (plain numpy functions).

The cube has R cell-centred nodes per axis: node (i, j, k) sits at
``corner + (index + 0.5) · h`` with ``h = side / R`` and axes (i, j, k) = (x, y, z). A point's
continuous index is ``u = (p - corner) / h - 0.5``; it is clamped to [0, R - 1] (border value
outside the node range, hence outside the cube), then interpolated trilinearly.

Dimension legend: N points, R resolution, T taps of a 1-D transfer, C columns (joints).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int

from fite_core.errors import InvalidInputError, ShapeError

# Lagrange cubic weights of a cell-centred 2x refinement: a fine node lies a quarter of a coarse
# cell from its nearest coarse node; weights of the coarse nodes (far-1, near-1, near, far+1).
_CUBIC_QUARTER = (-0.0390625, 0.2734375, 0.8203125, -0.0546875)
_LINEAR_QUARTER = (0.25, 0.75)


@dataclass(frozen=True, eq=False)
class GridCube:
    """An axis-aligned cube with R cell-centred nodes per axis.

    Attributes:
        centre: cube centre, metres.
        side: edge length, metres.
        resolution: nodes per axis.
    """

    centre: Float[np.ndarray, " 3"]
    side: float
    resolution: int

    def __post_init__(self) -> None:
        c = np.asarray(self.centre, dtype=np.float64)
        if c.shape != (3,) or not np.isfinite(c).all():
            raise ShapeError(f"cube centre {c.shape} {c.tolist()}", "3 finite coordinates")
        if not (np.isfinite(self.side) and self.side > 0):
            raise InvalidInputError(f"cube side {self.side}", "a positive side length")
        if self.resolution < 2:
            raise InvalidInputError(f"resolution {self.resolution}", "at least 2 nodes per axis")
        object.__setattr__(self, "centre", c)
        object.__setattr__(self, "side", float(self.side))
        object.__setattr__(self, "resolution", int(self.resolution))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, GridCube):
            return NotImplemented
        return (
            bool(np.array_equal(self.centre, other.centre))
            and self.side == other.side
            and self.resolution == other.resolution
        )

    def __hash__(self) -> int:
        return hash((tuple(self.centre.tolist()), self.side, self.resolution))

    @property
    def spacing(self) -> float:
        """Node spacing h, metres."""
        return self.side / self.resolution

    @property
    def corner(self) -> Float[np.ndarray, " 3"]:
        """The cube's minimum corner."""
        return self.centre - 0.5 * self.side

    @property
    def num_nodes(self) -> int:
        return self.resolution**3

    def with_resolution(self, resolution: int) -> GridCube:
        return GridCube(self.centre, self.side, resolution)

    def node_positions(self) -> Float[np.ndarray, "R R R 3"]:
        """World positions of all nodes, indexed [i, j, k]."""
        ticks = (np.arange(self.resolution) + 0.5) * self.spacing
        axes = [self.corner[a] + ticks for a in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def continuous_index(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "N 3"]:
        """Continuous node index of each point, clamped to [0, R - 1]."""
        u = (np.asarray(points, dtype=np.float64) - self.corner) / self.spacing - 0.5
        return np.clip(u, 0.0, self.resolution - 1)


def cube_around(points: Float[np.ndarray, "N 3"], margin: float, resolution: int) -> GridCube:
    """Cube at the points' bounding-box centre with side = largest extent x margin."""
    lo, hi = points.min(0), points.max(0)
    return GridCube(0.5 * (lo + hi), float((hi - lo).max()) * margin, resolution)


@dataclass(frozen=True)
class TrilinearStencil:
    """Trilinear interpolation at points: 8 node ids and weights per point (plus gradients).

    Attributes:
        nodes: flat node ids (C order) of the 8 cell corners.
        weights: trilinear weights (rows sum to one).
        grad_weights: d weight / d u per unit-cube coordinate axis (u = (x - corner) / side),
            zero along axes where the point was clamped to the border.
    """

    nodes: Int[np.ndarray, "N 8"]
    weights: Float[np.ndarray, "N 8"]
    grad_weights: Float[np.ndarray, "N 3 8"]


def trilinear_stencil(cube: GridCube, points: Float[np.ndarray, "N 3"]) -> TrilinearStencil:
    """Trilinear weights (and their unit-cube gradients) of ``points`` on ``cube``'s nodes."""
    r = cube.resolution
    raw = (np.asarray(points, dtype=np.float64) - cube.corner) / cube.spacing - 0.5
    u = np.clip(raw, 0.0, r - 1)
    inside = (raw >= 0.0) & (raw <= r - 1)
    base = np.minimum(np.floor(u).astype(np.int64), r - 2)
    t = u - base
    n = u.shape[0]
    nodes = np.empty((n, 8), dtype=np.int64)
    weights = np.empty((n, 8))
    grads = np.empty((n, 3, 8))
    # d(index)/du = R: unit-cube coordinates span R node spacings.
    for corner in range(8):
        bits = ((corner >> 2) & 1, (corner >> 1) & 1, corner & 1)
        idx = base + np.array(bits)
        nodes[:, corner] = (idx[:, 0] * r + idx[:, 1]) * r + idx[:, 2]
        factors = np.stack([t[:, a] if bits[a] else 1.0 - t[:, a] for a in range(3)], axis=1)
        dfac = np.array([1.0 if b else -1.0 for b in bits]) * r
        weights[:, corner] = factors.prod(1)
        for a in range(3):
            others = np.prod(np.delete(factors, a, axis=1), axis=1)
            grads[:, a, corner] = np.where(inside[:, a], dfac[a] * others, 0.0)
    return TrilinearStencil(nodes=nodes, weights=weights, grad_weights=grads)


def trilinear_reference(
    grid: Float[np.ndarray, "C R R R"], cube: GridCube, points: Float[np.ndarray, "N 3"]
) -> Float[np.ndarray, "N C"]:
    """Slow, clear trilinear interpolation with border clamping (the reference for query)."""
    r = cube.resolution
    u = cube.continuous_index(points)
    out = np.zeros((u.shape[0], grid.shape[0]))
    for n, (x, y, z) in enumerate(u):
        i0, j0, k0 = (min(int(np.floor(v)), r - 2) for v in (x, y, z))
        tx, ty, tz = x - i0, y - j0, z - k0
        for di in (0, 1):
            for dj in (0, 1):
                for dk in (0, 1):
                    w = (tx if di else 1 - tx) * (ty if dj else 1 - ty) * (tz if dk else 1 - tz)
                    out[n] += w * grid[:, i0 + di, j0 + dj, k0 + dk]
    return out


@dataclass(frozen=True)
class Transfer1D:
    """A 1-D linear map between node rows, as taps: out[q] = Σ_t weights[q, t] · in[index[q, t]]."""

    index: Int[np.ndarray, "Q T"]
    weights: Float[np.ndarray, "Q T"]
    size_in: int

    def matrix(self) -> Float[np.ndarray, "Q P"]:
        """Dense matrix of the map (for tests and assembly)."""
        m = np.zeros((self.index.shape[0], self.size_in))
        for q in range(self.index.shape[0]):
            for i, w in zip(self.index[q], self.weights[q], strict=True):
                m[q, i] += w
        return m


def prolongation_1d(coarse: int, cubic: bool = False) -> Transfer1D:
    """Cell-centred coarse (n) → fine (2n) interpolation, linear or Lagrange cubic, border replicated."""
    fine = 2 * coarse
    taps = _CUBIC_QUARTER if cubic else _LINEAR_QUARTER
    nt = len(taps)
    index = np.empty((fine, nt), dtype=np.int64)
    weights = np.empty((fine, nt))
    for f in range(fine):
        c = f // 2
        # offsets of the taps relative to the nearest coarse node c: even fine nodes lie below c
        if nt == 2:
            offsets = (-1, 0) if f % 2 == 0 else (1, 0)
        else:
            offsets = (-2, -1, 0, 1) if f % 2 == 0 else (2, 1, 0, -1)
        index[f] = np.clip(np.array(offsets) + c, 0, coarse - 1)
        weights[f] = taps
    return Transfer1D(index=index, weights=weights, size_in=coarse)


def restriction_1d(coarse: int) -> Transfer1D:
    """Transpose of the linear :func:`prolongation_1d` (fine 2n → coarse n), as taps."""
    p = prolongation_1d(coarse).matrix().T  # coarse x fine
    nt = int((p != 0).sum(1).max())
    index = np.zeros((coarse, nt), dtype=np.int64)
    weights = np.zeros((coarse, nt))
    for q in range(coarse):
        cols = np.nonzero(p[q])[0]
        index[q, : cols.size] = cols
        weights[q, : cols.size] = p[q, cols]
    return Transfer1D(index=index, weights=weights, size_in=2 * coarse)
