"""The built-in default body (fite_core/body/assets/default_body.npz, built from Anny by
tools/build_default_body.py): SMPL skeleton and conventions, a closed symmetric T-pose mesh.

These tests read only the committed asset (and the build script's pure helpers); anny is not needed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

import fite_core
from fite_core.body import JOINT_INDEX, SMPL_JOINT_NAMES, SMPL_PARENTS, load_body
from fite_core.body.joints import mirror_joint_permutation
from fite_core.body.model import BodyModel
from tools.body_mesh_ops import (
    WEIGHT_SMOOTHING_CUTOFF,
    cotangent_laplacian,
    self_intersections,
    self_intersections_reference,
    smooth_weights,
    weight_gradient_stats,
)
from tools.build_default_body import JOINT_ANCHORS, minimal_rotation, rotation_about, smpl_joint_of_bone

DANCE = Path(fite_core.__file__).parent / "data" / "assets" / "motions" / "dance_127f.npz"
MIRROR = np.array([-1.0, 1.0, 1.0])
SYMMETRY_TOLERANCE = 1e-5  # metres
WEIGHT_TOLERANCE = 1e-6
BONE_LENGTH_TOLERANCE = 1e-5  # metres
STILL_TOLERANCE = 1e-6  # metres
TPOSE_WRIST_HEIGHT_TOLERANCE = 0.05  # metres
TPOSE_MIN_WRIST_X = 0.5  # metres from the mid-line
ELBOW_BEND = 1.2  # radians
# The asset's weights are smoothed (build step 6): Anny's raw merged weights reach 277 per metre
# (p99 104); smoothed over 4 cm they reach 13 (p99 11).
MAX_WEIGHT_GRADIENT = 20.0  # 1/m
P99_WEIGHT_GRADIENT = 15.0  # 1/m
HEAD_WEIGHT_BELOW_SHOULDERS = 0.01


@pytest.fixture(scope="module")
def body() -> BodyModel:
    return load_body("default")


@pytest.fixture(scope="module")
def mirror(body: BodyModel) -> np.ndarray:
    """Index of each vertex's mirror image x -> -x."""
    dist, idx = cKDTree(body.vertices).query(body.vertices * MIRROR)
    assert dist.max() < SYMMETRY_TOLERANCE, f"worst mirror match {dist.max():.2e} m"
    return idx


def test_skeleton_is_smpl(body: BodyModel) -> None:
    assert body.num_joints == 24
    assert body.joint_names == SMPL_JOINT_NAMES
    assert body.parents.tolist() == list(SMPL_PARENTS)
    assert body.pose_dirs is None  # the shape space: tests/fite_core/body/test_shape_space.py


def test_mesh_is_one_closed_outward_component(body: BodyModel) -> None:
    mesh = body.to_trimesh()
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.volume > 0
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    assert labels.max() == 0
    assert len(np.unique(body.faces)) == body.num_vertices  # no stray vertices
    assert 5000 <= body.num_vertices <= 15000


def test_height_metres(body: BodyModel) -> None:
    assert 1.6 <= body.height <= 1.9


def test_weights_are_a_partition_of_unity(body: BodyModel) -> None:
    assert (body.weights >= 0).all()
    assert np.abs(body.weights.sum(1) - 1.0).max() < WEIGHT_TOLERANCE


def test_rest_pose_is_left_right_symmetric(body: BodyModel, mirror: np.ndarray) -> None:
    perm = mirror_joint_permutation()
    np.testing.assert_allclose(body.vertices[mirror] * MIRROR, body.vertices, atol=SYMMETRY_TOLERANCE)
    np.testing.assert_allclose(body.weights[mirror][:, perm], body.weights, atol=WEIGHT_TOLERANCE)
    np.testing.assert_allclose(body.joints[perm] * MIRROR, body.joints, atol=SYMMETRY_TOLERANCE)


def test_dance_keeps_bone_lengths(body: BodyModel) -> None:
    with np.load(DANCE) as motion:
        poses, trans = motion["poses"], motion["trans"]
    out = body.pose(poses, transl=trans)
    child = np.arange(1, 24)
    parent = np.array(SMPL_PARENTS[1:])
    rest = np.linalg.norm(body.joints[child] - body.joints[parent], axis=-1)
    joints = out.joints.numpy().astype(np.float64)
    posed = np.linalg.norm(joints[:, child] - joints[:, parent], axis=-1)
    assert posed.shape == (127, 23)
    assert np.abs(posed - rest).max() < BONE_LENGTH_TOLERANCE


def test_smpl_axes_conventions(body: BodyModel) -> None:
    j = {n: body.joints[i] for n, i in JOINT_INDEX.items()}
    for name in SMPL_JOINT_NAMES:
        if name.startswith("left_"):
            assert j[name][0] > 0, name  # the body's left is +X
        elif name.startswith("right_"):
            assert j[name][0] < 0, name
        else:
            assert abs(j[name][0]) < SYMMETRY_TOLERANCE, name
    assert j["head"][1] > j["neck"][1] > j["spine3"][1] > j["pelvis"][1] > j["left_knee"][1] > j["left_ankle"][1]
    for side in ("left", "right"):
        assert j[f"{side}_foot"][2] > j[f"{side}_ankle"][2] + 0.05  # toes forward: the body faces +Z
    nose = body.vertices[body.vertices[:, 1] > j["head"][1]]
    assert nose[:, 2].max() > j["head"][2] + 0.05  # the face is on the +Z side of the head


