"""The issue's "done when" figures on the built-in default body (issue 3), asserted at their real thresholds.

Each figure is checked at 64³ where it passes there, else at 128³ (the bench reports all of them
at both resolutions). Measured on the default body with its smoothed weights (build step 6 of
tools/build_default_body.py), reference solver weights plus the normal-offset layers of the
presets (2/4/6 cm, weight 0.03; without them the 5 cm figure was 0.183 / 0.198):

=================  ========  ========  ==========
figure             64³       128³      target
=================  ========  ========  ==========
surface L1 mean    0.013     0.0099    0.10 / 0.05
normal offset 2cm  0.027     0.027     0.05
normal offset 5cm  0.110     0.111     0.15
shell jump ratio   0.379     0.180     1/3 (64³: guard)
mirror L1          0.003     0.003     0.02
=================  ========  ========  ==========
"""

from __future__ import annotations

import numpy as np
import pytest

from fite_core.body import canonical_pose, load_body
from fite_core.skinning import compute_diffused_skinning, load_skinning_field, pose_canonical, skinning_preset
from fite_core.skinning.metrics import evaluate_field

pytestmark = pytest.mark.slow

SUM_TOLERANCE = 1e-5
L1_TARGET = {64: 0.10, 128: 0.05}
OFFSET_TARGET = {"2cm": 0.05, "5cm": 0.15}
JUMP_RATIO_TARGET = 1.0 / 3.0
MIRROR_TARGET = 0.02
FLOAT16_TOLERANCE = 1e-3
# Guards (no issue target, or a target missed on this body): measured value plus a margin.
L1_P95_GUARD_64 = 0.08  # measured 0.043
JUMP_RATIO_GUARD_64 = 0.42  # measured 0.379 (a 64³ node spacing of 3 cm: the weights' own ramps give the jump)


def _solve(resolution: int):
    body = load_body("default")
    field = compute_diffused_skinning(body, canonical_pose(), skinning_preset(str(resolution)))
    return field, evaluate_field(field, pose_canonical(body, canonical_pose()))


@pytest.fixture(scope="module")
def solved64():
    return _solve(64)


@pytest.fixture(scope="module")
def solved128():
    return _solve(128)


def test_grid_constraints(solved64):
    field, fig = solved64
    assert fig.min_weight >= 0.0 and fig.max_weight <= 1.0
    assert fig.max_sum_error <= SUM_TOLERANCE
    assert field.solve_info["fallback_nodes"] == 0


def test_surface_error_and_symmetry_64(solved64):
    _, fig = solved64
    assert fig.surface_l1_mean <= L1_TARGET[64]
    assert fig.surface_l1_p95 <= L1_P95_GUARD_64
    assert fig.mirror_l1_mean is not None and fig.mirror_l1_mean <= MIRROR_TARGET


def test_diffused_along_the_normal_64(solved64):
    _, fig = solved64
    assert fig.offset_l1_mean["2cm"] <= OFFSET_TARGET["2cm"]
    assert fig.offset_l1_mean["5cm"] <= OFFSET_TARGET["5cm"]


def test_jump_ratio_guard_at_64(solved64):
    """The jump ratio passes at 128³ (test_figures_128); at 64³ it is guarded only."""
    _, fig = solved64
    assert fig.shell_jump_ratio <= JUMP_RATIO_GUARD_64


def test_figures_128(solved128):
    field, fig = solved128
    assert fig.max_sum_error <= SUM_TOLERANCE and fig.min_weight >= 0.0 and fig.max_weight <= 1.0
    assert fig.surface_l1_mean <= L1_TARGET[128]
    assert fig.shell_jump_ratio <= JUMP_RATIO_TARGET
    assert fig.mirror_l1_mean is not None and fig.mirror_l1_mean <= MIRROR_TARGET
    assert field.solve_info["fallback_nodes"] == 0


def test_diffused_along_the_normal_128(solved128):
    _, fig = solved128
    assert fig.offset_l1_mean["2cm"] <= OFFSET_TARGET["2cm"]
    assert fig.offset_l1_mean["5cm"] <= OFFSET_TARGET["5cm"]


def test_float16_roundtrip(solved64, tmp_path):
    field, _ = solved64
    back = load_skinning_field(field.save(tmp_path / "skin.npz", float16=True))
    assert np.abs(back.weights - field.weights).max() <= FLOAT16_TOLERANCE
