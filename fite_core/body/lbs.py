"""Linear blend skinning maths, batched in torch (SMPL's conventions).

Plain functions, no modules. Dimension legend:
    B  batch (poses)          V  vertices           J  joints
    N  points                 S  shape coefficients P  pose-blendshape features (9 x (J - 1))
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from jaxtyping import Float
from torch import Tensor

from fite_core.errors import ShapeError

_SMALL_ANGLE_SQ = 1e-12


def _check_last_dims(name: str, t: Tensor, dims: tuple[int, ...]) -> None:
    if t.shape[-len(dims) :] != torch.Size(dims):
        want = " x ".join(["..."] + [str(d) for d in dims])
        raise ShapeError(f"{name} has shape {tuple(t.shape)}", accepted=f"shape {want}")


def skew(v: Float[Tensor, "... 3"]) -> Float[Tensor, "... 3 3"]:
    """The cross-product matrix [v]x of each vector."""
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    return torch.stack(
        [
            torch.stack([zero, -z, y], -1),
            torch.stack([z, zero, -x], -1),
            torch.stack([-y, x, zero], -1),
        ],
        -2,
    )


def rodrigues(axis_angle: Float[Tensor, "... 3"]) -> Float[Tensor, "... 3 3"]:
    """Rotation matrices from axis-angle vectors (angle = norm, right-handed).

    R = I + a(θ) K + b(θ) K² with K = [v]x, a = sin θ / θ, b = (1 - cos θ) / θ²; a Taylor
    series is used near θ = 0, so the value and the gradient are exact at zero rotation.
    """
    _check_last_dims("axis_angle", axis_angle, (3,))
    theta_sq = (axis_angle * axis_angle).sum(-1)
    small = theta_sq < _SMALL_ANGLE_SQ
    safe_sq = torch.where(small, torch.ones_like(theta_sq), theta_sq)
    theta = safe_sq.sqrt()
    a = torch.where(small, 1.0 - theta_sq / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24.0, (1.0 - torch.cos(theta)) / safe_sq)
    k = skew(axis_angle)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(k)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def pose_to_rotations(pose: Float[Tensor, "B 72"], num_joints: int = 24) -> Float[Tensor, "B J 3 3"]:
    """Per-joint rotation matrices from a flat axis-angle pose vector."""
    if pose.ndim != 2 or pose.shape[1] != 3 * num_joints:
        raise ShapeError(
            f"pose has shape {tuple(pose.shape)}",
            accepted=f"B x {3 * num_joints} axis-angle values ({num_joints} joints x 3)",
        )
    return rodrigues(pose.reshape(pose.shape[0], num_joints, 3))


def homogeneous(rot: Float[Tensor, "... 3 3"], trans: Float[Tensor, "... 3"]) -> Float[Tensor, "... 4 4"]:
    """4x4 rigid transforms from rotations and translations."""
    top = torch.cat([rot, trans[..., None]], -1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


@dataclass(frozen=True)
class KinematicChain:
    """Result of :func:`kinematic_chain`.

    Attributes:
        joints: posed joint positions (before the global translation).
        global_transforms: joint frames in world space, ``G_j`` (rest joint frames are identity).
        transforms: skinning transforms ``A_j = G_j · T(-rest_joint_j)``: they map a rest-pose
            point rigidly attached to joint j to its posed position.
    """

    joints: Float[Tensor, "B J 3"]
    global_transforms: Float[Tensor, "B J 4 4"]
    transforms: Float[Tensor, "B J 4 4"]


def kinematic_chain(
    rotations: Float[Tensor, "B J 3 3"], rest_joints: Float[Tensor, "B J 3"], parents: Sequence[int]
) -> KinematicChain:
    """Compose local joint rotations along the tree (parents[j] < j, root's parent = -1)."""
    num_joints = rotations.shape[1]
    if rest_joints.shape[1] != num_joints or len(parents) != num_joints:
        raise ShapeError(
            f"rotations {tuple(rotations.shape)}, joints {tuple(rest_joints.shape)}, {len(parents)} parents",
            accepted="the same number of joints in all three",
        )
    rel = rest_joints.clone()
    parent_idx = [p for p in parents[1:]]
    rel[:, 1:] = rest_joints[:, 1:] - rest_joints[:, parent_idx]
    local = homogeneous(rotations, rel)
    chain = [local[:, 0]]
    for j in range(1, num_joints):
        chain.append(chain[parents[j]] @ local[:, j])
    glob = torch.stack(chain, 1)
    posed_joints = glob[..., :3, 3]
    rest_h = torch.cat([rest_joints, torch.zeros_like(rest_joints[..., :1])], -1)
    offset = (glob @ rest_h[..., None])[..., 0]
    skin = glob.clone()
    skin[..., :, 3] = skin[..., :, 3] - offset
    return KinematicChain(joints=posed_joints, global_transforms=glob, transforms=skin)


def blend_transforms(
    weights: Float[Tensor, "B N J"] | Float[Tensor, "N J"], transforms: Float[Tensor, "B J 4 4"]
) -> Float[Tensor, "B N 4 4"]:
    """Per-point transform Σ_j w_j A_j."""
    if weights.ndim == 2:
        weights = weights.unsqueeze(0).expand(transforms.shape[0], -1, -1)
    b, n, j = weights.shape
    return (weights @ transforms.reshape(b, j, 16)).reshape(b, n, 4, 4)


def apply_transforms(points: Float[Tensor, "B N 3"], per_point: Float[Tensor, "B N 4 4"]) -> Float[Tensor, "B N 3"]:
    """Apply one 4x4 transform per point."""
    return (per_point[..., :3, :3] @ points[..., None])[..., 0] + per_point[..., :3, 3]


def skin_points(
    points: Float[Tensor, "B N 3"],
    weights: Float[Tensor, "B N J"] | Float[Tensor, "N J"],
    transforms: Float[Tensor, "B J 4 4"],
) -> Float[Tensor, "B N 3"]:
    """LBS of points: q = Σ_j w_j A_j p."""
    _check_last_dims("points", points, (3,))
    return apply_transforms(points, blend_transforms(weights, transforms))


def relative_transforms(source: Float[Tensor, "B J 4 4"], target: Float[Tensor, "B J 4 4"]) -> Float[Tensor, "B J 4 4"]:
    """Transforms that take points skinned by ``source`` to points skinned by ``target``.

    FITE works relative to its canonical pose: a canonical point p moves to
    Σ w_j (A_j^target (A_j^canonical)^-1) p.
    """
    return target @ torch.linalg.inv(source)


@dataclass(frozen=True)
class LBSOutput:
    """Result of :func:`lbs`.

    Attributes:
        vertices: posed vertices, translation included.
        joints: posed joint positions, translation included.
        transforms: skinning transforms A_j of the rest pose to this pose, translation included.
        rotations: local joint rotations of the pose.
    """

    vertices: Float[Tensor, "B V 3"]
    joints: Float[Tensor, "B J 3"]
    transforms: Float[Tensor, "B J 4 4"]
    rotations: Float[Tensor, "B J 3 3"]


def lbs(
    pose: Float[Tensor, "B 72"],
    rest_vertices: Float[Tensor, "V 3"],
    rest_joints: Float[Tensor, "J 3"] | Float[Tensor, "B J 3"],
    weights: Float[Tensor, "V J"],
    parents: Sequence[int],
    transl: Float[Tensor, "B 3"] | None = None,
    pose_dirs: Float[Tensor, "V 3 P"] | None = None,
    shape_offsets: Float[Tensor, "B V 3"] | None = None,
) -> LBSOutput:
    """SMPL-style posing: optional shape offsets and pose blendshapes, then LBS, then translation.

    Args:
        pose: axis-angle pose, joint 0 = global orientation.
        rest_vertices: template vertices in the rest (T-)pose.
        rest_joints: rest joint positions (per batch when shape-dependent).
        weights: skinning weights, rows summing to one.
        parents: parent of each joint (-1 for the root).
        transl: translation added last.
        pose_dirs: pose blendshapes, P = 9 x (J - 1), driven by (R_j - I) of joints 1..J-1.
        shape_offsets: per-batch vertex offsets of the shape blendshapes (already summed).
    """
    num_joints = weights.shape[1]
    batch = pose.shape[0]
    rotations = pose_to_rotations(pose, num_joints)
    verts = rest_vertices.unsqueeze(0).expand(batch, -1, -1)
    if shape_offsets is not None:
        verts = verts + shape_offsets
    if pose_dirs is not None:
        eye = torch.eye(3, dtype=pose.dtype, device=pose.device)
        feature = (rotations[:, 1:] - eye).reshape(batch, -1)
        if pose_dirs.shape[-1] != feature.shape[1]:
            raise ShapeError(
                f"pose_dirs has shape {tuple(pose_dirs.shape)}",
                accepted=f"V x 3 x {feature.shape[1]} (9 values for each non-root joint)",
            )
        verts = verts + torch.einsum("vcp,bp->bvc", pose_dirs, feature)
    joints_b = rest_joints if rest_joints.ndim == 3 else rest_joints.unsqueeze(0).expand(batch, -1, -1)
    chain = kinematic_chain(rotations, joints_b, parents)
    transforms = chain.transforms
    posed_joints = chain.joints
    if transl is not None:
        if transl.shape != (batch, 3):
            raise ShapeError(f"transl has shape {tuple(transl.shape)}", accepted=f"{batch} x 3")
        transforms = transforms.clone()
        transforms[..., :3, 3] = transforms[..., :3, 3] + transl[:, None, :]
        posed_joints = posed_joints + transl[:, None, :]
    vertices = skin_points(verts, weights, transforms)
    return LBSOutput(vertices=vertices, joints=posed_joints, transforms=transforms, rotations=rotations)