def test_bending_left_elbow_moves_only_left_forearm(body: BodyModel) -> None:
    pose = np.zeros(72, dtype=np.float32)
    pose[3 * JOINT_INDEX["left_elbow"] + 1] = -ELBOW_BEND  # flexion of the left elbow (arm along +X)
    out = body.pose(pose)
    moved = np.linalg.norm(out.vertices[0].numpy() - body.vertices, axis=1)
    arm = [JOINT_INDEX[n] for n in ("left_elbow", "left_wrist", "left_hand")]
    weighted = body.weights[:, arm].sum(1) > 0
    assert moved[~weighted].max() < STILL_TOLERANCE
    assert (moved[weighted] > 0.01).sum() > 100
    assert (body.vertices[weighted, 0] > 0).all()  # all of them on the left side
    wrist = out.joints[0, JOINT_INDEX["left_wrist"]].numpy()
    assert wrist[2] > body.joints[JOINT_INDEX["left_wrist"], 2] + 0.1  # the forearm comes forward


def test_rest_pose_is_a_t_pose(body: BodyModel) -> None:
    for side, sign in (("left", 1.0), ("right", -1.0)):
        shoulder = body.joints[JOINT_INDEX[f"{side}_shoulder"]]
        for name in ("elbow", "wrist", "hand"):
            joint = body.joints[JOINT_INDEX[f"{side}_{name}"]]
            assert abs(joint[1] - shoulder[1]) < TPOSE_WRIST_HEIGHT_TOLERANCE, name
        assert sign * body.joints[JOINT_INDEX[f"{side}_wrist"], 0] > TPOSE_MIN_WRIST_X
        # legs straight down: knee and ankle below the hip, within a few centimetres in x
        hip, knee, ankle = (body.joints[JOINT_INDEX[f"{side}_{n}"]] for n in ("hip", "knee", "ankle"))
        assert hip[1] > knee[1] + 0.3 and knee[1] > ankle[1] + 0.3
        assert 0 < sign * (ankle[0] - hip[0]) < 0.06


def test_weights_are_smooth(body: BodyModel) -> None:
    stats = weight_gradient_stats(body.vertices.astype(np.float64), body.faces, body.weights.astype(np.float64))
    assert stats.max <= MAX_WEIGHT_GRADIENT
    assert stats.p99 <= P99_WEIGHT_GRADIENT


def test_smoothing_keeps_weights_local(body: BodyModel) -> None:
    """No hand weight on the legs, no leg weight on the arms, the head's weight stays above the shoulders
    (below the shoulder joints, on the front of the chest under the chin, at most 0.3 %)."""
    w, v, j = body.weights, body.vertices, body.joints
    hands = [JOINT_INDEX[f"{s}_{n}"] for s in ("left", "right") for n in ("wrist", "hand", "elbow")]
    legs = [JOINT_INDEX[f"{s}_{n}"] for s in ("left", "right") for n in ("hip", "knee", "ankle", "foot")]
    below_pelvis = v[:, 1] < j[JOINT_INDEX["pelvis"], 1]
    assert w[below_pelvis][:, hands].max() == 0.0
    arms = (np.abs(v[:, 0]) > j[JOINT_INDEX["left_shoulder"], 0]) & ~below_pelvis
    assert w[arms][:, legs].max() == 0.0
    shoulders = v[:, 1] < j[JOINT_INDEX["left_shoulder"], 1]
    assert w[shoulders, JOINT_INDEX["head"]].max() <= HEAD_WEIGHT_BELOW_SHOULDERS


def test_rest_mesh_does_not_self_intersect(body: BodyModel) -> None:
    assert len(self_intersections(body.vertices.astype(np.float64), body.faces)) == 0


def test_legs_are_apart(body: BodyModel) -> None:
    knee, ankle = body.joints[JOINT_INDEX["left_knee"], 1], body.joints[JOINT_INDEX["left_ankle"], 1]
    section = body.to_trimesh().section(plane_origin=[0.0, 0.5 * (knee + ankle), 0.0], plane_normal=[0.0, 1.0, 0.0])
    assert len(section.discrete) == 2  # a mid-shin slice cuts the two legs apart


# ----------------------------------------------------------------------------- build helpers
def test_self_intersections_fast_matches_reference() -> None:
    a = trimesh.creation.icosphere(subdivisions=2)
    b = trimesh.creation.icosphere(subdivisions=2)
    vertices = np.concatenate([a.vertices, b.vertices + [0.5, 0.2, 0.1]])
    faces = np.concatenate([a.faces, b.faces + len(a.vertices)])
    fast = self_intersections(vertices, faces)
    assert len(fast) > 0
    np.testing.assert_array_equal(fast, self_intersections_reference(vertices, faces))
    apart = np.concatenate([a.vertices, b.vertices + [3.0, 0.0, 0.0]])
    assert len(self_intersections(apart, faces)) == 0


