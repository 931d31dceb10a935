"""SkinningField: query (vs a numpy reference), gradients, border, save/load and validation."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
import torch

from fite_core.body import canonical_pose
from fite_core.errors import IncompatibleArtefactError, InvalidInputError, ShapeError
from fite_core.skinning import GridCube, SkinningConfig, SkinningField, load_skinning_field
from fite_core.skinning.grid import trilinear_reference
from tests.fite_core.skinning.skinning_fixtures import make_body

J, R = 5, 7


def random_field(seed: int = 0, resolution: int = R) -> SkinningField:
    rng = np.random.default_rng(seed)
    w = rng.random((J, resolution, resolution, resolution)).astype(np.float32)
    w /= w.sum(0, keepdims=True)
    return SkinningField(
        weights=w,
        cube=GridCube(np.array([0.1, -0.3, 0.05]), 1.7, resolution),
        body_fingerprint="0123456789abcdef",
        canonical_pose=np.zeros(3 * J, dtype=np.float32),
        config=SkinningConfig(resolution=resolution),
        joint_names=tuple(f"j{i}" for i in range(J)),
        solve_info={"seconds": 1.0},
    )


def test_query_matches_numpy_reference_inside_and_outside():
    f = random_field()
    rng = np.random.default_rng(1)
    pts = f.cube.centre + (rng.random((300, 3)) - 0.5) * f.cube.side * 1.4  # some outside the cube
    got = f.query(torch.as_tensor(pts)).numpy()
    np.testing.assert_allclose(got, trilinear_reference(f.weights, f.cube, pts), atol=1e-6)
    np.testing.assert_allclose(got.sum(1), 1.0, atol=1e-5)


def test_query_at_nodes_and_border_value():
    f = random_field()
    nodes = f.cube.node_positions()
    got = f.query(torch.as_tensor(nodes[2, 3, 4])).numpy()
    np.testing.assert_allclose(got, f.weights[:, 2, 3, 4], atol=1e-6)
    far = nodes[0, 3, 4] - np.array([5.0, 0.0, 0.0])
    np.testing.assert_allclose(f.query(torch.as_tensor(far)).numpy(), f.weights[:, 0, 3, 4], atol=1e-6)


def test_query_batch_shape_dtype_and_device():
    f = random_field()
    pts = torch.zeros(2, 3, 4, 3, dtype=torch.float32)
    out = f.query(pts)
    assert out.shape == (2, 3, 4, J) and out.dtype == torch.float32 and out.device == pts.device
    assert f.query(pts.double()).dtype == torch.float64
    with pytest.raises(ShapeError):
        f.query(torch.zeros(4, 2))
    with pytest.raises(InvalidInputError):
        f.query(torch.zeros(4, 3, dtype=torch.long))


def test_query_is_differentiable_in_the_points():
    f = random_field()
    rng = np.random.default_rng(2)
    pts = torch.as_tensor(f.cube.centre + (rng.random((20, 3)) - 0.5) * f.cube.side * 0.6, dtype=torch.float64)
    pts.requires_grad_(True)
    proj = torch.as_tensor(rng.standard_normal(J))
    (f.query(pts) @ proj).sum().backward()
    eps = 1e-6
    for a in range(3):
        d = torch.zeros(3, dtype=torch.float64)
        d[a] = eps
        with torch.no_grad():
            fd = ((f.query(pts + d) - f.query(pts - d)) @ proj) / (2 * eps)
        np.testing.assert_allclose(pts.grad[:, a].numpy(), fd.numpy(), rtol=1e-4, atol=1e-6)
    outside = torch.as_tensor(f.cube.centre + np.array([10.0, 0, 0]))[None].requires_grad_(True)
    (f.query(outside) @ proj).sum().backward()
    assert outside.grad[0, 0] == 0  # border value: constant across the x face outside the cube
    assert outside.grad[0, 1:].abs().sum() > 0


def test_save_load_float32_roundtrip(tmp_path):
    f = random_field()
    path = f.save(tmp_path / "skin.npz")
    g = load_skinning_field(path)
    np.testing.assert_array_equal(g.weights, f.weights)
    assert g.cube == f.cube
    assert g.body_fingerprint == f.body_fingerprint and g.joint_names == f.joint_names
    assert g.config == f.config and g.solve_info == f.solve_info
    assert g.fingerprint() == f.fingerprint()
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write leaves no temporary file


def test_save_load_float16_within_tolerance(tmp_path):
    f = random_field(resolution=16)
    g = load_skinning_field(f.save(tmp_path / "skin16.npz", float16=True))
    assert g.weights.dtype == np.float32
    assert np.abs(g.weights - f.weights).max() <= 1e-3
    assert np.abs(g.weights.sum(0) - 1.0).max() <= 1e-5
    assert (tmp_path / "skin16.npz").stat().st_size < (f.save(tmp_path / "skin32.npz").stat().st_size)


def test_fingerprint_changes_with_content():
    f, g = random_field(0), random_field(1)
    assert f.fingerprint() != g.fingerprint()
    assert f.fingerprint() == random_field(0).fingerprint()


def test_check_body():
    body = make_body()
    f = random_field()
    with pytest.raises(IncompatibleArtefactError, match="computed for body"):
        f.check_body(body)
    f.body_fingerprint = body.fingerprint()
    f.check_body(body)


def _rewrite(path, **changes):
    with np.load(path) as npz:
        data = {k: npz[k] for k in npz.files}
    for k, v in changes.items():
        if v is None:
            data.pop(k)
        else:
            data[k] = v
    np.savez(path, **data)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"kind": np.array("fite.template")}, "kind is"),
        ({"format_version": np.array(99)}, "format version"),
        ({"weights": None}, "missing keys"),
        ({"weights": np.zeros((J, 3, 3, 3), np.float32)}, "shape"),
        ({"weights": np.full((J, R, R, R), 2.0, np.float32)}, "span"),
        ({"weights": np.zeros((J, R, R, R), np.float32)}, "sum to one"),
        ({"weights": np.ones((J, R, R, R), np.int32)}, "dtype"),
        ({"config": np.array("{not json")}, "JSON"),
        ({"config": np.array(json.dumps({"resolution": 7, "bogus": 1}))}, "unknown skinning config keys"),
    ],
)
def test_load_rejects_bad_files(tmp_path, changes, message):
    path = random_field().save(tmp_path / "skin.npz")
    _rewrite(path, **changes)
    with pytest.raises(InvalidInputError, match=message):
        load_skinning_field(path)


def test_load_rejects_missing_and_corrupt(tmp_path):
    with pytest.raises(InvalidInputError, match="does not exist"):
        load_skinning_field(tmp_path / "none.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InvalidInputError, match="cannot read"):
        load_skinning_field(bad)
    with zipfile.ZipFile(tmp_path / "empty.npz", "w"):
        pass
    with pytest.raises(InvalidInputError, match="missing keys"):
        load_skinning_field(tmp_path / "empty.npz")


def test_field_validates_its_arrays():
    f = random_field()
    with pytest.raises(ShapeError):
        SkinningField(f.weights[:, :3], f.cube, "x", f.canonical_pose, f.config)
    with pytest.raises(InvalidInputError):
        SkinningField(f.weights.astype(np.float64), f.cube, "x", f.canonical_pose, f.config)
    with pytest.raises(ShapeError):
        SkinningField(f.weights, f.cube, "x", canonical_pose(), f.config)  # 72 values for 5 joints
