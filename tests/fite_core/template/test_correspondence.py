import numpy as np
import pytest
import torch

from fite_core.body.model import BodyModel
from fite_core.errors import InvalidInputError, ShapeError
from fite_core.template.config import CorrespondenceConfig
from fite_core.template.correspondence import (
    CorrespondenceSearch,
    pose_transforms,
    search_correspondences,
    search_correspondences_reference,
    skin_with_field,
)
from tests.fite_core.template.analytic_body import (
    CANONICAL_JOINTS,
    analytic_transforms,
    analytic_weights,
    arm_down_pose,
    points_near_bones,
    random_pose,
)

TOL = 1e-5
ALL_BONES = list(range(24))


def _nearest_valid_distance(corr, truth):
    d = (corr.candidates - truth[:, :, None]).norm(dim=-1)
    return torch.where(corr.valid, d, torch.full_like(d, float("inf"))).min(-1).values


@pytest.fixture(scope="module")
def posed_set():
    pose = random_pose(3, std=0.3, seed=1)
    transforms = analytic_transforms(pose)
    canonical = points_near_bones(3 * 200, ALL_BONES, seed=2).reshape(3, 200, 3)
    posed = skin_with_field(canonical, analytic_weights, transforms)
    return canonical, posed, transforms


@pytest.mark.parametrize("jacobian_init", ["bone", "finite_difference"])
def test_known_correspondences_are_recovered(posed_set, jacobian_init):
    canonical, posed, transforms = posed_set
    corr = search_correspondences(
        posed, transforms, analytic_weights, CorrespondenceConfig(jacobian_init=jacobian_init)
    )
    assert corr.candidates.shape == (3, 200, 9, 3) and corr.valid.shape == (3, 200, 9)
    dist = _nearest_valid_distance(corr, canonical)
    # Points near all 24 bones, from the 9 init bones. The few misses (near bent knees and the feet)
    # still have valid candidates: other true pre-images where the blended skinning folds.
    assert (dist <= TOL).float().mean() >= 0.97
    assert corr.has_candidate.all()
    # every valid candidate really maps onto its posed point
    again = skin_with_field(corr.candidates.reshape(3, -1, 3), analytic_weights, transforms).reshape(3, 200, 9, 3)
    err = (again - posed[:, :, None]).norm(dim=-1)
    assert (err[corr.valid] < TOL).all()
    assert torch.allclose(err[corr.valid], corr.residual_norm[corr.valid], atol=1e-6)


def test_touching_parts_give_several_valid_candidates():
    transforms = analytic_transforms(arm_down_pose())
    hand = torch.tensor([[[0.75, 0.42, 0.0]]])  # canonical point on the left hand, arm hangs beside the thigh
    x = skin_with_field(hand, analytic_weights, transforms)
    assert abs(float(x[0, 0, 0]) - 0.31) < 0.03 and abs(float(x[0, 0, 1]) + 0.13) < 0.03
    corr = search_correspondences(x, transforms, analytic_weights)
    cands = corr.candidates[0, 0][corr.valid[0, 0]]
    near_hand = (cands - hand[0, 0]).norm(dim=-1) <= TOL
    near_thigh = (cands - x[0, 0]).norm(dim=-1) < 1e-3  # the thigh does not move: its pre-image is x itself
    assert near_hand.any() and near_thigh.any()
    assert (near_hand | near_thigh).all()
    assert (hand[0, 0] - x[0, 0]).norm() > 0.3  # two distinct canonical places


def test_unconverged_rows_are_marked(posed_set):
    _, posed, transforms = posed_set
    short = search_correspondences(posed, transforms, analytic_weights, CorrespondenceConfig(max_steps=2))
    full = search_correspondences(posed, transforms, analytic_weights)
    assert short.valid.sum() < full.valid.sum()
    assert (short.residual_norm[~short.valid] >= TOL).all()
    assert (short.steps <= 2).all() and (short.steps[~short.valid] == 2).all()
    # a field that jitters at every look-up: no iterate ever reaches the tolerance
    gen = torch.Generator().manual_seed(0)

    def jittery(p):
        w = analytic_weights(p) + 1e-3 * torch.rand(p.shape[:-1] + (24,), generator=gen)
        return w / w.sum(-1, keepdim=True)

    never = search_correspondences(posed[:, :20], transforms, jittery)
    assert not never.valid.any() and (never.steps == 50).all()


def test_candidates_outside_the_field_cube_are_not_valid():
    transforms = analytic_transforms(arm_down_pose())
    hand = torch.tensor([[[0.75, 0.42, 0.0]]])
    x = skin_with_field(hand, analytic_weights, transforms)
    bounds = torch.tensor([[-0.5, -1.0, -0.5], [0.5, 1.0, 0.5]])  # excludes the canonical hand (x = 0.75)
    corr = search_correspondences(x, transforms, analytic_weights, bounds=bounds)
    cands = corr.candidates[0, 0][corr.valid[0, 0]]
    assert len(cands) > 0 and (cands[:, 0] <= 0.5).all()
    unbounded = search_correspondences(x, transforms, analytic_weights)
    assert unbounded.valid.sum() > corr.valid.sum()


