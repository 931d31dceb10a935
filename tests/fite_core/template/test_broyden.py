import pytest
import torch

from fite_core.errors import ShapeError
from fite_core.template.broyden import broyden_solve, broyden_solve_reference, broyden_update


def _problem(rows: int, seed: int = 0, dtype: torch.dtype = torch.float32):
    """g(p) = A p + 0.2 sin(3p) - b per row: smooth, nonlinear, with a known root p*."""
    g = torch.Generator().manual_seed(seed)
    a = (torch.eye(3) + 0.3 * torch.randn(rows, 3, 3, generator=g)).to(dtype)
    root = torch.randn(rows, 3, generator=g).to(dtype)
    b = (a @ root[..., None])[..., 0] + 0.2 * torch.sin(3 * root)

    def residual(idx, p):
        return (a[idx] @ p[..., None])[..., 0] + 0.2 * torch.sin(3 * p) - b[idx]

    start = root + 0.1 * torch.randn(rows, 3, generator=g).to(dtype)
    inv_a = torch.linalg.inv(a)
    return residual, start, inv_a, root


def test_update_satisfies_the_secant_condition():
    g = torch.Generator().manual_seed(1)
    h = torch.randn(5, 3, 3, generator=g)
    dp, dg = torch.randn(5, 3, generator=g), torch.randn(5, 3, generator=g)
    h_new = broyden_update(h, dp, dg)
    assert torch.allclose((h_new @ dg[..., None])[..., 0], dp, atol=1e-5)
    # a degenerate secant (dg = 0) leaves H unchanged instead of producing NaN
    assert torch.equal(broyden_update(h, dp, torch.zeros_like(dg)), h)


def test_fast_solver_matches_the_reference_and_finds_the_roots():
    # float64, so that batched and one-row arithmetic agree to rounding and the paths can be compared
    residual, start, inv_a, root = _problem(64, dtype=torch.float64)
    fast = broyden_solve(residual, start, inv_a, max_steps=50, tolerance=1e-9)
    ref = broyden_solve_reference(residual, start, inv_a, max_steps=50, tolerance=1e-9)
    assert fast.converged.all()
    assert torch.equal(fast.steps, ref.steps)
    assert torch.allclose(fast.points, ref.points, atol=1e-10)
    assert torch.allclose(fast.residual_norm, ref.residual_norm, atol=1e-12)
    assert (fast.points - root).norm(dim=-1).median() < 1e-8


def test_float32_solve_reaches_the_tolerance():
    residual, start, inv_a, root = _problem(256)
    fast = broyden_solve(residual, start, inv_a, max_steps=50, tolerance=1e-5)
    assert fast.converged.all() and (fast.residual_norm < 1e-5).all()
    assert (fast.points - root).norm(dim=-1).median() < 1e-5


def test_out_of_steps_rows_are_not_converged_and_keep_their_best_iterate():
    residual, start, inv_a, _ = _problem(16)
    res = broyden_solve(residual, start, inv_a, max_steps=1, tolerance=1e-12)
    assert not res.converged.any() and (res.steps == 1).all()
    start_norm = residual(torch.arange(16), start).norm(dim=-1)
    assert (res.residual_norm <= start_norm).all()
    again = residual(torch.arange(16), res.points).norm(dim=-1)
    assert torch.allclose(again, res.residual_norm)


def test_rows_already_converged_take_no_step():
    residual, _, inv_a, root = _problem(4)
    res = broyden_solve(residual, root, inv_a, max_steps=5, tolerance=1e-3)
    assert res.converged.all() and (res.steps == 0).all()


def test_bad_shapes_are_explained():
    residual, start, inv_a, _ = _problem(4)
    with pytest.raises(ShapeError, match="R x 3 x 3"):
        broyden_solve(residual, start, inv_a[:2], 5, 1e-5)
