# ruff: noqa: F811 (pytest fixtures imported from avatar_stage2_fixtures)
"""A tiny stage-two run learns: its data loss falls and its training-frame Chamfer beats `lbs`
(the same template posed by LBS only) on every outfit. STAND-IN templates (the synthetic outfits'
ground-truth canonical meshes with nearest-body weights), the ``tiny`` preset, 80 steps: ~20-30 s."""

import numpy as np
import pytest

from fite_core.avatar.animate import animate
from fite_core.avatar.config import AvatarTrainConfig
from fite_core.avatar.train import train_avatar
from fite_core.data.validate import OrientedCloud
from fite_core.eval.baselines import animate_lbs
from fite_core.eval.config import EvalConfig
from fite_core.eval.inputs import TriangleMesh
from fite_core.eval.metrics import point_metrics
from fite_core.eval.run import load_test_set
from tests.fite_core.avatar.avatar_fixtures import single_thread
from tests.fite_core.avatar.avatar_stage2_fixtures import stage2_data  # noqa: F401 (fixture)

STEPS = 80
WINDOW = 10  # steps averaged at each end (5 per outfit: the outfits alternate)
EVAL = EvalConfig.preset("points", num_samples=5000, workers=1)


def _data_loss(history: list[dict]) -> float:
    """The weighted Chamfer part of the loss (the normal term switches on mid-run, so it is left out)."""
    return float(np.mean([1e4 * (h["point_to_plane"] + h["point_to_point"]) for h in history]))


def _chamfer(frames, test) -> float:  # noqa: ANN001
    return float(
        np.mean(
            [
                point_metrics(
                    OrientedCloud(frames.points[k], frames.normals[k]), TriangleMesh(*test.meshes[k]), EVAL
                ).chamfer
                for k in range(test.num_frames)
            ]
        )
    )


@pytest.mark.slow
def test_tiny_run_loss_falls_and_beats_lbs_on_the_training_frames(stage2_data):
    d = stage2_data
    cfg = AvatarTrainConfig.preset("tiny", steps=STEPS, checkpoint_every=0)
    with single_thread():
        result = train_avatar(d.scans, d.templates, cfg, d.body)
        history = result.train.history
        assert len(history) == STEPS
        first, last = _data_loss(history[:WINDOW]), _data_loss(history[-WINDOW:])
        assert last < 0.9 * first, f"data loss {first:.3f} -> {last:.3f}"
        gains = {}
        for folder in d.dirs:
            train = load_test_set(folder, "train")  # the frames it was trained on
            fite = _chamfer(animate(result.avatar, train.name, train.poses, train.transl), train)
            lbs = _chamfer(animate_lbs(result.avatar, train.name, train.poses, train.transl), train)
            gains[train.name] = 1 - fite / lbs
    assert all(g > 0.02 for g in gains.values()), gains  # lower Chamfer than lbs on every outfit
    assert np.mean(list(gains.values())) > 0.05, gains
