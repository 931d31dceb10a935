"""Compiled (numba) kernels of the skinning solver: stencils, transfers and column-wise vector maths.

Every kernel works on C-contiguous float arrays; grid arrays are channel-last, (R, R, R, C) with C
right-hand sides (one per joint) contiguous per node, and the "flat" view of such an array is
(N, C) with N = R³ nodes in C order (node id = (i·R + j)·R + k). Kernels are parallel over the
leading index (numba's threads, see :func:`set_threads`) and cached on disk after the first
compilation.

Dimension legend: R grid resolution, N nodes (R³), C columns (joints), A active nodes,
T taps of a 1-D transfer, M samples.
"""

from __future__ import annotations

import threading

import numba
import numpy as np
from numba import njit, prange

# numba's "workqueue" threading layer: the OpenMP layer (sharing the process with torch's and the
# BLAS's thread pools) was 20x slower here on a busy 2-core machine, its idle workers spinning
# against the other pools. workqueue must not be entered from two Python threads at once, so every
# caller of a parallel kernel holds KERNEL_LOCK (see :func:`fite_core.skinning.solver`).
if numba.config.THREADING_LAYER == "default":
    numba.config.THREADING_LAYER = "workqueue"
KERNEL_LOCK = threading.Lock()

_OPTS = {"parallel": True, "cache": True, "fastmath": False, "nogil": True}


def set_threads(num_threads: int | None) -> int:
    """Use ``num_threads`` numba threads (``None``: all configured); returns the number in use."""
    if num_threads is not None:
        numba.set_num_threads(max(1, min(int(num_threads), numba.config.NUMBA_NUM_THREADS)))
    return int(numba.get_num_threads())


@njit(**_OPTS)
def laplacian(x: np.ndarray, out: np.ndarray, scale: float) -> None:  # pragma: no cover - compiled
    """out = scale · K0 x: the 7-point graph Laplacian with replicated (Neumann) border nodes.

    K0 x at a node = Σ over its existing axis neighbours of (x_neighbour - x_node); a node on a
    cube face simply has fewer neighbours (mirror ghost = zero normal difference).
    """
    r0, r1, r2, nc = x.shape
    for i in prange(r0):
        for j in range(r1):
            for k in range(r2):
                for c in range(nc):
                    v = x[i, j, k, c]
                    s = 0.0
                    if i > 0:
                        s += x[i - 1, j, k, c] - v
                    if i < r0 - 1:
                        s += x[i + 1, j, k, c] - v
                    if j > 0:
                        s += x[i, j - 1, k, c] - v
                    if j < r1 - 1:
                        s += x[i, j + 1, k, c] - v
                    if k > 0:
                        s += x[i, j, k - 1, c] - v
                    if k < r2 - 1:
                        s += x[i, j, k + 1, c] - v
                    out[i, j, k, c] = scale * s


