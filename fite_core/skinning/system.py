"""The linear system of the diffused skinning energy on one grid level.

Normal equations of the energy in :mod:`fite_core.skinning.config` (one column per joint):

    A w = b,   A = s_reg K0ᵀK0 + D,   s_reg = λ_reg · R,
    D = Σ_s α_s (λ_p φ_s φ_sᵀ + λ_g Σ_a ∂_a φ_s ∂_a φ_sᵀ),
    b = Σ_s α_s (λ_p φ_s w^s + λ_g Σ_a ∂_a φ_s g^s_a),

with φ_s the trilinear weights of sample s on the 8 corners of its cell and ∂_a φ_s their
unit-cube derivatives. K0 is the Neumann graph Laplacian (:func:`kernels.laplacian`). D lives on
the few "active" nodes near the surface and couples each to its 26 neighbours: it is stored as a
27-point stencil per active node. K0ᵀK0 = K0² is applied matrix-free. All joints share A; only b
has one column per joint.

Dimension legend: R resolution, N nodes (R³), A active nodes, M samples, C columns (joints).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from jaxtyping import Float, Int

from fite_core.skinning import kernels
from fite_core.skinning.config import SkinningConfig
from fite_core.skinning.grid import GridCube
from fite_core.skinning.surface import SurfaceSamples

STENCIL_SIZE = 27


def stencil_offsets(shape: tuple[int, int, int]) -> Int[np.ndarray, " 27"]:
    """Flat node-id offsets of the 27-point stencil in an array of ``shape``, o = (di+1)·9 + (dj+1)·3 + (dk+1)."""
    d = np.arange(-1, 2)
    di, dj, dk = np.meshgrid(d, d, d, indexing="ij")
    return ((di * shape[1] + dj) * shape[2] + dk).reshape(-1).astype(np.int64)


@dataclass(frozen=True)
class Frame:
    """The box of a level's grid that the level's arrays cover.

    A full level covers the whole grid. The finest level may cover only a box B around the body
    (the refinement box) plus one layer of zero padding on every face of B that is not a cube face:
    the unknowns live in B, the padding lets the Laplacian be applied with plain array stencils
    (a correction that is zero outside B; see :meth:`LevelSystem.apply`).

    Attributes:
        resolution: the level's grid resolution R.
        lo: global index of the frame's first node per axis.
        shape: nodes per axis of the frame (padding included).
        pad_lo: whether the frame's first layer along each axis is padding.
        pad_hi: whether its last layer along each axis is padding.
    """

    resolution: int
    lo: tuple[int, int, int]
    shape: tuple[int, int, int]
    pad_lo: tuple[bool, bool, bool] = (False, False, False)
    pad_hi: tuple[bool, bool, bool] = (False, False, False)

    @staticmethod
    def full(resolution: int) -> Frame:
        return Frame(resolution, (0, 0, 0), (resolution,) * 3)

    @property
    def is_full(self) -> bool:
        return self.shape == (self.resolution,) * 3

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def interior(self) -> tuple[slice, slice, slice]:
        """Slices of the unknowns (the frame without its padding), frame-local."""
        return tuple(
            slice(int(lo), n - int(hi)) for lo, hi, n in zip(self.pad_lo, self.pad_hi, self.shape, strict=True)
        )  # type: ignore[return-value]

    def global_slices(self) -> tuple[slice, slice, slice]:
        """Slices of the frame in the level's full grid."""
        return tuple(slice(lo, lo + n) for lo, n in zip(self.lo, self.shape, strict=True))  # type: ignore[return-value]

    def dilated(self) -> Frame:
        """The frame grown by one layer on every face that is not a cube face (the new layer is padding)."""
        lo = tuple(max(0, a - 1) for a in self.lo)
        hi = tuple(min(self.resolution, a + n + 1) for a, n in zip(self.lo, self.shape, strict=True))
        return Frame(
            self.resolution,
            lo,  # type: ignore[arg-type]
            tuple(h - a for a, h in zip(lo, hi, strict=True)),  # type: ignore[arg-type]
            tuple(a > 0 for a in lo),  # type: ignore[arg-type]
            tuple(h < self.resolution for h in hi),  # type: ignore[arg-type]
        )

    def local_ids(self, global_ids: np.ndarray) -> np.ndarray:
        """Frame-local flat ids of global flat node ids (which must lie in the frame)."""
        r = self.resolution
        i, j, k = np.unravel_index(global_ids, (r, r, r))
        return ((i - self.lo[0]) * self.shape[1] + (j - self.lo[1])) * self.shape[2] + (k - self.lo[2])


