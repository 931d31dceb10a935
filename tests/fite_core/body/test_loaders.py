import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse
import torch

from fite_core.body import SMPL_JOINT_NAMES, canonical_pose, load_body
from fite_core.body.model import BodyModel
from fite_core.errors import InvalidInputError, ShapeError
from tests.fite_core.body.synthetic_smpl import make_smpl_arrays


def _fake_chumpy() -> type:
    """A stand-in ``chumpy.ch.Ch`` class, so the test can write pickles like the official files."""
    chumpy = types.ModuleType("chumpy")
    ch = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = x
            self._dirty_vars = set()

    Ch.__module__ = "chumpy.ch"
    Ch.__qualname__ = "Ch"
    ch.Ch = Ch
    chumpy.ch = ch
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = chumpy, ch
    return Ch


def _write_official_like_pkl(path, arrays):
    ch_cls = _fake_chumpy()
    try:
        data = dict(arrays)
        data["J_regressor"] = scipy.sparse.csc_matrix(arrays["J_regressor"])
        data["shapedirs"] = ch_cls(arrays["shapedirs"])
        data["bs_style"] = "lbs"
        with open(path, "wb") as fh:
            pickle.dump(data, fh, protocol=2)
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]


def test_npz_and_pkl_loaders_give_the_same_body(tmp_path):
    arrays = make_smpl_arrays()
    np.savez(tmp_path / "m.npz", **arrays)
    _write_official_like_pkl(tmp_path / "m.pkl", arrays)
    a = load_body(tmp_path / "m.npz")
    b = load_body(tmp_path / "m.pkl")
    assert a.joint_names == SMPL_JOINT_NAMES and a.parents[0] == -1
    for field in ("vertices", "faces", "weights", "joints", "shape_dirs", "pose_dirs", "joint_regressor"):
        np.testing.assert_allclose(getattr(a, field), getattr(b, field))
    assert a.fingerprint() == b.fingerprint()


def test_save_roundtrip(tmp_path):
    body = load_body_from_arrays(make_smpl_arrays())
    path = body.save(tmp_path / "b.npz")
    again = load_body(path)
    assert again.fingerprint() == body.fingerprint()
    np.testing.assert_allclose(again.pose_dirs, body.pose_dirs, rtol=1e-6)


def load_body_from_arrays(arrays):
    from fite_core.body.loaders import body_from_arrays

    return body_from_arrays(arrays, "test")


def test_pkl_refuses_other_classes(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"v_template": Evil()}, protocol=2))
    with pytest.raises(InvalidInputError, match=r"refusing to unpickle builtins\.print"):
        load_body(path)


def test_npz_with_object_arrays_is_refused(tmp_path):
    path = tmp_path / "obj.npz"
    np.savez(path, v_template=np.array([object()], dtype=object))
    with pytest.raises(InvalidInputError, match="cannot read as npz"):
        load_body(path)


def test_missing_keys_and_files_are_explained(tmp_path):
    np.savez(tmp_path / "partial.npz", v_template=np.zeros((5, 3)))
    with pytest.raises(InvalidInputError, match=r"lacks the keys \['f', 'weights', 'kintree_table'\]"):
        load_body(tmp_path / "partial.npz")
    with pytest.raises(InvalidInputError, match="does not exist"):
        load_body(tmp_path / "nope.npz")
    (tmp_path / "m.obj").write_text("v 0 0 0\n")
    with pytest.raises(InvalidInputError, match="unknown body model file type '.obj'"):
        load_body(tmp_path / "m.obj")


def test_body_model_validation_messages():
    arrays = make_smpl_arrays()
    body = load_body_from_arrays(arrays)
    with pytest.raises(ShapeError, match=r"weights has shape"):
        BodyModel(body.vertices, body.faces, body.weights[:, :10], body.joints, body.parents)
    bad_faces = body.faces.copy()
    bad_faces[0, 0] = 10_000
    with pytest.raises(InvalidInputError, match="face indices span"):
        BodyModel(body.vertices, bad_faces, body.weights, body.joints, body.parents)
    bad_v = body.vertices.copy()
    bad_v[3, 1] = np.nan
    with pytest.raises(InvalidInputError, match="NaN or Inf"):
        BodyModel(bad_v, body.faces, body.weights, body.joints, body.parents)
    bad_p = body.parents.copy()
    bad_p[5] = 7
    with pytest.raises(InvalidInputError, match="not a tree"):
        BodyModel(body.vertices, body.faces, body.weights, body.joints, bad_p)


def test_shape_blendshapes_move_joints_through_the_regressor():
    body = load_body_from_arrays(make_smpl_arrays())
    betas = np.array([[1.0, -0.5, 0.0, 0.2]])
    out = body.pose(np.zeros((1, 72)), betas=betas, dtype=torch.float64)
    shaped = body.vertices + np.einsum("vcs,s->vc", body.shape_dirs, betas[0])
    np.testing.assert_allclose(out.vertices[0].numpy(), shaped, atol=1e-12)
    np.testing.assert_allclose(out.joints[0].numpy(), body.joint_regressor @ shaped, atol=1e-12)


def test_canonical_pose_spreads_the_feet_outward():
    body = load_body_from_arrays(make_smpl_arrays())
    pose = canonical_pose()
    assert pose[5] > 0 and pose[8] < 0 and np.count_nonzero(pose) == 2
    rest = body.joints
    posed = body.pose(pose, dtype=torch.float64, use_pose_blendshapes=False).joints[0].numpy()
    assert posed[7, 0] > rest[7, 0] + 0.05  # left ankle further left (+X)
    assert posed[8, 0] < rest[8, 0] - 0.05  # right ankle further right (-X)
