"""Geometric multigrid for the skinning system: V-cycle-preconditioned CG, nested coarse to fine.

Design (why it is fast):

* Levels halve the resolution (R, R/2, ..., ≤ 8); every level rediscretises the same energy
  (the same samples, the bi-Laplacian weight ∝ 1/h), so a coarse operator approximates the
  Galerkin product PᵀAP of the finer one without forming it.
* Transfers are cell-centred: trilinear prolongation P (weights 3/4, 1/4 per axis, border
  replicated) and restriction Pᵀ, separable tables applied in one pass.
* Smoother: Chebyshev polynomial in D⁻¹A (Jacobi-scaled), the same polynomial before and after
  the coarse correction, so the V-cycle is a symmetric positive definite preconditioner for CG.
  The bi-Laplacian is fourth order and its coarse correction with linear transfers is not exact,
  so the V-cycle is used inside CG rather than alone.
* Coarsest level (8³ by default): Cholesky of the assembled matrix, factored once, all
  columns per solve.
* Nested iteration: solve the coarsest level, carry the solution up by tricubic interpolation,
  run a few PCG iterations there, and so on to the finest level, where the start is already
  right at the coarse scales.
* Local refinement: far from the body the field is smooth, and the next-coarser solution,
  interpolated, is already right there. So the finest level is solved only in a box around the
  body's surface cells (a correction that is zero outside; for the default body in its canonical
  pose the box is about a quarter of the grid), with the whole grid's residual as its right-hand
  side and a V-cycle over boxes on every level (each a Dirichlet-zero restriction of that
  level's operator, so coarse and fine box operators stay consistent).
* All joints (columns) share every operator, the smoother's diagonal, the eigenvalue estimates
  and the LU factors; the columns are iterated together (column-wise CG coefficients), so each
  sweep over the grid serves every joint at once.

Dimension legend: R resolution, N nodes, C columns (joints).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse.linalg as spla

from fite_core.skinning import kernels
from fite_core.skinning.config import SolverSettings
from fite_core.skinning.grid import Transfer1D, prolongation_1d, restriction_1d
from fite_core.skinning.system import (
    Frame,
    LevelSystem,
    assemble_matrix,
    interior_ids,
    stencil_offsets,
    zero_padding,
)

log = logging.getLogger(__name__)

DENSE_COARSE_MAX = 4096  # coarsest systems up to this size are factored densely (Cholesky)

IterationCallback = Callable[[int, int, float], None]
"""Called with (level index, iteration, largest relative residual) after each PCG iteration."""


def _flat(x: np.ndarray) -> np.ndarray:
    return x.reshape(-1, x.shape[-1])


def frame_prolongation(fine: Frame, coarse: Frame, cubic: bool = False) -> tuple[Transfer1D, ...]:
    """Per-axis interpolation tables from a coarse frame onto a fine frame.

    Fine padding rows get no weight; taps on coarse nodes outside the coarse frame are dropped
    (the coarse correction is zero there).
    """
    base = prolongation_1d(coarse.resolution, cubic=cubic)
    out = []
    for axis in range(3):
        lo, n = fine.lo[axis], fine.shape[axis]
        index = base.index[lo : lo + n] - coarse.lo[axis]
        weights = base.weights[lo : lo + n].copy()
        ok = (index >= 0) & (index < coarse.shape[axis])
        if fine.pad_lo[axis]:
            ok[0] = False
        if fine.pad_hi[axis]:
            ok[-1] = False
        out.append(
            Transfer1D(index=np.where(ok, index, 0), weights=np.where(ok, weights, 0.0), size_in=coarse.shape[axis])
        )
    return tuple(out)


def frame_restriction(fine: Frame, coarse: Frame) -> tuple[Transfer1D, ...]:
    """Per-axis restriction tables (transpose of the linear prolongation) from a fine frame to a coarse frame."""
    base = restriction_1d(coarse.resolution)
    out = []
    for axis in range(3):
        lo, n = fine.lo[axis], fine.shape[axis]
        clo, cn = coarse.lo[axis], coarse.shape[axis]
        local = base.index[clo : clo + cn] - lo
        weights = base.weights[clo : clo + cn].copy()
        first = 1 if fine.pad_lo[axis] else 0
        last = n - 2 if fine.pad_hi[axis] else n - 1
        ok = (local >= first) & (local <= last) & (weights != 0.0)
        if coarse.pad_lo[axis]:
            ok[0] = False
        if coarse.pad_hi[axis]:
            ok[-1] = False
        out.append(Transfer1D(index=np.where(ok, local, 0), weights=np.where(ok, weights, 0.0), size_in=n))
    return tuple(out)


def transfer_3d(x: np.ndarray, ops: tuple[Transfer1D, ...], out: np.ndarray, accumulate: bool = False) -> np.ndarray:
    """Apply per-axis 1-D transfer tables to a channel-last array in one pass (out = or += T x)."""
    w = [op.weights.astype(x.dtype) for op in ops]
    kernels.transfer_3d(x, ops[0].index, w[0], ops[1].index, w[1], ops[2].index, w[2], out, accumulate)
    return out


@dataclass
class PCGResult:
    """Outcome of a PCG run: iterations done, final largest relative residual, per-column residuals."""

    iterations: int
    residual: float
    column_residuals: np.ndarray = field(repr=False)


@dataclass
class _Buffers:
    res: np.ndarray
    d: np.ndarray
    ad: np.ndarray
    tmp: np.ndarray
    f: np.ndarray | None = None  # right-hand side of a coarse level inside the V-cycle
    e: np.ndarray | None = None  # correction of a coarse level inside the V-cycle


class Multigrid:
    """The level hierarchy with its smoother data, coarse factorisation and buffers.

    Args:
        levels: level systems from the finest to the coarsest (each half the previous resolution).
        settings: solver settings.
    """

    def __init__(self, levels: list[LevelSystem], settings: SolverSettings) -> None:
        self.levels = levels
        self.settings = settings
        self._buffers: dict[int, _Buffers] = {}
        self.prolong: list[tuple[Transfer1D, ...]] = []
        self.restrict: list[tuple[Transfer1D, ...]] = []
        for fine, coarse in zip(levels[:-1], levels[1:], strict=True):
            self.prolong.append(frame_prolongation(fine.frame, coarse.frame))
            self.restrict.append(frame_restriction(fine.frame, coarse.frame))
        self._coarse_ids = interior_ids(levels[-1].frame)[1]
        matrix = assemble_matrix(levels[-1])
        if matrix.shape[0] <= DENSE_COARSE_MAX:
            self._chol = sla.cho_factor(matrix.toarray())
            self._lu = None
        else:
            self._chol, self._lu = None, spla.splu(matrix)
        self.lambda_max = [self._estimate_lambda_max(i) for i in range(len(levels) - 1)]
        log.debug("multigrid levels %s, lambda_max %s", [lv.resolution for lv in levels], self.lambda_max)

    # ------------------------------------------------------------------ set-up
    def _estimate_lambda_max(self, index: int) -> float:
        lvl = self.levels[index]
        rng = np.random.default_rng(index)
        v = rng.standard_normal(lvl.shape[:3] + (1,)).astype(lvl.dtype)
        av, tmp = np.empty_like(v), np.empty_like(v)
        lam = 1.0
        for _ in range(self.settings.power_iterations):
            v /= np.linalg.norm(v)
            lvl.apply(v, av, tmp)
            kernels.diag_scale(_flat(v), lvl.inv_diag, _flat(av), 1.0)
            lam = float(np.linalg.norm(v))
        return lam * self.settings.lambda_max_safety

    def buffers(self, index: int) -> _Buffers:
        if index not in self._buffers:
            lvl = self.levels[index]
            buf = _Buffers(res=lvl.empty(), d=lvl.empty(), ad=lvl.empty(), tmp=lvl.empty())
            if index > 0:
                buf.f, buf.e = lvl.empty(), lvl.empty()
            self._buffers[index] = buf
        return self._buffers[index]

    def release(self) -> None:
        """Drop the work buffers (the solve is over)."""
        self._buffers.clear()

    # ------------------------------------------------------------------ pieces
    def coarse_solve(self, f: np.ndarray, out: np.ndarray) -> np.ndarray:
        ids = self._coarse_ids
        rhs = _flat(f)[ids].astype(np.float64)
        sol = sla.cho_solve(self._chol, rhs) if self._lu is None else self._lu.solve(rhs)
        if not self.levels[-1].frame.is_full:
            out.fill(0.0)
        _flat(out)[ids] = sol
        return out

    def _chebyshev(self, index: int, f: np.ndarray, x: np.ndarray, zero_start: bool, want_residual: bool) -> None:
        """Chebyshev smoothing of A x = f on a level; leaves f - A x in the residual buffer if asked."""
        lvl, buf = self.levels[index], self.buffers(index)
        upper = self.lambda_max[index]
        lower = upper / self.settings.chebyshev_ratio
        theta, delta = 0.5 * (upper + lower), 0.5 * (upper - lower)
        sigma = theta / delta
        rho = 1.0 / sigma
        r, d, ad = _flat(buf.res), _flat(buf.d), _flat(buf.ad)
        if not zero_start:
            lvl.apply(x, buf.ad, buf.tmp)
        kernels.chebyshev_start(_flat(f), ad, not zero_start, r, d, _flat(x), lvl.inv_diag, 1.0 / theta)
        for _ in range(self.settings.smoothing_degree - 1):
            lvl.apply(buf.d, buf.ad, buf.tmp)
            rho_new = 1.0 / (2.0 * sigma - rho)
            kernels.chebyshev_step(_flat(x), d, r, ad, lvl.inv_diag, rho_new * rho, 2.0 * rho_new / delta)
            rho = rho_new
        if want_residual:
            lvl.apply(buf.d, buf.ad, buf.tmp)
            kernels.axpy_columns(r, -np.ones(r.shape[1], dtype=r.dtype), ad)

    def vcycle(self, index: int, f: np.ndarray, e: np.ndarray) -> np.ndarray:
        """e ≈ A⁻¹ f on level ``index`` by one V-cycle (symmetric: usable as a CG preconditioner)."""
        if index == len(self.levels) - 1:
            return self.coarse_solve(f, e)
        buf = self.buffers(index)
        self._chebyshev(index, f, e, zero_start=True, want_residual=True)
        coarse = self.buffers(index + 1)
        assert coarse.f is not None and coarse.e is not None
        transfer_3d(buf.res, self.restrict[index], coarse.f)
        self.vcycle(index + 1, coarse.f, coarse.e)
        transfer_3d(coarse.e, self.prolong[index], e, accumulate=True)
        self._chebyshev(index, f, e, zero_start=False, want_residual=False)
        return e

    def interpolate(self, index: int, coarse_x: np.ndarray) -> np.ndarray:
        """Carry a whole-grid solution of level ``index + 1`` onto the whole grid of level ``index``."""
        return interpolate_full(coarse_x, self.levels[index].resolution, self.settings.cubic_interpolation)

    def box_residual(self, u: np.ndarray) -> np.ndarray:
        """(b - A u) on the finest level's box for a whole-grid u (the whole grid's A, restricted to the box)."""
        lvl = self.levels[0]
        frame = lvl.frame
        grown = frame.dilated()
        uq = np.ascontiguousarray(u[grown.global_slices()])
        y, z = np.empty_like(uq), np.empty_like(uq)
        kernels.laplacian(uq, y, 1.0)
        kernels.laplacian(y, z, lvl.reg_scale)
        del uq, y
        inner = tuple(slice(a - g, a - g + n) for a, g, n in zip(frame.lo, grown.lo, frame.shape, strict=True))
        au = np.ascontiguousarray(z[inner])
        del z
        up = np.ascontiguousarray(u[frame.global_slices()])
        kernels.stencil_add_matmat(lvl.stencil, lvl.nodes, stencil_offsets(frame.shape), _flat(up), _flat(au))
        kernels.subtract_into(_flat(au), _flat(lvl.rhs), _flat(au))
        zero_padding(au, frame)
        return au

    def pcg(
        self,
        index: int,
        x: np.ndarray,
        b: np.ndarray,
        tolerance: float,
        max_iterations: int,
        callback: IterationCallback | None = None,
    ) -> PCGResult:
        """Column-wise preconditioned CG for A x = b on level ``index`` from the start ``x`` (updated in place)."""
        lvl = self.levels[index]
        buf = self.buffers(index)
        r, z, p = lvl.empty(), lvl.empty(), lvl.empty()
        q = buf.ad  # free whenever the V-cycle is not running
        fr, fz, fp, fq, fx = _flat(r), _flat(z), _flat(p), _flat(q), _flat(x)
        lvl.apply(x, q, buf.tmp)
        kernels.subtract_into(fr, _flat(b), fq)
        b_norm = np.sqrt(kernels.column_dots(_flat(b), _flat(b)))
        b_norm = np.where(b_norm > 0, b_norm, 1.0)
        rel = np.sqrt(kernels.column_dots(fr, fr)) / b_norm
        iterations = 0
        if rel.max() > tolerance:
            self.vcycle(index, r, z)
            fp[:] = fz
            rz = kernels.column_dots(fr, fz)
            for iterations in range(1, max_iterations + 1):  # noqa: B007 - the count is returned
                lvl.apply(p, q, buf.tmp)
                pq = kernels.column_dots(fp, fq)
                alpha = np.where((pq > 0) & (rel > tolerance), rz / np.where(pq > 0, pq, 1.0), 0.0)
                rel = np.sqrt(kernels.cg_update(fx, fr, fp, fq, alpha.astype(x.dtype))) / b_norm
                if callback is not None:
                    callback(index, iterations, float(rel.max()))
                if rel.max() <= tolerance:
                    break
                self.vcycle(index, r, z)
                rz_new = kernels.column_dots(fr, fz)
                beta = np.where(rz > 0, rz_new / np.where(rz > 0, rz, 1.0), 0.0)
                kernels.xpay_columns(fp, beta.astype(x.dtype), fz)
                rz = rz_new
        return PCGResult(iterations=iterations, residual=float(rel.max()), column_residuals=rel)

    def solve_nested(
        self, callback: IterationCallback | None = None, check: Callable[[], None] | None = None
    ) -> tuple[np.ndarray, list[PCGResult]]:
        """Coarse-to-fine solve of every (whole-grid) level's own system; the finest solution and per-level results."""
        s = self.settings
        coarse = self.levels[-1]
        x = self.coarse_solve(coarse.rhs, coarse.empty())
        results: list[PCGResult] = []
        for index in range(len(self.levels) - 2, -1, -1):
            if check is not None:
                check()
            x = self.interpolate(index, x)
            lvl = self.levels[index]
            finest = index == 0
            res = self.pcg(
                index,
                x,
                lvl.rhs,
                s.fine_tolerance if finest else s.level_tolerance,
                s.max_fine_iterations if finest else s.max_level_iterations,
                callback,
            )
            log.debug("level %d (R=%d): %s", index, lvl.resolution, res)
            results.append(res)
        return x, results

    def refine(self, u: np.ndarray, callback: IterationCallback | None = None) -> PCGResult:
        """Correct a whole-grid start ``u`` of the finest level inside its box, in place.

        u += δ with A_BB δ = (b - A u)_B (δ zero outside the box B).
        """
        lvl = self.levels[0]
        r = self.box_residual(u)
        delta = lvl.zeros()
        res = self.pcg(0, delta, r, self.settings.fine_tolerance, self.settings.max_fine_iterations, callback)
        del r
        inner = lvl.frame.interior()
        target = tuple(
            slice(g.start + i.start, g.start + i.stop) for g, i in zip(lvl.frame.global_slices(), inner, strict=True)
        )
        u[target] += delta[inner]
        log.debug("refinement box %s at R=%d: %s", lvl.frame.shape, lvl.resolution, res)
        return res