@njit(**_OPTS)
def column_dots(x: np.ndarray, y: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """Σ_n x[n, c] · y[n, c] per column, accumulated in float64 (flat views)."""
    n, nc = x.shape
    nblocks = 64
    partial = np.zeros((nblocks, nc))
    step = (n + nblocks - 1) // nblocks
    for b in prange(nblocks):
        lo = b * step
        hi = min(n, lo + step)
        for i in range(lo, hi):
            for c in range(nc):
                partial[b, c] += np.float64(x[i, c]) * np.float64(y[i, c])
    return partial.sum(axis=0)


@njit(**_OPTS)
def axpy_columns(y: np.ndarray, a: np.ndarray, x: np.ndarray) -> None:  # pragma: no cover - compiled
    """y[:, c] += a[c] · x[:, c] (flat views)."""
    n, nc = y.shape
    for i in prange(n):
        for c in range(nc):
            y[i, c] += a[c] * x[i, c]


@njit(**_OPTS)
def xpay_columns(y: np.ndarray, b: np.ndarray, x: np.ndarray) -> None:  # pragma: no cover - compiled
    """y[:, c] = x[:, c] + b[c] · y[:, c] (flat views)."""
    n, nc = y.shape
    for i in prange(n):
        for c in range(nc):
            y[i, c] = x[i, c] + b[c] * y[i, c]


@njit(**_OPTS)
def diag_scale(out: np.ndarray, inv_diag: np.ndarray, x: np.ndarray, s: float) -> None:  # pragma: no cover
    """out[n, c] = s · inv_diag[n] · x[n, c] (flat views)."""
    n, nc = x.shape
    for i in prange(n):
        f = s * inv_diag[i]
        for c in range(nc):
            out[i, c] = f * x[i, c]


@njit(**_OPTS)
def chebyshev_step(
    x: np.ndarray, d: np.ndarray, r: np.ndarray, ad: np.ndarray, inv_diag: np.ndarray, c1: float, c2: float
) -> None:  # pragma: no cover - compiled
    """One Chebyshev update (flat views): r -= A d; d = c1 d + c2 D⁻¹ r; x += d."""
    n, nc = x.shape
    for i in prange(n):
        f = c2 * inv_diag[i]
        for c in range(nc):
            rr = r[i, c] - ad[i, c]
            r[i, c] = rr
            dd = c1 * d[i, c] + f * rr
            d[i, c] = dd
            x[i, c] += dd


@njit(**_OPTS)
def subtract_into(out: np.ndarray, a: np.ndarray, b: np.ndarray) -> None:  # pragma: no cover - compiled
    """out = a - b (flat views)."""
    n, nc = out.shape
    for i in prange(n):
        for c in range(nc):
            out[i, c] = a[i, c] - b[i, c]


@njit(**_OPTS)
def clamp_and_normalise(x: np.ndarray, eps: float) -> np.ndarray:  # pragma: no cover - compiled
    """Clamp every value to [0, 1] and divide each row by its sum; rows summing below eps are flagged.

    Returns a boolean array, True for the rows left untouched because their clamped sum is < eps.
    """
    n, nc = x.shape
    bad = np.zeros(n, dtype=np.bool_)
    for i in prange(n):
        s = 0.0
        for c in range(nc):
            v = x[i, c]
            if v < 0.0:
                v = 0.0
            elif v > 1.0:
                v = 1.0
            x[i, c] = v
            s += v
        if s < eps:
            bad[i] = True
        else:
            inv = 1.0 / s
            for c in range(nc):
                x[i, c] = x[i, c] * inv
    return bad


@njit(cache=True, nogil=True)
def accumulate_data_term(
    base: np.ndarray,
    frac: np.ndarray,
    inside: np.ndarray,
    value_weight: np.ndarray,
    gradient_weight: np.ndarray,
    values: np.ndarray,
    gradients: np.ndarray,
    resolution: int,
    node_map: np.ndarray,
    stencil: np.ndarray,
    rhs: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Accumulate the data term of every sample into a 27-point stencil and the right-hand sides.

    For sample s in the cell with lowest corner ``base[s]`` at fractional position ``frac[s]``:
    stencil[a, o] += vw φ_c φ_c' + gw Σ_axes ∂φ_c ∂φ_c' and rhs[a] += vw φ_c v + gw Σ_axes ∂φ_c g
    for corners c (active index a = node_map[node c]) and c' (offset o from c). Gradients of the
    trilinear weights are per unit-cube coordinate (x resolution) and zero along clamped axes.
    Serial on purpose: samples of one cell write the same entries.
    """
    m = base.shape[0]
    nc = values.shape[1]
    r = resolution
    phi = np.empty(8)
    dphi = np.empty((3, 8))
    nodes = np.empty(8, dtype=np.int64)
    for s in range(m):
        for c in range(8):
            b0 = (c >> 2) & 1
            b1 = (c >> 1) & 1
            b2 = c & 1
            f0 = frac[s, 0] if b0 else 1.0 - frac[s, 0]
            f1 = frac[s, 1] if b1 else 1.0 - frac[s, 1]
            f2 = frac[s, 2] if b2 else 1.0 - frac[s, 2]
            phi[c] = f0 * f1 * f2
            s0 = r if b0 else -r
            s1 = r if b1 else -r
            s2 = r if b2 else -r
            dphi[0, c] = s0 * f1 * f2 if inside[s, 0] else 0.0
            dphi[1, c] = f0 * s1 * f2 if inside[s, 1] else 0.0
            dphi[2, c] = f0 * f1 * s2 if inside[s, 2] else 0.0
            nodes[c] = ((base[s, 0] + b0) * r + base[s, 1] + b1) * r + base[s, 2] + b2
        vw = value_weight[s]
        gw = gradient_weight[s]
        for c in range(8):
            a = node_map[nodes[c]]
            for c2 in range(8):
                o = (((c2 >> 2) & 1) - ((c >> 2) & 1) + 1) * 9
                o += (((c2 >> 1) & 1) - ((c >> 1) & 1) + 1) * 3
                o += (c2 & 1) - (c & 1) + 1
                stencil[a, o] += vw * phi[c] * phi[c2] + gw * (
                    dphi[0, c] * dphi[0, c2] + dphi[1, c] * dphi[1, c2] + dphi[2, c] * dphi[2, c2]
                )
            for j in range(nc):
                rhs[a, j] += vw * phi[c] * values[s, j] + gw * (
                    dphi[0, c] * gradients[s, 0, j] + dphi[1, c] * gradients[s, 1, j] + dphi[2, c] * gradients[s, 2, j]
                )


@njit(**_OPTS)
def stencil_add_matmat(
    stencil: np.ndarray, nodes: np.ndarray, offsets: np.ndarray, x: np.ndarray, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """out[nodes[a]] += Σ_o stencil[a, o] · x[nodes[a] + offsets[o]] (flat views; 27-point data term)."""
    na = nodes.shape[0]
    no = offsets.shape[0]
    nc = x.shape[1]
    for a in prange(na):
        row = nodes[a]
        for o in range(no):
            coef = stencil[a, o]
            if coef == 0.0:
                continue
            src = row + offsets[o]
            for c in range(nc):
                out[row, c] += coef * x[src, c]


@njit(**_OPTS)
def transfer_3d(
    x: np.ndarray,
    idx_i: np.ndarray,
    w_i: np.ndarray,
    idx_j: np.ndarray,
    w_j: np.ndarray,
    idx_k: np.ndarray,
    w_k: np.ndarray,
    out: np.ndarray,
    accumulate: bool,
) -> None:  # pragma: no cover - compiled
    """Separable 3-D transfer in one pass, prolongation and restriction alike (channel-last arrays).

    out[I, J, K] (+)= Σ_abc w_i[I, a] w_j[J, b] w_k[K, c] · x[idx_i[I, a], idx_j[J, b], idx_k[K, c]].
    """
    ni, nj, nk, nc = out.shape
    ti, tj, tk = idx_i.shape[1], idx_j.shape[1], idx_k.shape[1]
    for i in prange(ni):
        acc = np.empty(nc)
        for j in range(nj):
            for k in range(nk):
                for c in range(nc):
                    acc[c] = 0.0
                for a in range(ti):
                    wa = w_i[i, a]
                    if wa == 0.0:
                        continue
                    ia = idx_i[i, a]
                    for b in range(tj):
                        wab = wa * w_j[j, b]
                        if wab == 0.0:
                            continue
                        jb = idx_j[j, b]
                        for t in range(tk):
                            wt = wab * w_k[k, t]
                            if wt == 0.0:
                                continue
                            kt = idx_k[k, t]
                            for c in range(nc):
                                acc[c] += wt * x[ia, jb, kt, c]
                if accumulate:
                    for c in range(nc):
                        out[i, j, k, c] += acc[c]
                else:
                    for c in range(nc):
                        out[i, j, k, c] = acc[c]


@njit(**_OPTS)
def cg_update(
    x: np.ndarray, r: np.ndarray, p: np.ndarray, q: np.ndarray, alpha: np.ndarray
) -> np.ndarray:  # pragma: no cover - compiled
    """x += α p; r -= α q (column-wise α, flat views); returns Σ r² per column (float64)."""
    n, nc = x.shape
    nblocks = 64
    partial = np.zeros((nblocks, nc))
    step = (n + nblocks - 1) // nblocks
    for bl in prange(nblocks):
        lo = bl * step
        hi = min(n, lo + step)
        for i in range(lo, hi):
            for c in range(nc):
                x[i, c] += alpha[c] * p[i, c]
                rr = r[i, c] - alpha[c] * q[i, c]
                r[i, c] = rr
                partial[bl, c] += np.float64(rr) * np.float64(rr)
    return partial.sum(axis=0)


@njit(**_OPTS)
def chebyshev_start(
    f: np.ndarray,
    ax: np.ndarray,
    use_ax: bool,
    res: np.ndarray,
    d: np.ndarray,
    x: np.ndarray,
    inv_diag: np.ndarray,
    s: float,
) -> None:  # pragma: no cover - compiled
    """First Chebyshev step (flat views): res = f (- A x if use_ax); d = s D⁻¹ res; x = d, or x += d if use_ax."""
    n, nc = f.shape
    for i in prange(n):
        g = s * inv_diag[i]
        for c in range(nc):
            rr = f[i, c] - ax[i, c] if use_ax else f[i, c]
            res[i, c] = rr
            dd = g * rr
            d[i, c] = dd
            if use_ax:
                x[i, c] += dd
            else:
                x[i, c] = dd
