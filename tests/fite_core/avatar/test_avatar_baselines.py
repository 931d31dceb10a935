# ruff: noqa: F811 (pytest fixtures imported from avatar_stage2_fixtures)
"""The `body` and `lbs` baselines: shapes and the LBS maths against a direct evaluation."""

import numpy as np
import torch

from fite_core.avatar.animate import animate
from fite_core.avatar.baselines import animate_lbs, body_template, train_body_baseline
from fite_core.body.canonical import canonical_pose
from fite_core.body.lbs import relative_transforms
from fite_core.data import builtin_motion
from tests.fite_core.avatar.avatar_fixtures import single_thread
from tests.fite_core.avatar.avatar_stage2_fixtures import (  # noqa: F401 (fixtures)
    TINY_TRAIN,
    stage2_data,
    trained,
    with_steps,
)

BODY_POINTS = 500


def test_body_template_is_the_canonical_body(stage2_data):
    body = stage2_data.body
    t = body_template(body, BODY_POINTS)
    assert t.points.shape == (BODY_POINTS, 3) and t.point_weights.shape == (BODY_POINTS, body.num_joints)
    assert np.allclose(t.point_weights.sum(1), 1.0, atol=1e-6)
    assert np.array_equal(t.vertex_weights, body.weights)
    assert t.body_fingerprint == body.fingerprint()


def test_body_baseline_trains_and_animates(stage2_data):
    d = stage2_data
    dance = builtin_motion("dance")
    with single_thread():
        result = train_body_baseline(d.scans, with_steps(TINY_TRAIN, 2), d.body, num_points=BODY_POINTS)
        frames = animate(result.avatar, "skirt", dance.poses[:2], dance.transl[:2])
    assert result.avatar.summary["baseline"] == "body"
    assert frames.points.shape == (2, BODY_POINTS, 3) and np.isfinite(frames.points).all()


def test_lbs_baseline_matches_direct_lbs(stage2_data, trained):
    d = stage2_data
    dance = builtin_motion("dance")
    frames = animate_lbs(trained.avatar, "tight", dance.poses[:3], dance.transl[:3], batch_size=2)
    entry = trained.avatar.outfit("tight")
    assert frames.points.shape == (3, entry.num_points, 3)
    assert np.allclose(np.linalg.norm(frames.normals, axis=-1), 1.0, atol=1e-5)
    # direct: body transforms of the pose relative to the canonical pose, blended per point
    poses = torch.as_tensor(np.concatenate([canonical_pose()[None], dance.poses[:3]]), dtype=torch.float64)
    a = d.body.pose(poses, use_pose_blendshapes=False, dtype=torch.float64).transforms
    rel = relative_transforms(a[:1].expand(3, -1, -1, -1), a[1:]).numpy()
    blended = np.einsum("nj,bjrc->bnrc", entry.point_weights.astype(np.float64), rel)
    want = np.einsum("bnrc,nc->bnr", blended[..., :3, :3], entry.points) + blended[..., :3, 3] + dance.transl[:3, None]
    assert np.abs(frames.points - want).max() < 1e-4