def interpolate_full(coarse_x: np.ndarray, fine_resolution: int, cubic: bool = True) -> np.ndarray:
    """Tricubic (or trilinear) interpolation of a whole-grid coarse array onto the whole fine grid."""
    ops = frame_prolongation(Frame.full(fine_resolution), Frame.full(coarse_x.shape[0]), cubic=cubic)
    out = np.empty((fine_resolution,) * 3 + (coarse_x.shape[-1],), dtype=coarse_x.dtype)
    return transfer_3d(coarse_x, ops, out)


def expected_fine_iterations(settings: SolverSettings) -> int:
    """Upper bound of finest-level iterations (for progress totals)."""
    return max(1, settings.max_fine_iterations)


def level_resolutions(resolution: int, settings: SolverSettings) -> list[int]:
    """Resolutions of the hierarchy: halve while even and above the coarsest resolution."""
    out = [resolution]
    while out[-1] % 2 == 0 and out[-1] > settings.coarsest_resolution:
        out.append(out[-1] // 2)
    return out


def grid_bytes(resolution: int, columns: int, itemsize: int) -> int:
    return int(resolution) ** 3 * columns * itemsize


def estimated_peak_bytes(resolution: int, columns: int, settings: SolverSettings, samples: int) -> int:
    """A conservative estimate of the solve's peak memory (bytes).

    Finest level: x, b, r, z, p and 4 V-cycle buffers (9 grids of C columns, float32), coarser
    levels an eighth each, the output transposition (1 grid), the sample rows of the data
    term and the coarse LU factors.
    """
    per_grid = grid_bytes(resolution, columns, 4)
    levels = level_resolutions(resolution, settings)
    grids = 10 * per_grid + sum(11 * grid_bytes(r, columns, 4) for r in levels[1:])
    sample_bytes = samples * (8 * 8 * 4 * 3 + columns * 4 * 8 * 2)
    coarse_bytes = int(200 * levels[-1] ** 3 * 8 * math.log2(max(levels[-1], 2)))
    return int(grids + sample_bytes + coarse_bytes)
