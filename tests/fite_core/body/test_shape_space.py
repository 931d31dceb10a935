"""The built-in body's shape space (build step 9): SMPL-style shapedirs and joint regressor, betas = 0
is the default body, the components do what their stored phenotype regression says, every
component's body at ±limit is closed. Reads only the committed asset (anny is not needed)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fite_core.body import JOINT_INDEX, load_body
from fite_core.body.loaders import body_from_arrays, default_body_path, load_body_npz
from fite_core.body.model import BodyModel
from fite_core.body.shape_space import (
    SHAPE_SPACE_KEYS,
    ShapeSpace,
    body_measures,
    check_betas,
    random_betas,
    shape_offsets,
    shape_offsets_np,
    shaped_joints,
    shaped_joints_np,
)
from fite_core.errors import InvalidInputError, ShapeError

NUM_COMPONENTS = 10
LIMIT = 2.0
REGRESSOR_TOLERANCE = 2e-5  # metres: J_regressor (float32) · v(β) vs J(β)
MIN_HEIGHT_CHANGE = 0.1  # metres: the height component at ±limit
MIN_GIRTH_CHANGE = 0.05  # metres: the weight component at ±limit, waist girth


@pytest.fixture(scope="module")
def body() -> BodyModel:
    return load_body("default")


def _betas(k: int, value: float) -> np.ndarray:
    b = np.zeros(NUM_COMPONENTS)
    b[k] = value
    return b


def _waist(body: BodyModel, betas: np.ndarray) -> float:
    verts, joints = body.shaped_rest(betas)
    return body_measures(verts, body.faces, float(joints[JOINT_INDEX["spine1"], 1])).waist_girth


def test_the_default_body_has_a_shape_space_in_smpls_convention(body: BodyModel) -> None:
    assert body.shape_dirs is not None and body.shape_dirs.shape == (body.num_vertices, 3, NUM_COMPONENTS)
    assert body.joint_regressor is not None and body.joint_regressor.shape == (24, body.num_vertices)
    space = body.shape_space
    assert space is not None and space.num_components == NUM_COMPONENTS and space.beta_limit == LIMIT
    var = space.explained_variance
    assert np.all(np.diff(var) <= 0), "components are ordered by variance"
    assert 0.99 < var.sum() <= 1.0
    np.testing.assert_allclose(body.joint_regressor.sum(1), 1.0, atol=1e-5)
    np.testing.assert_allclose(body.joint_regressor @ body.vertices, body.joints, atol=REGRESSOR_TOLERANCE)


def test_betas_zero_is_todays_body_exactly(body: BodyModel) -> None:
    pose = np.random.default_rng(0).normal(0.0, 0.3, (3, 72))
    plain = body.pose(pose, dtype=torch.float64)
    zero = body.pose(pose, betas=np.zeros((3, NUM_COMPONENTS)), dtype=torch.float64)
    np.testing.assert_array_equal(zero.vertices.numpy(), plain.vertices.numpy())
    np.testing.assert_array_equal(zero.joints.numpy(), plain.joints.numpy())
    shaped = body.shaped(np.zeros(NUM_COMPONENTS))
    np.testing.assert_array_equal(shaped.vertices, body.vertices)
    np.testing.assert_array_equal(shaped.joints, body.joints)
    assert shaped.fingerprint() == body.fingerprint()


def test_the_old_keys_are_unchanged_by_the_shape_space(body: BodyModel) -> None:
    # The shape space is extra keys; without them the asset is the body it was before.
    with np.load(default_body_path(), allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    assert set(SHAPE_SPACE_KEYS) | {"shapedirs", "J_regressor"} <= set(arrays)
    old = {k: v for k, v in arrays.items() if k not in (*SHAPE_SPACE_KEYS, "shapedirs", "J_regressor")}
    bare = body_from_arrays(old, "old-keys")
    assert bare.shape_dirs is None and bare.shape_space is None
    assert bare.fingerprint() == body.fingerprint()
    np.testing.assert_array_equal(bare.joints, body.joints)


@pytest.mark.parametrize("k", range(NUM_COMPONENTS))
def test_each_components_body_at_the_limit_is_closed_and_joints_follow(body: BodyModel, k: int) -> None:
    for sign in (-1.0, 1.0):
        betas = _betas(k, sign * LIMIT)
        verts, joints = body.shaped_rest(betas)
        mesh = body.to_trimesh(verts)
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
        # (no self-intersection: checked at build time, step 9; the check takes ~30 s a mesh here)
        # SMPL's form: the regressor applied to the shaped vertices gives the shaped joints
        np.testing.assert_allclose(body.joint_regressor @ verts, joints, atol=REGRESSOR_TOLERANCE)
        space = body.shape_space
        pheno = space.phenotype_default + sign * LIMIT * space.phenotype_per_beta[k]
        assert np.all(pheno >= space.phenotype_range[:, 0]) and np.all(pheno <= space.phenotype_range[:, 1])


def test_the_height_component_changes_height_and_the_joints_follow(body: BodyModel) -> None:
    space = body.shape_space
    labels = space.phenotype_labels
    k = int(np.abs(space.phenotype_per_beta[:, labels.index("height")]).argmax())
    assert k == 0, "height is the largest variation of Anny's bodies"
    up = np.sign(space.phenotype_per_beta[k, labels.index("height")])
    tall, _ = body.shaped_rest(_betas(k, up * LIMIT))
    short, _ = body.shaped_rest(_betas(k, -up * LIMIT))
    height = lambda v: v[:, 1].max() - v[:, 1].min()  # noqa: E731
    assert height(tall) > body.height + MIN_HEIGHT_CHANGE and height(short) < body.height - MIN_HEIGHT_CHANGE
    # the joints follow: the posed (tall) shin is longer, and LBS with betas equals the shaped body
    pose = np.zeros((1, 72))
    out = body.pose(pose, betas=_betas(k, up * LIMIT)[None], dtype=torch.float64)
    knee, ankle = JOINT_INDEX["left_knee"], JOINT_INDEX["left_ankle"]
    shin = np.linalg.norm(out.joints[0, knee].numpy() - out.joints[0, ankle].numpy())
    assert shin > np.linalg.norm(body.joints[knee] - body.joints[ankle]) + 0.02
    np.testing.assert_allclose(out.vertices[0].numpy(), tall, atol=1e-9)


def test_the_weight_component_changes_the_waist_girth(body: BodyModel) -> None:
    space = body.shape_space
    p = space.phenotype_labels.index("weight")
    k = int(np.abs(space.phenotype_per_beta[:, p]).argmax())  # the component that changes weight most
    sign = np.sign(space.phenotype_per_beta[k, p])
    base = _waist(body, np.zeros(NUM_COMPONENTS))
    heavy, light = _waist(body, _betas(k, sign * LIMIT)), _waist(body, _betas(k, -sign * LIMIT))
    assert heavy > base + MIN_GIRTH_CHANGE and light < base - MIN_GIRTH_CHANGE


def test_betas_in_a_pose_equal_the_shaped_body_in_that_pose(body: BodyModel) -> None:
    betas = np.array([1.0, -0.5, 0.3, 1.5, -2.0])
    pose = np.random.default_rng(3).normal(0.0, 0.3, (2, 72))
    with_betas = body.pose(pose, betas=np.stack([betas, betas]), dtype=torch.float64)
    shaped = body.shaped(betas).pose(pose, dtype=torch.float64)
    np.testing.assert_allclose(with_betas.vertices.numpy(), shaped.vertices.numpy(), atol=1e-6)
    np.testing.assert_allclose(with_betas.joints.numpy(), shaped.joints.numpy(), atol=1e-6)


def test_numpy_and_torch_shape_maths_agree(body: BodyModel) -> None:
    betas = np.array([0.5, -1.0, 2.0])
    dirs, reg = np.asarray(body.shape_dirs), np.asarray(body.joint_regressor)
    off_np = shape_offsets_np(dirs, betas)
    off_t = shape_offsets(torch.as_tensor(dirs), torch.as_tensor(betas)[None])
    np.testing.assert_allclose(off_t[0].numpy(), off_np, atol=1e-12)
    j_t = shaped_joints(torch.as_tensor(body.joints), torch.as_tensor(reg), off_t)
    np.testing.assert_allclose(j_t[0].numpy(), shaped_joints_np(body.joints, reg, off_np), atol=1e-12)
    with pytest.raises(ShapeError):
        shape_offsets(torch.as_tensor(dirs), torch.zeros(1, NUM_COMPONENTS + 1, dtype=torch.float64))


@pytest.mark.parametrize(
    ("betas", "message"),
    [
        (np.array([2.5]), r"beta 0 is 2\.5, outside"),
        (np.array([0.0, -3.0]), r"beta 1 is -3, outside"),
        (np.zeros(11), "11 betas"),
        (np.array([np.nan]), "NaN or Inf"),
    ],
)
def test_betas_outside_the_shape_space_are_refused(body: BodyModel, betas: np.ndarray, message: str) -> None:
    with pytest.raises(InvalidInputError, match=message) as info:
        body.shaped(betas)
    assert "each in [-2, 2]" in str(info.value)
    assert check_betas([2.0, -2.0], NUM_COMPONENTS, LIMIT).tolist() == [2.0, -2.0]


def test_random_betas_are_seeded_and_inside_the_limit() -> None:
    a = random_betas(NUM_COMPONENTS, LIMIT, np.random.default_rng(5))
    b = random_betas(NUM_COMPONENTS, LIMIT, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    many = random_betas(10_000, LIMIT, np.random.default_rng(1))
    assert np.abs(many).max() <= LIMIT and 0.9 < many.std() < 1.0


def _asset_arrays() -> dict[str, np.ndarray]:
    with np.load(default_body_path(), allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def test_the_loader_checks_the_shape_arrays(tmp_path) -> None:
    arrays = _asset_arrays()
    bad = dict(arrays, shapedirs=arrays["shapedirs"][:-1])
    with pytest.raises(ShapeError, match="shape_dirs"):
        body_from_arrays(bad, "bad")
    bad = dict(arrays, shape_explained_variance=arrays["shape_explained_variance"][:3])
    with pytest.raises(ShapeError, match=r"shape_phenotype_per_beta has shape \(10, 5\)"):
        body_from_arrays(bad, "bad")
    partial = {k: v for k, v in arrays.items() if k != "shape_beta_limit"}
    with pytest.raises(InvalidInputError, match="shape-space keys"):
        body_from_arrays(partial, "bad")
    fewer = dict(arrays, shapedirs=arrays["shapedirs"][..., :4])
    with pytest.raises(InvalidInputError, match="a shape space of 10 components for 4"):
        body_from_arrays(fewer, "bad")
    nan = dict(arrays, J_regressor=np.full_like(arrays["J_regressor"], np.nan))
    with pytest.raises(InvalidInputError, match="NaN or Inf"):
        body_from_arrays(nan, "bad")
    # a round trip through BodyModel.save keeps the shape space
    body = body_from_arrays(arrays, "asset")
    again = load_body_npz(body.save(tmp_path / "body.npz"))
    assert again.shape_space is not None and again.shape_space.beta_limit == body.shape_space.beta_limit
    np.testing.assert_array_equal(again.shape_space.phenotype_per_beta, body.shape_space.phenotype_per_beta)
    np.testing.assert_allclose(again.shape_dirs, body.shape_dirs)


def test_shape_space_arrays_round_trip() -> None:
    space = ShapeSpace.from_arrays(_asset_arrays())
    assert space is not None
    back = ShapeSpace.from_arrays(space.to_npz_dict())
    assert back is not None and back.phenotype_labels == space.phenotype_labels
    np.testing.assert_array_equal(back.explained_variance, space.explained_variance)
    assert ShapeSpace.from_arrays({}) is None


def test_scalars_written_as_one_element_arrays_are_read() -> None:
    arrays = _asset_arrays()
    ones = dict(arrays, shape_beta_limit=arrays["shape_beta_limit"].reshape(1))
    assert body_from_arrays(ones, "one").beta_limit == LIMIT
    with pytest.raises(ShapeError, match="shape_beta_limit has shape"):
        body_from_arrays(dict(arrays, shape_beta_limit=np.array([2.0, 3.0])), "two")