def refinement_frame(resolution: int, active: np.ndarray, margin: int) -> Frame:
    """The box of the active nodes grown by ``margin`` nodes (clipped to the grid), plus its padding."""
    r = resolution
    idx = np.stack(np.unravel_index(active, (r, r, r)), axis=1)
    lo = np.maximum(idx.min(0) - margin, 0)
    hi = np.minimum(idx.max(0) + margin + 1, r)
    box = Frame(r, tuple(int(a) for a in lo), tuple(int(b - a) for a, b in zip(lo, hi, strict=True)))  # type: ignore[arg-type]
    return box.dilated()


MIN_BOX_NODES = 4  # a coarse box thinner than this along an axis ends the box hierarchy


def coarse_frame(fine: Frame, coarse_resolution: int) -> Frame | None:
    """The box of a coarser level whose nodes interpolate into the fine box only, plus padding.

    A coarse node c interpolates (linearly) into fine nodes 2c-1 .. 2c+2; the coarse box keeps the
    nodes whose whole support lies in the fine box's unknowns (or reaches a cube face), so every
    coarse function is a fine box function and the coarse box operator (the coarse level's A with
    zero outside) matches the fine one. ``None`` when the box gets thinner than
    :data:`MIN_BOX_NODES`. Full fine frames give full coarse frames.
    """
    if fine.is_full:
        return Frame.full(coarse_resolution)
    lo, hi = [], []
    for a, sl in zip(fine.lo, fine.interior(), strict=True):
        first, stop = a + sl.start, a + sl.stop  # fine unknowns [first, stop)
        lo.append(0 if first == 0 else (first + 2) // 2)
        hi.append(coarse_resolution if stop == fine.resolution else (stop - 3) // 2 + 1)
    if any(h - a_ < MIN_BOX_NODES for a_, h in zip(lo, hi, strict=True)):
        return None
    box = Frame(coarse_resolution, tuple(lo), tuple(h - a for a, h in zip(lo, hi, strict=True)))  # type: ignore[arg-type]
    return box.dilated()


def zero_padding(x: np.ndarray, frame: Frame) -> None:
    """Set the padding layers of a frame-shaped array to zero."""
    for axis in range(3):
        if frame.pad_lo[axis]:
            x[(slice(None),) * axis + (0,)] = 0.0
        if frame.pad_hi[axis]:
            x[(slice(None),) * axis + (-1,)] = 0.0


@dataclass
class LevelSystem:
    """The system on one grid level.

    Attributes:
        cube: the level's cube (same box, its own resolution).
        frame: the part of the grid the level's arrays cover (the whole grid, or a refinement box).
        reg_scale: s_reg, the factor of K0² (λ_reg · R).
        nodes: frame-local flat ids of the active nodes (those the data term touches), sorted.
        stencil: D as a 27-point stencil per active node (A x 27, float64).
        rhs: b on the frame, channel-last, zero away from the active nodes.
        inv_diag: 1 / diag(A) per frame node (Jacobi scaling of the smoother; 0 on padding), flat.
        dtype: the dtype of the level's vectors.
    """

    cube: GridCube
    frame: Frame
    reg_scale: float
    nodes: Int[np.ndarray, " A"]
    stencil: Float[np.ndarray, "A 27"]
    rhs: Float[np.ndarray, "R R R C"]
    inv_diag: Float[np.ndarray, " N"]
    dtype: np.dtype

    @property
    def resolution(self) -> int:
        return self.cube.resolution

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return self.rhs.shape  # type: ignore[return-value]

    @property
    def num_columns(self) -> int:
        return int(self.rhs.shape[-1])

    def empty(self, columns: int | None = None) -> np.ndarray:
        shape = self.frame.shape + (self.num_columns if columns is None else columns,)
        return np.empty(shape, dtype=self.dtype)

    def zeros(self, columns: int | None = None) -> np.ndarray:
        out = self.empty(columns)
        out.fill(0.0)
        return out

    def apply(self, x: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> np.ndarray:
        """out = A x (matrix-free bi-Laplacian plus the sparse data term); ``tmp`` is scratch.

        On a refinement frame x must be zero on the padding: then the first Laplacian is exact on
        the whole frame (missing neighbours beyond the padding would only add 0 - 0) and the
        second one exact inside the box, i.e. out is A restricted to the box's unknowns.
        """
        kernels.laplacian(x, tmp, 1.0)
        kernels.laplacian(tmp, out, self.reg_scale)
        if not self.frame.is_full:
            zero_padding(out, self.frame)
        n = self.frame.size
        offsets = stencil_offsets(self.frame.shape)
        kernels.stencil_add_matmat(self.stencil, self.nodes, offsets, x.reshape(n, -1), out.reshape(n, -1))
        return out

    def data_matrix(self) -> sp.csr_matrix:
        """D as an explicit sparse matrix over the frame's nodes."""
        n = self.frame.size
        rows = np.repeat(self.nodes, STENCIL_SIZE)
        cols = (self.nodes[:, None] + stencil_offsets(self.frame.shape)[None, :]).reshape(-1)
        vals = self.stencil.reshape(-1)
        keep = vals != 0.0
        return sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(n, n))


@dataclass(frozen=True)
class SampleCells:
    """Where the samples fall on a level: lowest cell corner, position in the cell, clamping."""

    base: Int[np.ndarray, "M 3"]
    frac: Float[np.ndarray, "M 3"]
    inside: np.ndarray  # M x 3 bool: not clamped to the border along that axis


def sample_cells(cube: GridCube, points: Float[np.ndarray, "M 3"]) -> SampleCells:
    r = cube.resolution
    raw = (np.asarray(points, dtype=np.float64) - cube.corner) / cube.spacing - 0.5
    u = np.clip(raw, 0.0, r - 1)
    base = np.minimum(np.floor(u).astype(np.int64), r - 2)
    return SampleCells(base=base, frac=u - base, inside=(raw >= 0.0) & (raw <= r - 1))


def sample_factors(samples: SurfaceSamples, config: SkinningConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample weights of the value and gradient terms: λ_p α_s and λ_g α_s.

    α_s = N_ref · a_s / A · scale_s: the on-surface samples' α sum to N_ref; normal-offset samples
    add their own share, scaled (see :func:`fite_core.skinning.surface.normal_offset_samples`).
    """
    alpha = config.reference_sample_count * samples.areas * samples.scales / samples.surface_area
    return config.value_weight * alpha, config.gradient_weight * alpha


def laplacian_diagonal_squared(resolution: int) -> Float[np.ndarray, " N"]:
    """diag(K0²) = deg² + deg per node (deg = number of axis neighbours), flat."""
    r = resolution
    deg1 = np.full(r, 2.0)
    deg1[0] = deg1[-1] = 1.0
    deg = deg1[:, None, None] + deg1[None, :, None] + deg1[None, None, :]
    return (deg * deg + deg).reshape(-1)


def build_level(
    samples: SurfaceSamples,
    cube: GridCube,
    config: SkinningConfig,
    refine_margin: int | None = None,
    dtype: np.dtype | None = None,
) -> LevelSystem:
    """Assemble the level's data term (on active nodes), right-hand sides and Jacobi diagonal.

    With ``refine_margin`` the level covers only the box of its active nodes grown by that many
    nodes (see :class:`Frame`); else the whole grid.
    """
    dtype = np.dtype(np.float32) if dtype is None else np.dtype(dtype)
    r = cube.resolution
    n = cube.num_nodes
    cells = sample_cells(cube, samples.points)
    mask = np.zeros(n, dtype=bool)
    for c in range(8):
        b = cells.base + np.array([(c >> 2) & 1, (c >> 1) & 1, c & 1])
        mask[(b[:, 0] * r + b[:, 1]) * r + b[:, 2]] = True
    nodes = np.flatnonzero(mask).astype(np.int64)
    node_map = np.full(n, -1, dtype=np.int64)
    node_map[nodes] = np.arange(nodes.size)
    vw, gw = sample_factors(samples, config)
    stencil = np.zeros((nodes.size, STENCIL_SIZE))
    rhs_act = np.zeros((nodes.size, samples.weights.shape[1]))
    grads = np.ascontiguousarray(samples.gradients * cube.side)  # ∇_u = side · ∇_x
    kernels.accumulate_data_term(
        cells.base,
        cells.frac,
        cells.inside,
        vw,
        gw,
        np.ascontiguousarray(samples.weights, dtype=np.float64),
        grads,
        r,
        node_map,
        stencil,
        rhs_act,
    )
    reg_scale = config.bilaplacian_weight * r
    frame = Frame.full(r) if refine_margin is None else refinement_frame(r, nodes, refine_margin)
    local = frame.local_ids(nodes)
    rhs = np.zeros((frame.size, rhs_act.shape[1]), dtype=dtype)
    rhs[local] = rhs_act
    diag = (reg_scale * laplacian_diagonal_squared(r)).reshape(r, r, r)[frame.global_slices()].reshape(-1)
    diag[local] += stencil[:, STENCIL_SIZE // 2]
    inv_diag = (1.0 / diag).reshape(frame.shape)
    if not frame.is_full:
        zero_padding(inv_diag, frame)
    return LevelSystem(
        cube=cube,
        frame=frame,
        reg_scale=float(reg_scale),
        nodes=local.astype(np.int64),
        stencil=stencil,
        rhs=rhs.reshape(frame.shape + (-1,)),
        inv_diag=inv_diag.reshape(-1).astype(dtype),
        dtype=np.dtype(dtype),
    )


def neumann_laplacian_matrix(resolution: int) -> sp.csr_matrix:
    """K0 as an explicit sparse matrix (N x N, C-order node ids): the slow, clear reference."""
    r = resolution
    main = np.full(r, -2.0)
    main[0] = main[-1] = -1.0
    l1 = sp.diags([np.ones(r - 1), main, np.ones(r - 1)], [-1, 0, 1], format="csr")
    eye = sp.identity(r, format="csr")
    return (sp.kron(sp.kron(l1, eye), eye) + sp.kron(sp.kron(eye, l1), eye) + sp.kron(sp.kron(eye, eye), l1)).tocsr()


def interior_ids(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """Global and frame-local flat ids of a frame's unknowns (its nodes less the padding)."""
    r = frame.resolution
    inner = frame.interior()
    ranges = [np.arange(sl.start, sl.stop) for sl in inner]
    li, lj, lk = np.meshgrid(*ranges, indexing="ij")
    local = ((li * frame.shape[1] + lj) * frame.shape[2] + lk).reshape(-1)
    gi, gj, gk = (x + a for x, a in zip((li, lj, lk), frame.lo, strict=True))
    return ((gi * r + gj) * r + gk).reshape(-1), local


def assemble_matrix(level: LevelSystem) -> sp.csc_matrix:
    """A of a level over its unknowns (float64, CSC): the direct coarse solve and the reference.

    For a box level it is the whole grid's A restricted to the box (zero outside the box).
    """
    k = neumann_laplacian_matrix(level.resolution)
    a = level.reg_scale * (k.T @ k).tocsr()
    d = level.data_matrix()
    if level.frame.is_full:
        return (a + d).tocsc()
    glob, local = interior_ids(level.frame)
    return (a[glob][:, glob] + d[local][:, local]).tocsc()


def crop_level(level: LevelSystem, frame: Frame) -> LevelSystem:
    """The same system restricted to a box ``frame`` of a full level (the operator with zero outside the box).

    Data-term rows of active nodes outside the box's unknowns are dropped, and so are stencil
    entries that reach outside them.
    """
    if not level.frame.is_full:
        raise ValueError("crop_level needs a full level")
    r = level.resolution
    inner = frame.interior()
    first = np.array([lo + sl.start for lo, sl in zip(frame.lo, inner, strict=True)])
    stop = np.array([lo + sl.stop for lo, sl in zip(frame.lo, inner, strict=True)])

    def inside(ids: np.ndarray) -> np.ndarray:
        idx = np.stack(np.unravel_index(ids, (r, r, r)), axis=-1)
        return np.all((idx >= first) & (idx < stop), axis=-1)

    keep = inside(level.nodes)
    nodes = level.nodes[keep]
    stencil = level.stencil[keep].copy()
    neighbours = nodes[:, None] + stencil_offsets((r, r, r))[None, :]
    stencil[~inside(np.clip(neighbours, 0, r**3 - 1)) | (stencil == 0.0)] = 0.0
    gs = frame.global_slices()
    inv_diag = np.ascontiguousarray(level.inv_diag.reshape(r, r, r)[gs])
    zero_padding(inv_diag, frame)
    rhs = np.ascontiguousarray(level.rhs[gs])
    zero_padding(rhs, frame)
    return LevelSystem(
        cube=level.cube,
        frame=frame,
        reg_scale=level.reg_scale,
        nodes=frame.local_ids(nodes).astype(np.int64),
        stencil=stencil,
        rhs=rhs,
        inv_diag=inv_diag.reshape(-1),
        dtype=level.dtype,
    )
