"""The registration's terms on tiny inputs: values, one-sidedness, gradients pointing the right way;
the signed-distance grid against its direct evaluation; the posed subset against BodyModel.pose."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from fite_core.data.poses import builtin_motion
from fite_core.errors import InvalidInputError, ShapeError
from fite_core.register import losses
from fite_core.register.frame import check_height, floor_mask, scan_shape, to_body_frame, yaw_root
from fite_core.register.limits import joint_limits, within_limits
from fite_core.register.posing import body_subset, pose_subset, pose_subset_reference, spread_subset
from fite_core.register.sdf import (
    build_sdf_grid,
    sample_sdf,
    sample_sdf_reference,
    signed_distance_points,
)
from tests.fite_core.register.register_fixtures import known_pose, shaped_standin


def _sphere(n: int = 3000, radius: float = 0.3, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return radius * d, d


# ---------------------------------------------------------------------------- losses
def test_outside_loss_is_zero_inside_and_pushes_outside_points_in():
    sdf = torch.tensor([-0.05, -0.001, 0.0, 0.02, 0.1], requires_grad=True)
    loss = losses.outside_loss(sdf)
    loss.backward()
    assert loss.item() == pytest.approx((0.02**2 + 0.1**2) / 5)
    grad = sdf.grad.numpy()
    assert (grad[:3] == 0).all()  # one-sided: inside points cost nothing and feel nothing
    assert (grad[3:] > 0).all() and grad[4] > grad[3]  # descending moves them inward, the farther the harder


def test_geman_mcclure_is_quadratic_small_and_bounded_large():
    r = torch.tensor([0.001, 0.01, 1.0, 10.0])
    v = losses.geman_mcclure(r, 0.01)
    assert v[0].item() == pytest.approx(0.001**2 / 0.01**2, rel=0.02)
    assert v[1].item() == pytest.approx(0.5)
    assert (v < 1).all() and v[3] > v[2] > 0.99


def test_scan_to_body_pulls_the_body_toward_tight_points_and_ignores_loose_ones():
    body = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], requires_grad=True)
    normals = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    scan = torch.tensor([[0.0, 0.01, 0.0], [1.0, 0.5, 0.0]])  # 1 cm above point 0, 50 cm above point 1
    nearest = losses.nearest_indices(scan, body)
    assert nearest.tolist() == [0, 1]
    loss = losses.scan_to_body_loss(scan, body, normals, nearest, scale=0.015)
    loss.backward()
    g = body.grad.numpy()
    assert g[0, 1] < 0  # descending moves body point 0 up, onto its scan point
    assert abs(g[1, 1]) < 1e-3 * abs(g[0, 1])  # the loose point hardly pulls
    body.grad = None
    at_gap = losses.scan_to_body_loss(scan[:1], body, normals, nearest[:1], scale=0.015, offset=0.01)
    assert at_gap.item() == pytest.approx(0.0, abs=1e-9)  # scan exactly the cloth gap outside: no cost


def test_nearest_indices_match_brute_force():
    rng = np.random.default_rng(1)
    pts = torch.as_tensor(rng.normal(size=(300, 3)))
    qs = torch.as_tensor(rng.normal(size=(100, 3)))
    assert torch.equal(losses.nearest_indices(qs, pts), losses.nearest_indices_reference(qs, pts))


def test_body_to_scan_pulls_body_points_onto_the_scan():
    scan = torch.tensor([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    body = torch.tensor([[0.0, 0.1, 0.0]], requires_grad=True)
    loss = losses.body_to_scan_loss(body, cKDTree(scan.numpy()), scan)
    loss.backward()
    assert loss.item() == pytest.approx(0.01)
    assert body.grad[0, 1] > 0  # descending moves it down onto the nearest scan point


def test_joint_limit_loss_is_zero_within_and_pushes_back_beyond():
    lo, hi = (torch.as_tensor(a, dtype=torch.float32) for a in joint_limits())
    knee = 3 * 4  # left_knee x: bends one way only
    pose = torch.zeros(1, 72)
    assert losses.joint_limit_loss(pose, lo, hi).item() == 0.0
    pose[0, knee] = -1.0  # hyper-extended knee
    pose.requires_grad_(True)
    loss = losses.joint_limit_loss(pose, lo, hi)
    loss.backward()
    assert loss.item() > 0 and pose.grad[0, knee] < 0  # descending bends it back
    assert (pose.grad[0, :knee] == 0).all()


def test_priors_are_quadratic():
    pose = torch.zeros(2, 72)
    pose[:, :3] = 1.0  # the root is free
    pose[0, 3] = 0.5
    assert losses.pose_l2_loss(pose).item() == pytest.approx(0.25)
    assert losses.temporal_loss(pose, torch.zeros(2, 72)).item() == pytest.approx(0.25)
    assert losses.betas_loss(torch.tensor([0.3, -0.4])).item() == pytest.approx(0.25)


def test_the_builtin_dance_lies_within_the_joint_limits():
    poses = builtin_motion("dance").poses
    assert within_limits(poses, margin_deg=0.0).all()
    bent_back = np.zeros((1, 72))
    bent_back[0, 3 * 4] = math.radians(-40)  # a knee bent the wrong way
    assert not within_limits(bent_back).any()


# ---------------------------------------------------------------------------- signed distance
def test_point_signed_distance_of_a_sphere():
    pts, nrm = _sphere()
    q = np.array([[0.0, 0.0, 0.0], [0.0, 0.25, 0.0], [0.0, 0.32, 0.0], [0.5, 0.0, 0.0]])
    d = signed_distance_points(pts, nrm, q, 8)
    assert d[0] < -0.2 and d[1] == pytest.approx(-0.05, abs=0.01)
    assert d[2] == pytest.approx(0.02, abs=0.005) and d[3] == pytest.approx(0.2, abs=0.02)


def test_grid_sampling_matches_the_reference_and_the_direct_values():
    pts, nrm = _sphere()
    grid = build_sdf_grid(pts, nrm, voxel=0.03, margin=0.1)
    rng = np.random.default_rng(2)
    q = torch.as_tensor(rng.uniform(-0.45, 0.45, size=(500, 3)), dtype=torch.float32)
    fast, ref = sample_sdf(grid, q), sample_sdf_reference(grid, q)
    assert torch.allclose(fast, ref, atol=1e-5)
    direct = signed_distance_points(pts, nrm, q.double().numpy(), 8)
    near = np.abs(direct) < 0.15
    assert np.abs(fast.numpy()[near] - direct[near]).mean() < 0.004


def test_grid_gradient_points_out_and_grows_beyond_the_grid():
    pts, nrm = _sphere()
    grid = build_sdf_grid(pts, nrm, voxel=0.03, margin=0.1)
    x = torch.tensor([[0.33, 0.0, 0.0], [5.0, 0.0, 0.0]], requires_grad=True)
    v = sample_sdf(grid, x)
    v.sum().backward()
    assert x.grad[0, 0] > 0.5  # the distance rises outward
    assert v[1].item() > 4.0 and x.grad[1, 0] > 0.9  # far outside the grid: still pulled back


def test_sdf_refuses_bad_shapes():
    pts, nrm = _sphere(100)
    with pytest.raises(ShapeError):
        signed_distance_points(pts, nrm[:50], pts, 8)
    grid = build_sdf_grid(pts, nrm, voxel=0.05, margin=0.1)
    with pytest.raises(ShapeError):
        sample_sdf(grid, torch.zeros(4, 2))


# ---------------------------------------------------------------------------- frame
def test_z_up_millimetres_become_y_up_metres():
    pts = np.array([[1000.0, 0.0, 1800.0]])  # 1.8 m up in a Z-up scan, in mm
    out = to_body_frame(pts, "z", "mm")
    assert np.allclose(out, [[1.0, 1.8, 0.0]])
    with pytest.raises(InvalidInputError, match="accepted"):
        to_body_frame(pts, "x", "m")
    with pytest.raises(InvalidInputError, match="accepted"):
        to_body_frame(pts, "y", "inch")


def test_a_floor_plane_is_found_and_a_person_alone_has_none():
    pts, nrm = _sphere(4000, radius=0.8)
    pts = pts + [0.0, 0.9, 0.0]
    assert not floor_mask(pts, nrm, 0.012).any()
    rng = np.random.default_rng(3)
    floor = np.column_stack([rng.uniform(-1, 1, 800), np.full(800, 0.08), rng.uniform(-1, 1, 800)])
    up = np.tile([0.0, 1.0, 0.0], (800, 1))
    mask = floor_mask(np.vstack([pts, floor]), np.vstack([nrm, up]), 0.012)
    assert mask[4000:].all() and mask[:4000].mean() < 0.01


def test_height_check_names_the_units():
    pts, _ = _sphere(500, radius=800.0)  # a person in mm read as metres
    with pytest.raises(InvalidInputError, match="--units"):
        check_height(scan_shape(pts), 0.5, 2.6)


def test_yaw_root_turns_the_left_side_to_the_axis():
    from scipy.spatial.transform import Rotation

    for yaw in (0.3, 2.0, -1.2):
        left = Rotation.from_rotvec(yaw_root(yaw)).apply([1.0, 0.0, 0.0])
        assert np.allclose(left, [math.cos(yaw), 0.0, math.sin(yaw)], atol=1e-9)


# ---------------------------------------------------------------------------- posing
def test_posed_subset_matches_the_body_model_with_shape():
    body = shaped_standin()
    assert np.allclose(body.joint_regressor @ body.vertices, body.joints, atol=1e-9)
    index = spread_subset(body.vertices, body.faces, 500, seed=0)
    assert len(np.unique(index)) == 500
    sub = body_subset(body, index, num_betas=2, dtype=torch.float64)
    pose = torch.as_tensor(known_pose()[None])
    transl = torch.tensor([[0.1, 0.9, -0.2]], dtype=torch.float64)
    betas = torch.tensor([0.05, -0.03], dtype=torch.float64)
    fast = pose_subset(sub, pose, transl, betas)
    ref_points, ref_joints = pose_subset_reference(body, index, pose, transl, betas)
    assert torch.allclose(fast.points, ref_points, atol=1e-9)
    assert torch.allclose(fast.joints, ref_joints, atol=1e-9)
    assert torch.allclose(fast.normals.norm(dim=-1), torch.ones(1, 500, dtype=torch.float64))


# ---------------------------------------------------------------------------- config
def test_config_presets_round_trip_and_refuse_bad_values():
    from fite_core.register.config import REGISTER_PRESETS, RegisterConfig

    for name, config in REGISTER_PRESETS.items():
        assert config.preset == name
        assert RegisterConfig.from_dict(config.to_dict()) == config
    with pytest.raises(InvalidInputError, match="unknown register config keys"):
        RegisterConfig.from_dict({"nope": 1})
    with pytest.raises(InvalidInputError, match="pose_steps"):
        RegisterConfig.preset_config("fast").with_optim(pose_steps=0)
    with pytest.raises(InvalidInputError, match="yaw_candidates"):
        RegisterConfig.preset_config("fast").with_optim(yaw_candidates=3)
    with pytest.raises(InvalidInputError, match="non-negative"):
        RegisterConfig.from_dict({"loss": {"temporal": -1.0}})
