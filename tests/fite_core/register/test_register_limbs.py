"""The limb search (fite_core.register.limbs), the clamped scan-to-body residual and the correspondences
held between steps, on the stand-in body."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from fite_core.body import JOINT_INDEX
from fite_core.register import losses
from fite_core.register.limbs import (
    LIMBS,
    fibonacci_directions,
    limb_candidates,
    limb_costs,
    limb_mask,
    limb_problem,
    search_limbs,
)
from fite_core.register.limits import within_limits
from fite_core.register.objective import Objective, scan_problem
from fite_core.register.posing import body_subset, spread_subset
from tests.fite_core.register.register_fixtures import clothed_scan, known_pose, shaped_standin, small_config

TRANSL = np.array([0.0, 1.0, 0.0])


@functools.cache
def _setup():
    body = shaped_standin()
    config = small_config()
    sub = body_subset(body, spread_subset(body.vertices, body.faces, config.optim.body_points, 0))
    scan = clothed_scan(body, known_pose(), TRANSL)
    return body, sub, scan_problem(scan, config), config


def _joints(pose: np.ndarray) -> np.ndarray:
    body = shaped_standin()
    with torch.no_grad():
        out = body.pose(torch.as_tensor(pose[None]), torch.as_tensor(TRANSL[None]), dtype=torch.float64)
    return out.joints[0].numpy()


def test_directions_cover_the_sphere_and_candidates_keep_the_limits():
    d = fibonacci_directions(32)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert np.abs(d.mean(0)).max() < 0.05  # spread evenly: no side favoured
    _, sub, _, _ = _setup()
    rest = sub.joints.numpy()
    for limb in LIMBS:
        cand = limb_candidates(limb, rest)
        assert len(cand) > 30, limb.name
        up, low = JOINT_INDEX[limb.upper], JOINT_INDEX[limb.lower]
        pose = np.zeros((len(cand), 72))
        pose[:, 3 * up : 3 * up + 3], pose[:, 3 * low : 3 * low + 3] = cand[:, :3], cand[:, 3:]
        assert within_limits(pose).all()


def test_limb_masks_pick_each_limb_side():
    body, sub, _, _ = _setup()
    rest = sub.rest.numpy()
    pelvis = body.joints[JOINT_INDEX["pelvis"]]
    left_arm, right_leg = limb_mask(sub, LIMBS[0]), limb_mask(sub, LIMBS[3])
    assert left_arm.sum() > 20 and right_leg.sum() > 20
    assert (rest[left_arm, 0] > pelvis[0]).all()  # the body's left is +X
    assert (rest[right_leg, 0] < pelvis[0] + 0.02).all() and (rest[right_leg, 1] < pelvis[1] + 0.05).all()
    assert not (left_arm & right_leg).any()


@pytest.mark.slow
def test_the_true_limb_scores_best_and_a_limb_moved_away_is_found_again():
    body, sub, problem, config = _setup()
    truth = known_pose()
    start = truth.copy()
    for name in ("left_shoulder", "left_elbow", "left_knee", "left_hip"):
        i = JOINT_INDEX[name]
        start[3 * i : 3 * i + 3] = 0.0  # arm out in the T pose, leg straight
    start[3 * JOINT_INDEX["left_shoulder"] + 2] = 0.9  # the arm raised, far from the scan's
    arm = LIMBS[0]
    lp = limb_problem(sub, problem.grid, problem.points, truth, TRANSL, None, arm, 1.0, 0.005)
    up, low = JOINT_INDEX[arm.upper], JOINT_INDEX[arm.lower]
    configs = np.stack([np.r_[p[3 * up : 3 * up + 3], p[3 * low : 3 * low + 3]] for p in (truth, start)])
    cost = limb_costs(lp, configs)
    assert cost[0] < 0.5 * cost[1], cost
    before = np.linalg.norm(_joints(start) - _joints(truth), axis=1)
    found = search_limbs(sub, problem.grid, problem.points, start, TRANSL, None, 1.0, 0.005)
    after = np.linalg.norm(_joints(found.pose) - _joints(truth), axis=1)
    assert "left_arm" in found.moved
    for joint in ("left_elbow", "left_wrist", "left_ankle"):
        j = JOINT_INDEX[joint]
        assert before[j] > 0.1 and after[j] < 0.05, (joint, before[j], after[j])


def test_a_clamped_residual_does_not_pull_a_far_body_point():
    body = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], requires_grad=True)
    normals = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    scan = torch.tensor([[0.0, 0.01, 0.0], [1.0, 0.08, 0.0]])  # 1 cm and 8 cm above
    nearest = torch.tensor([0, 1])
    losses.scan_to_body_loss(scan, body, normals, nearest, scale=0.015, cutoff=3.0).backward()
    g = body.grad.numpy()
    assert g[0, 1] < 0 and g[1, 1] == 0.0  # 8 cm > 3 x 1.5 cm: clamped, no pull
    body.grad = None
    losses.scan_to_body_loss(scan, body, normals, nearest, scale=0.015).backward()
    assert body.grad.numpy()[1, 1] < 0  # unclamped, the kernel's tail still pulls


def test_held_correspondences_are_the_last_ones_found():
    _, sub, problem, config = _setup()
    objective = Objective(sub, problem, config.loss)
    pose = torch.as_tensor(known_pose()[None], dtype=torch.float32)
    moved = pose.clone()
    moved[0, 3 * JOINT_INDEX["left_shoulder"] + 2] += 0.4
    transl = torch.as_tensor(TRANSL[None], dtype=torch.float32)
    objective(pose, transl, body_to_scan=1.0)
    _, held = objective(moved, transl, body_to_scan=1.0, refresh=False)
    _, fresh = objective(moved, transl, body_to_scan=1.0)
    _, held_again = objective(moved, transl, body_to_scan=1.0, refresh=False)
    assert held.total != fresh.total  # the arm moved: the held correspondences differ from new ones...
    assert held_again.total == fresh.total  # ...and after a refresh they are the new ones
