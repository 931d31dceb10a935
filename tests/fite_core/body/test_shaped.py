"""BodyModel.shaped: a body in a given shape equals posing the original with those betas."""

import numpy as np
import pytest
import torch

from fite_core.body.loaders import body_from_arrays
from fite_core.errors import InvalidInputError
from tests.fite_core.body.synthetic_smpl import make_smpl_arrays


@pytest.fixture(scope="module")
def smpl():
    return body_from_arrays(make_smpl_arrays(num_betas=4), "synthetic-smpl")


@pytest.mark.parametrize("betas", [[1.0, -0.5, 0.0, 0.2], [2.0, 1.5]])
def test_shaped_body_at_zero_pose_equals_posing_with_betas(smpl, betas):
    shaped = smpl.shaped(np.array(betas))
    expected = smpl.pose(np.zeros((1, 72)), betas=np.array([betas]), dtype=torch.float64)
    got = shaped.pose(np.zeros((1, 72)), dtype=torch.float64)
    np.testing.assert_allclose(got.vertices[0].numpy(), expected.vertices[0].numpy(), atol=1e-10)
    np.testing.assert_allclose(got.joints[0].numpy(), expected.joints[0].numpy(), atol=1e-10)
    np.testing.assert_allclose(shaped.joints, smpl.joint_regressor @ shaped.vertices, atol=1e-12)
    assert not np.allclose(shaped.vertices, smpl.vertices), "the shape must move the vertices"


def test_shaped_body_in_a_pose_equals_posing_with_betas(smpl):
    betas = np.array([0.7, -1.0, 0.3, 0.1])
    pose = np.random.default_rng(1).normal(0.0, 0.3, (2, 72))
    expected = smpl.pose(pose, betas=np.stack([betas, betas]), dtype=torch.float64)
    got = smpl.shaped(betas).pose(pose, dtype=torch.float64)
    np.testing.assert_allclose(got.vertices.numpy(), expected.vertices.numpy(), atol=1e-10)


def test_shaped_body_keeps_the_rest_and_drops_the_shape_dirs(smpl):
    shaped = smpl.shaped([1.0, 0.0, 0.0, 0.0])
    assert shaped.name == "synthetic-smpl-shaped"
    assert shaped.shape_dirs is None
    assert shaped.pose_dirs is smpl.pose_dirs and shaped.weights is smpl.weights
    assert shaped.faces is smpl.faces and shaped.parents is smpl.parents
    assert shaped.joint_names == smpl.joint_names
    assert shaped.fingerprint() != smpl.fingerprint()
    assert smpl.shaped([1.0]).fingerprint() == shaped.fingerprint()  # missing betas are zero
    assert smpl.shaped([0.0, 0.0]).fingerprint() == smpl.fingerprint()  # the neutral shape
    with pytest.raises(InvalidInputError, match="without shape blendshapes"):
        shaped.pose(np.zeros(72), betas=np.zeros((1, 1)))


def test_shaped_body_without_a_regressor_keeps_its_joints():
    arrays = make_smpl_arrays()
    del arrays["J_regressor"]
    body = body_from_arrays(arrays, "no-regressor")
    assert body.joint_regressor is None
    shaped = body.shaped([1.0, 2.0])
    np.testing.assert_array_equal(shaped.joints, body.joints)
    assert not np.allclose(shaped.vertices, body.vertices)


def test_betas_on_a_body_without_shape_blendshapes_are_refused():
    arrays = make_smpl_arrays()
    del arrays["shapedirs"]
    body = body_from_arrays(arrays, "no-shape")
    assert body.shape_dirs is None
    with pytest.raises(InvalidInputError, match="has no shape blendshapes") as info:
        body.shaped(np.zeros(10))
    assert "omit" in str(info.value)


@pytest.mark.parametrize(
    ("betas", "message"),
    [
        (np.zeros(5), "5 betas"),
        (np.zeros(0), "0 betas"),
        (np.zeros((1, 4)), r"betas have shape \(1, 4\)"),
        (np.array([0.0, np.nan]), "NaN or Inf"),
        (np.array([np.inf]), "NaN or Inf"),
        (["a", "b"], "not numbers"),
    ],
)
def test_bad_betas_are_refused_with_what_is_accepted(smpl, betas, message):
    with pytest.raises(InvalidInputError, match=message) as info:
        smpl.shaped(betas)
    assert "1 to 4 finite shape coefficients" in str(info.value)
