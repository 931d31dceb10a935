import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fite_core.body import lbs as L
from fite_core.body.joints import SMPL_PARENTS
from fite_core.errors import ShapeError
from tests.fite_core.body.synthetic_smpl import REST_JOINTS


def test_rodrigues_matches_scipy_and_is_exact_at_zero():
    rng = np.random.default_rng(0)
    aa = rng.standard_normal((64, 3)) * 1.5
    aa[0] = 0.0
    aa[1] = 1e-9
    ours = L.rodrigues(torch.tensor(aa, dtype=torch.float64)).numpy()
    ref = Rotation.from_rotvec(aa).as_matrix()
    assert np.abs(ours - ref).max() < 1e-12


def test_rodrigues_gradient_finite_at_zero():
    aa = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    L.rodrigues(aa).sum().backward()
    assert torch.isfinite(aa.grad).all()
    # d/d(aa) of R at 0 is the skew generator: derivative of sum(R) w.r.t. aa_x = sum(skew(e_x)) = 0
    assert torch.allclose(aa.grad, torch.zeros_like(aa.grad))


def test_rodrigues_rejects_bad_shape():
    with pytest.raises(ShapeError, match=r"shape \(4, 2\)"):
        L.rodrigues(torch.zeros(4, 2))


def _chain(pose: np.ndarray) -> L.KinematicChain:
    rot = L.pose_to_rotations(torch.tensor(pose, dtype=torch.float64)[None])
    joints = torch.tensor(REST_JOINTS, dtype=torch.float64)[None]
    return L.kinematic_chain(rot, joints, SMPL_PARENTS)


def test_kinematic_chain_rest_is_identity():
    chain = _chain(np.zeros(72))
    eye = torch.eye(4, dtype=torch.float64).expand(1, 24, 4, 4)
    assert torch.allclose(chain.transforms, eye)
    assert torch.allclose(chain.joints[0], torch.tensor(REST_JOINTS))


def test_kinematic_chain_keeps_bone_lengths_and_rotates_children():
    rng = np.random.default_rng(1)
    pose = rng.standard_normal(72) * 0.7
    chain = _chain(pose)
    j = chain.joints[0].numpy()
    for c in range(1, 24):
        p = SMPL_PARENTS[c]
        rest = np.linalg.norm(REST_JOINTS[c] - REST_JOINTS[p])
        assert abs(np.linalg.norm(j[c] - j[p]) - rest) < 1e-12


def test_global_rotation_about_y_turns_left_shoulder():
    # 90 degrees about +Y takes +X to -Z: the left shoulder (x > 0) moves to z < 0.
    pose = np.zeros(72)
    pose[1] = math.pi / 2
    j = _chain(pose).joints[0].numpy()
    assert j[16, 2] < -0.1 and abs(j[16, 0]) < 1e-9


def test_skin_points_is_rigid_for_one_hot_weights():
    rng = np.random.default_rng(2)
    pose = torch.tensor(rng.standard_normal((3, 72)) * 0.5)
    rot = L.pose_to_rotations(pose)
    chain = L.kinematic_chain(rot, torch.tensor(REST_JOINTS)[None].expand(3, -1, -1), SMPL_PARENTS)
    pts = torch.tensor(rng.standard_normal((3, 10, 3)))
    w = torch.zeros(10, 24, dtype=torch.float64)
    w[:, 18] = 1.0
    out = L.skin_points(pts, w, chain.transforms)
    a = chain.transforms[:, 18]
    expect = (a[:, None, :3, :3] @ pts[..., None])[..., 0] + a[:, None, :3, 3]
    assert torch.allclose(out, expect)


def test_relative_transforms_compose():
    rng = np.random.default_rng(3)
    src = _chain(rng.standard_normal(72) * 0.3).transforms
    dst = _chain(rng.standard_normal(72) * 0.3).transforms
    rel = L.relative_transforms(src, dst)
    assert torch.allclose(rel @ src, dst, atol=1e-12)


def test_lbs_translation_added_last_and_checked():
    verts = torch.tensor(REST_JOINTS, dtype=torch.float64)
    w = torch.eye(24, dtype=torch.float64)
    pose = torch.zeros(2, 72, dtype=torch.float64)
    transl = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    out = L.lbs(pose, verts, verts, w, SMPL_PARENTS, transl=transl)
    assert torch.allclose(out.vertices[0], verts + transl[0])
    assert torch.allclose(out.joints[1], verts)
    with pytest.raises(ShapeError, match="transl"):
        L.lbs(pose, verts, verts, w, SMPL_PARENTS, transl=torch.zeros(2, 2, dtype=torch.float64))
    with pytest.raises(ShapeError, match="72"):
        L.lbs(torch.zeros(2, 69), verts, verts, w, SMPL_PARENTS)
