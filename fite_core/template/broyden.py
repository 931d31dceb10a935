"""Batched Broyden root finding in 3D, as plain functions.

Solves ``g(p) = 0`` for many independent rows at once (a row = one posed point and one
initialisation), with Broyden's "good" method in inverse form: the step is ``dp = -H g`` with
``H`` an approximation of the inverse Jacobian, and after each step ``H`` gets the rank-one
(Sherman-Morrison) update that makes it satisfy the secant condition ``H dg = dp``:

    H <- H + (dp - H dg) (dp^T H) / (dp^T H dg).

Each row stops as soon as its residual norm is below the tolerance. The fast path
(:func:`broyden_solve`) keeps only the unfinished rows in the work set at each step (so the
cost falls as rows converge); :func:`broyden_solve_reference` is the slow, clear version: one
row at a time in a Python loop. Both return the best iterate seen (lowest residual norm).

The residual function takes the row indices it is asked about and their current points, so a
caller can look up per-row data (targets, transforms) without the solver knowing about it.

Dimension legend: R rows (independent problems), A active rows (a subset of R).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor

from fite_core.errors import ShapeError

ResidualFn = Callable[[Int[Tensor, " A"], Float[Tensor, "A 3"]], Float[Tensor, "A 3"]]
"""``residual_fn(rows, points) -> g(points)`` for the given row indices."""

SECANT_EPS = 1e-12
"""Updates whose denominator ``dp^T H dg`` is smaller than this in magnitude are skipped."""


@dataclass(frozen=True)
class BroydenResult:
    """Result of a Broyden solve.

    Attributes:
        points: the best iterate of each row (lowest residual norm seen).
        residual_norm: its residual norm.
        converged: whether that norm is below the tolerance.
        steps: Broyden steps taken by the row (0 if it started converged).
    """

    points: Float[Tensor, "R 3"]
    residual_norm: Float[Tensor, " R"]
    converged: Bool[Tensor, " R"]
    steps: Int[Tensor, " R"]


def broyden_update(
    inv_jacobian: Float[Tensor, "A 3 3"], dp: Float[Tensor, "A 3"], dg: Float[Tensor, "A 3"]
) -> Float[Tensor, "A 3 3"]:
    """Sherman-Morrison update of the inverse Jacobian (good Broyden); degenerate rows keep theirs."""
    h_dg = (inv_jacobian @ dg[..., None])[..., 0]
    dp_h = (dp[..., None, :] @ inv_jacobian)[..., 0, :]
    denom = (dp * h_dg).sum(-1)
    ok = denom.abs() > SECANT_EPS
    safe = torch.where(ok, denom, torch.ones_like(denom))
    update = (dp - h_dg)[..., :, None] * dp_h[..., None, :] / safe[..., None, None]
    return inv_jacobian + torch.where(ok[..., None, None], update, torch.zeros_like(update))


def _check(points: Tensor, inv_jacobian: Tensor) -> None:
    if points.ndim != 2 or points.shape[1] != 3 or inv_jacobian.shape != (points.shape[0], 3, 3):
        raise ShapeError(
            f"start points {tuple(points.shape)} and inverse Jacobians {tuple(inv_jacobian.shape)}",
            accepted="R x 3 points and R x 3 x 3 inverse Jacobians",
        )


def broyden_solve(
    residual_fn: ResidualFn,
    start: Float[Tensor, "R 3"],
    inv_jacobian: Float[Tensor, "R 3 3"],
    max_steps: int,
    tolerance: float,
) -> BroydenResult:
    """Vectorised Broyden over rows; finished rows leave the work set (the fast path).

    The state of the unfinished rows (iterate, residual, inverse Jacobian, best iterate) is kept
    compacted; a row's best iterate is written to the output when it leaves (converged, no longer
    finite, or out of steps), so each step costs one ``nonzero`` and a few ``index_select``.
    """
    _check(start, inv_jacobian)
    num_rows = start.shape[0]
    device = start.device
    all_rows = torch.arange(num_rows, device=device)
    g0 = residual_fn(all_rows, start)
    norm0 = g0.norm(dim=-1)
    out_p = start.clone()
    out_norm = norm0.clone()
    out_steps = torch.zeros(num_rows, dtype=torch.long, device=device)
    active = torch.nonzero(norm0 >= tolerance)[:, 0]
    p, g, h = start[active], g0[active], inv_jacobian[active]
    best_p, best_norm = p.clone(), norm0[active]
    for step in range(1, max_steps + 1):
        if active.numel() == 0:
            break
        dp = -(h @ g[..., None])[..., 0]
        p = p + dp
        g_new = residual_fn(active, p)
        norm = g_new.norm(dim=-1)
        better = norm < best_norm
        best_p = torch.where(better[:, None], p, best_p)
        best_norm = torch.where(better, norm, best_norm)
        h = broyden_update(h, dp, g_new - g)
        g = g_new
        done = (norm < tolerance) | ~torch.isfinite(norm)
        if step == max_steps:
            done = torch.ones_like(done)
        if not bool(done.any()):
            continue
        leave = torch.nonzero(done)[:, 0]
        rows = active[leave]
        out_p[rows] = best_p[leave]
        out_norm[rows] = best_norm[leave]
        out_steps[rows] = step
        stay = torch.nonzero(~done)[:, 0]
        active, p, g, h = active[stay], p[stay], g[stay], h[stay]
        best_p, best_norm = best_p[stay], best_norm[stay]
    return BroydenResult(points=out_p, residual_norm=out_norm, converged=out_norm < tolerance, steps=out_steps)


def broyden_solve_reference(
    residual_fn: ResidualFn,
    start: Float[Tensor, "R 3"],
    inv_jacobian: Float[Tensor, "R 3 3"],
    max_steps: int,
    tolerance: float,
) -> BroydenResult:
    """The same method one row at a time, written for clarity (slow: use on a few rows only)."""
    _check(start, inv_jacobian)
    out_p, out_norm, out_steps = [], [], []
    for r in range(start.shape[0]):
        row = torch.tensor([r], device=start.device)
        p = start[r]
        h = inv_jacobian[r]
        g = residual_fn(row, p[None])[0]
        best_p, best_norm, steps = p, g.norm(), 0
        while best_norm >= tolerance and steps < max_steps:
            dp = -h @ g
            p = p + dp
            g_new = residual_fn(row, p[None])[0]
            steps += 1
            if g_new.norm() < best_norm:
                best_p, best_norm = p, g_new.norm()
            dg = g_new - g
            denom = dp @ h @ dg
            if denom.abs() > SECANT_EPS:
                h = h + torch.outer(dp - h @ dg, dp @ h) / denom
            g = g_new
            if not torch.isfinite(g.norm()):
                break
        out_p.append(best_p)
        out_norm.append(best_norm)
        out_steps.append(steps)
    norm = torch.stack(out_norm)
    return BroydenResult(
        points=torch.stack(out_p),
        residual_norm=norm,
        converged=norm < tolerance,
        steps=torch.tensor(out_steps, dtype=torch.long, device=start.device),
    )