def test_chunking_gives_the_same_result(posed_set):
    _, posed, transforms = posed_set
    posed = posed[:, :100]
    whole = search_correspondences(posed, transforms, analytic_weights, CorrespondenceConfig(chunk_size=1 << 20))
    per_chunk = CorrespondenceConfig(chunk_size=9 * 37 + 5)  # 37 points a chunk, the last one partial
    chunked = search_correspondences(posed, transforms, analytic_weights, per_chunk)
    # the same points converge to the same candidates; a point whose residual lands on the convergence
    # threshold may flip either way with the summation order of another chunking (or thread count)
    assert (whole.valid != chunked.valid).float().mean() < 0.01
    both = whole.valid & chunked.valid
    assert both.sum() >= 0.95 * whole.valid.sum() > 0
    assert torch.allclose(whole.candidates[both], chunked.candidates[both], atol=1e-5)
    assert (whole.steps != chunked.steps).float().mean() < 0.01


def test_fast_search_matches_the_one_row_reference():
    pose = random_pose(2, std=0.3, seed=5)
    transforms = analytic_transforms(pose).double()
    canonical = points_near_bones(2 * 6, ALL_BONES, seed=6).reshape(2, 6, 3).double()

    def weights64(p):
        return analytic_weights(p)

    posed = skin_with_field(canonical, weights64, transforms)
    cfg = CorrespondenceConfig(tolerance=1e-9)
    fast = search_correspondences(posed, transforms, weights64, cfg)
    ref = search_correspondences_reference(posed, transforms, weights64, cfg)
    assert torch.equal(fast.valid, ref.valid) and torch.equal(fast.steps, ref.steps)
    assert torch.allclose(fast.candidates, ref.candidates, atol=1e-9)


def test_no_gradient_flows_into_candidates(posed_set):
    _, posed, transforms = posed_set
    posed = posed.clone().requires_grad_(True)
    corr = search_correspondences(posed[:, :5], transforms, analytic_weights)
    assert not corr.candidates.requires_grad


def test_bad_inputs_are_explained(posed_set):
    _, posed, transforms = posed_set
    with pytest.raises(ShapeError, match="B x N x 3"):
        search_correspondences(posed[0], transforms, analytic_weights)
    with pytest.raises(ShapeError, match="one set of joint transforms"):
        search_correspondences(posed, transforms[:2], analytic_weights)
    with pytest.raises(InvalidInputError, match="joint indices below 24"):
        search_correspondences(posed, transforms, analytic_weights, CorrespondenceConfig(init_bones=(0, 30)))
    with pytest.raises(ShapeError, match="min corner"):
        CorrespondenceSearch(analytic_weights, CorrespondenceConfig(), torch.zeros(3))(posed, transforms)


def test_pose_transforms_of_a_body_are_relative_to_the_canonical_pose():
    rng = np.random.default_rng(0)
    joints = CANONICAL_JOINTS.numpy().astype(np.float64)
    verts = np.repeat(joints, 4, 0) + 0.02 * rng.standard_normal((96, 3))
    weights = np.repeat(np.eye(24), 4, 0)
    faces = np.stack([np.arange(94), np.arange(1, 95), np.arange(2, 96)], 1)
    from fite_core.body.joints import SMPL_PARENTS

    body = BodyModel(verts, faces, weights, joints, np.array(SMPL_PARENTS))
    canon = np.zeros(72, dtype=np.float32)
    canon[5] = 0.26
    poses = np.stack([canon, random_pose(1, seed=3)[0].numpy()])
    t = pose_transforms(body, poses, canon)
    assert t.shape == (2, 24, 4, 4)
    assert torch.allclose(t[0], torch.eye(4).expand(24, 4, 4), atol=1e-5)
    # a canonical vertex rigidly bound to joint j moves like the posed body's vertex
    canon_verts = body.pose(canon[None], use_pose_blendshapes=False).vertices[0]
    posed_verts = body.pose(poses[1:], use_pose_blendshapes=False).vertices[0]
    owner = np.repeat(np.arange(24), 4)
    moved = (t[1, owner, :3, :3] @ canon_verts[..., None])[..., 0] + t[1, owner, :3, 3]
    assert torch.allclose(moved, posed_verts, atol=1e-5)


def test_repeated_roots_are_merged(posed_set):
    _, posed, transforms = posed_set
    merged = search_correspondences(posed, transforms, analytic_weights)
    kept = search_correspondences(posed, transforms, analytic_weights, CorrespondenceConfig(merge_distance=0.0))
    assert torch.equal(merged.valid, kept.valid & merged.valid)  # merging only removes candidates
    assert merged.valid.sum() < 0.5 * kept.valid.sum()  # most starts find the same root
    assert torch.equal(merged.has_candidate, kept.has_candidate)
    # every dropped candidate repeats a kept one of the same point; kept ones are pairwise distinct
    d = (merged.candidates[..., :, None, :] - merged.candidates[..., None, :, :]).norm(dim=-1)
    dropped = kept.valid & ~merged.valid
    near_kept = ((d < 1e-3) & merged.valid[..., None, :]).any(-1)
    assert near_kept[dropped].all()
    pair = merged.valid[..., :, None] & merged.valid[..., None, :] & ~torch.eye(9, dtype=torch.bool)
    assert (d[pair] >= 1e-3).all()
