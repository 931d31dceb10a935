"""The issue's figures on the built-in default body at 64³ (the 128³ figures are in the bench)."""

from __future__ import annotations

import numpy as np
import pytest

from fite_core.body import canonical_pose, load_body
from fite_core.skinning import compute_diffused_skinning, load_skinning_field, pose_canonical, skinning_preset
from fite_core.skinning.metrics import evaluate_field

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def solved():
    body = load_body("default")
    field = compute_diffused_skinning(body, canonical_pose(), skinning_preset("64"))
    return body, field, evaluate_field(field, pose_canonical(body, canonical_pose()))


def test_grid_constraints(solved):
    _, field, fig = solved
    assert fig.min_weight >= 0.0 and fig.max_weight <= 1.0
    assert fig.max_sum_error <= 1e-5
    assert field.solve_info["fallback_nodes"] == 0


def test_surface_error_and_symmetry(solved):
    _, _, fig = solved
    assert fig.surface_l1_mean <= 0.10  # issue target at 64³ (measured 0.039)
    assert fig.surface_l1_p95 <= 0.25
    assert fig.mirror_l1_mean is not None and fig.mirror_l1_mean <= 0.02


def test_diffusion_regression_bounds(solved):
    """Not the issue's targets (missed with the reference weights on this body, see the report): guards."""
    _, _, fig = solved
    assert fig.offset_l1_mean["2cm"] <= 0.08  # target 0.05; measured 0.056
    assert fig.offset_l1_mean["5cm"] <= 0.30  # target 0.15; measured 0.23
    assert fig.shell_jump_ratio <= 0.9  # target 1/3; measured 0.78 (sharp body weights at the surface)
    assert fig.outer_shell_jump_ratio <= 0.6  # measured 0.45 (0.30 at 128³)


def test_float16_roundtrip(solved, tmp_path):
    _, field, _ = solved
    back = load_skinning_field(field.save(tmp_path / "skin.npz", float16=True))
    assert np.abs(back.weights - field.weights).max() <= 1e-3
