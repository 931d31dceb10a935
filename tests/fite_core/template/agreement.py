"""Comparing two correspondence searches that differ only in float summation order.

Chunk sizes, batch sizes and thread counts change the order of the sums inside a search (the
BLAS blocking of ``weights @ affine``, the softmax of the field), so float32 results differ by a
few ulps. Exact comparisons then fail on two kinds of rows (a row: one point, one start):

- rows on a threshold: a residual just above or below the Broyden tolerance, or two starts that
  reached the same root with residuals equal up to rounding (which of them the merge keeps);
- long trajectories: a row still searching after many steps (near a fold of the blended skinning)
  amplifies the rounding step after step and may end at another root or none (measured: 0 to 4 of
  2,700 rows, all of them 40 to 50 steps long, with one point per chunk).

:func:`assert_searches_agree` accepts exactly those differences, on at most ``max_excused``
of the rows, and nothing else:

- the convergence masks (residual below the tolerance) differ only on excused rows: residuals both
  within a factor ``band`` of the tolerance, or at least ``long_steps`` steps in either search;
- where both converged, the candidates agree within ``atol`` (or the row is excused);
- each point has the same roots: every valid candidate of one search lies within
  ``merge_distance + atol`` of a valid candidate of the other, unless its row is excused.

A broken search (rows solved against the wrong target or transforms, a chunk lost or shifted)
moves candidates by centimetres or stops converging on far more than ``max_excused`` of the rows.
"""

from __future__ import annotations

from torch import Tensor

from fite_core.template.correspondence import Correspondences


def near_threshold(a: Tensor, b: Tensor, threshold: float, band: float) -> Tensor:
    """Where both values lie within a factor ``band`` of ``threshold`` (the undecidable rows)."""
    lo, hi = threshold / band, threshold * band
    return (a >= lo) & (a <= hi) & (b >= lo) & (b <= hi)


def _where(mask: Tensor, limit: int = 5) -> str:
    return str([tuple(i) for i in mask.nonzero().tolist()[:limit]])


def assert_searches_agree(
    a: Correspondences,
    b: Correspondences,
    tolerance: float,
    merge_distance: float,
    long_steps: int,
    *,
    band: float = 10.0,
    atol: float = 1e-4,
    max_excused: float = 0.01,
) -> None:
    """Fail unless ``a`` and ``b`` agree up to float summation order (see the module docstring)."""
    assert a.candidates.shape == b.candidates.shape, (a.candidates.shape, b.candidates.shape)
    conv_a, conv_b = a.residual_norm < tolerance, b.residual_norm < tolerance
    long_rows = (a.steps >= long_steps) | (b.steps >= long_steps)
    excused = near_threshold(a.residual_norm, b.residual_norm, tolerance, band) | long_rows
    dist = (a.candidates - b.candidates).norm(dim=-1)
    flips = conv_a != conv_b
    moved = conv_a & conv_b & (dist > atol)
    bad_flips, bad_moves = flips & ~excused, moved & ~excused
    assert not bad_flips.any(), f"convergence differs away from the tolerance at rows {_where(bad_flips)}"
    assert not bad_moves.any(), (
        f"converged candidates differ by up to {float(dist[bad_moves].max()):.3g} m at {_where(bad_moves)}"
    )
    for one, other, name in ((a, b, "first"), (b, a, "second")):
        d = (one.candidates[..., :, None, :] - other.candidates[..., None, :, :]).norm(dim=-1)  # ... I I
        matched = ((d <= merge_distance + atol) & other.valid[..., None, :]).any(-1)
        lonely = one.valid & ~matched & ~excused
        assert not lonely.any(), f"valid candidates of the {name} search with no root in the other at {_where(lonely)}"
    differing = flips | moved
    assert float(differing.float().mean()) <= max_excused, (
        f"{int(differing.sum())} of {differing.numel()} rows differ (excused: on the tolerance or long trajectories),"
        f" more than {max_excused:.0%}"
    )


def agreeing_points(a: Correspondences, b: Correspondences, atol: float = 1e-4) -> Tensor:
    """Points whose valid masks agree on every start, with valid candidates within ``atol`` (compare losses there)."""
    close = (a.candidates - b.candidates).norm(dim=-1) <= atol
    return ((a.valid == b.valid) & (~a.valid | close)).all(-1)


__all__ = ["agreeing_points", "assert_searches_agree", "near_threshold"]