def test_cotangent_laplacian_is_the_dirichlet_energy() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    stiffness, mass = cotangent_laplacian(v, f)
    np.testing.assert_allclose((stiffness - stiffness.T).toarray(), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(stiffness.sum(1)).ravel(), 0.0, atol=1e-12)
    assert mass.sum() == pytest.approx(sphere.area)
    # a flat square of 2 x 2 triangles: the energy of w = 3x is ∫ |∇w|² = 9 x area
    xs, ys = np.meshgrid(np.linspace(0.0, 1.0, 3), np.linspace(0.0, 2.0, 3))
    flat = np.stack([xs.ravel(), ys.ravel(), np.zeros(9)], 1)
    quads = [(r * 3 + c, r * 3 + c + 1, r * 3 + c + 4, r * 3 + c + 3) for r in range(2) for c in range(2)]
    tris = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    k, m = cotangent_laplacian(flat, tris)
    w = 3.0 * flat[:, 0]
    assert w @ (k @ w) == pytest.approx(9.0 * 2.0)
    assert m.sum() == pytest.approx(2.0)


def _two_spheres() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two unit spheres 3 m apart; on the first, weights switch sharply between joints 0 and 1 at z = 0;
    the second carries joint 2 only."""
    a = trimesh.creation.icosphere(subdivisions=3)
    v = np.concatenate([a.vertices, a.vertices + [3.0, 0.0, 0.0]])
    f = np.concatenate([a.faces, a.faces + len(a.vertices)])
    w = np.zeros((len(v), 3))
    first = np.arange(len(v)) < len(a.vertices)
    w[first & (v[:, 2] >= 0), 0] = 1.0
    w[first & (v[:, 2] < 0), 1] = 1.0
    w[~first, 2] = 1.0
    return v, f, w


def test_smooth_weights_diffuses_along_the_surface_only() -> None:
    v, f, w = _two_spheres()
    out = smooth_weights(v, f, w, length=0.3)
    assert (out >= 0).all()
    np.testing.assert_allclose(out.sum(1), 1.0, atol=1e-12)
    assert weight_gradient_stats(v, f, out).max < 0.5 * weight_gradient_stats(v, f, w).max
    second = np.arange(len(v)) >= len(v) // 2
    np.testing.assert_array_equal(out[second], w[second])  # no path between the spheres: untouched
    assert out[~second, 2].max() == 0.0
    # local: far from the switch (z = ±1, the poles) the weights are unchanged
    poles = ~second & (np.abs(v[:, 2]) > 0.99)
    np.testing.assert_allclose(out[poles], w[poles], atol=WEIGHT_SMOOTHING_CUTOFF)
    # a longer diffusion length gives a wider ramp: more vertices share both joints
    wider = smooth_weights(v, f, w, length=0.6)
    assert ((wider[:, :2] > 0).sum(1) == 2).sum() > ((out[:, :2] > 0).sum(1) == 2).sum()
    np.testing.assert_array_equal(smooth_weights(v, f, w, length=0.0), w)


def test_rotation_helpers() -> None:
    a, b = np.array([0.3, -0.7, 0.2]), np.array([1.0, 0.0, 0.0])
    r = minimal_rotation(a, b)
    np.testing.assert_allclose(r @ (a / np.linalg.norm(a)), b, atol=1e-12)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(r @ np.cross(a, b), np.cross(a, b), atol=1e-12)  # the axis stays put
    np.testing.assert_allclose(rotation_about(np.array([0.0, 0.0, 2.0]), np.pi / 2) @ b, [0.0, 1.0, 0.0], atol=1e-12)


def test_bone_mapping_is_mirror_consistent() -> None:
    assert set(JOINT_ANCHORS) == set(SMPL_JOINT_NAMES)
    perm = mirror_joint_permutation()
    for bone in ("upperleg02", "lowerleg01", "foot", "toe3-2", "clavicle", "upperarm02", "wrist", "finger3-2"):
        left, right = JOINT_INDEX[smpl_joint_of_bone(f"{bone}.L")], JOINT_INDEX[smpl_joint_of_bone(f"{bone}.R")]
        assert perm[left] == right
    assert smpl_joint_of_bone("spine01") == "spine3"
    assert smpl_joint_of_bone("finger2-1.L") == "left_hand"
    assert smpl_joint_of_bone("metacarpal2.R") == "right_wrist"
    with pytest.raises(KeyError):
        smpl_joint_of_bone("tail01")


def test_pose_is_batched_like_torch(body: BodyModel) -> None:
    pose = torch.zeros(2, 72)
    out = body.pose(pose)
    np.testing.assert_allclose(out.vertices[0].numpy(), body.vertices, atol=STILL_TOLERANCE)
