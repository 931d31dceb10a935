# ruff: noqa: F811 (pytest fixtures imported from avatar_stage2_fixtures)
"""Novel scan fitting on a held-out scan (networks frozen), with STAND-IN templates."""

import numpy as np
import pytest
import torch

from fite_core.avatar.animate import animate
from fite_core.avatar.artefact import load_avatar
from fite_core.avatar.fit_scan import FitScanConfig, fit_scan
from fite_core.data import load_scan
from fite_core.errors import InvalidInputError
from tests.fite_core.avatar.avatar_fixtures import single_thread
from tests.fite_core.avatar.avatar_stage2_fixtures import stage2_data, trained  # noqa: F401 (fixtures)

FIT = FitScanConfig(steps=12, lr=5e-3, points_per_step=None, gt_points_per_step=None)


def test_fit_scan_adds_an_outfit_whose_loss_decreases(stage2_data, trained, tmp_path):
    scan = load_scan(sorted((stage2_data.dirs[1] / "test").glob("*.npz"))[0])
    avatar = trained.avatar
    state_before = {k: v.clone() for k, v in avatar.state.items()}
    with single_thread():
        result = fit_scan(avatar, scan, "skirt", "new_skirt", FIT)
    assert result.final_loss < result.initial_loss
    assert result.avatar.outfit_names == ["tight", "skirt", "new_skirt"]
    assert avatar.outfit_names == ["tight", "skirt"]  # the input avatar is unchanged
    for k, v in result.avatar.state.items():
        assert torch.equal(v, state_before[k]), k  # networks frozen
    new = result.avatar.outfit("new_skirt")
    assert np.array_equal(new.points, avatar.outfit("skirt").points)
    assert not np.allclose(new.geom, avatar.outfit("skirt").geom)
    loaded = load_avatar(result.avatar.save(tmp_path / "fitted.pt"))
    with single_thread():
        frames = animate(loaded, "new_skirt", scan.pose[None], scan.transl[None])
    assert np.isfinite(frames.points).all()


def test_fit_scan_bad_names(stage2_data, trained):
    scan = load_scan(sorted((stage2_data.dirs[1] / "test").glob("*.npz"))[0])
    with pytest.raises(InvalidInputError, match="no outfit 'coat'.*tight, skirt"):
        fit_scan(trained.avatar, scan, "coat", "x", FIT)
    with pytest.raises(InvalidInputError, match="already has an outfit 'tight'"):
        fit_scan(trained.avatar, scan, "skirt", "tight", FIT)
