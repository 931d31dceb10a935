"""The body posed at a subset of its vertices, with normals: what each registration step needs.

Dimension legend: V body vertices, K chosen vertices, J joints, S shape coefficients.

Posing K of V vertices costs K/V of posing the whole body, since LBS treats vertices one by one;
the joints still come from every vertex (the regressor of the shaped body). Normals are the rest
normals turned by each vertex's blended rotation (renormalised). :func:`pose_subset_reference`
poses the whole body with :meth:`BodyModel.pose` and picks the subset (the tests compare them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from fite_core.body.lbs import blend_transforms, kinematic_chain, pose_to_rotations
from fite_core.body.model import BodyModel
from fite_core.errors import InvalidInputError


def vertex_normals(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> Float[np.ndarray, "V 3"]:
    """Area-weighted vertex normals of a mesh (unit length)."""
    v = np.asarray(vertices, np.float64)
    tri = v[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.zeros_like(v)
    for c in range(3):
        np.add.at(out, faces[:, c], face_n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def vertex_areas(vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"]) -> Float[np.ndarray, " V"]:
    """A third of the area of each vertex's faces."""
    tri = np.asarray(vertices, np.float64)[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    out = np.zeros(len(vertices))
    for c in range(3):
        np.add.at(out, faces[:, c], area / 3.0)
    return out


def spread_subset(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], count: int, seed: int = 0
) -> Int[np.ndarray, " K"]:
    """``count`` vertex indices spread evenly over the body's surface: a seeded choice with probability
    proportional to each vertex's area (a finely meshed face or hand gets no more points than its
    area); all vertices when there are no more."""
    n = len(vertices)
    if count >= n:
        return np.arange(n)
    area = vertex_areas(vertices, faces)
    prob = np.maximum(area, 1e-12)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=count, replace=False, p=prob / prob.sum()))


@dataclass(frozen=True, eq=False)
class BodySubset:
    """The tensors of a body restricted to chosen vertices (built once per fit).

    Attributes:
        index: the chosen vertices.
        rest: their rest positions.
        rest_normals: their rest normals.
        weights: their skinning weights.
        shape_dirs: their shape blendshapes (``None``: the body has no shape space or it is not fitted).
        joint_shape_dirs: the joints' shape blendshapes, the joint regressor applied to every vertex's
            (``None``: the joints do not follow the shape): the rest joints of ``betas`` are
            ``joints + joint_shape_dirs @ betas``, as :meth:`BodyModel.pose` regresses them from the
            shape offsets, without touching every vertex at each step.
        joints: the rest joints.
        parents: the parent table.
    """

    index: Int[Tensor, " K"]
    rest: Float[Tensor, "K 3"]
    rest_normals: Float[Tensor, "K 3"]
    weights: Float[Tensor, "K J"]
    shape_dirs: Float[Tensor, "K 3 S"] | None
    joint_shape_dirs: Float[Tensor, "J 3 S"] | None
    joints: Float[Tensor, "J 3"]
    parents: tuple[int, ...]

    @property
    def num_betas(self) -> int:
        return 0 if self.shape_dirs is None else int(self.shape_dirs.shape[2])


def body_subset(
    body: BodyModel,
    index: Int[np.ndarray, " K"],
    num_betas: int = 0,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
) -> BodySubset:
    """The tensors of ``body`` at ``index`` with its first ``num_betas`` shape components (0: none)."""
    if num_betas and body.shape_dirs is None:
        raise InvalidInputError(f"{num_betas} betas asked of body {body.name!r}", "0 betas: it has no shape space")
    normals = vertex_normals(body.vertices, body.faces)

    def t(a: np.ndarray) -> Tensor:
        return torch.as_tensor(np.asarray(a, np.float64), dtype=dtype, device=device)

    idx = np.asarray(index, np.int64)
    dirs = None if not num_betas or body.shape_dirs is None else np.asarray(body.shape_dirs)[..., :num_betas]
    return BodySubset(
        index=torch.as_tensor(idx, device=device),
        rest=t(body.vertices[idx]),
        rest_normals=t(normals[idx]),
        weights=t(body.weights[idx]),
        shape_dirs=None if dirs is None else t(dirs[idx]),
        joint_shape_dirs=(
            None
            if body.joint_regressor is None or dirs is None
            else t(np.einsum("jv,vcs->jcs", np.asarray(body.joint_regressor, np.float64), dirs))
        ),
        joints=t(body.joints),
        parents=tuple(int(p) for p in body.parents),
    )


@dataclass(frozen=True, eq=False)
class PosedSubset:
    """The chosen vertices posed.

    Attributes:
        points: posed positions, translation included.
        normals: posed unit normals.
        joints: posed joints, translation included.
    """

    points: Float[Tensor, "P K 3"]
    normals: Float[Tensor, "P K 3"]
    joints: Float[Tensor, "P J 3"]


def shaped_joints(sub: BodySubset, betas: Float[Tensor, " S"] | None) -> Float[Tensor, "J 3"]:
    """Rest joints of the shape ``betas`` (the regressor on the shape offsets, when the body has one)."""
    if betas is None or sub.joint_shape_dirs is None:
        return sub.joints
    return sub.joints + torch.einsum("jcs,s->jc", sub.joint_shape_dirs, betas)


def pose_subset(
    sub: BodySubset,
    pose: Float[Tensor, "P 72"],
    transl: Float[Tensor, "P 3"],
    betas: Float[Tensor, " S"] | None = None,
) -> PosedSubset:
    """LBS of the chosen vertices (shape offsets of ``betas`` first), normals turned with them."""
    rest = sub.rest
    if betas is not None and sub.shape_dirs is not None:
        rest = rest + torch.einsum("kcs,s->kc", sub.shape_dirs, betas)
    joints = shaped_joints(sub, betas)
    batch = pose.shape[0]
    rotations = pose_to_rotations(pose, len(sub.parents))
    chain = kinematic_chain(rotations, joints.unsqueeze(0).expand(batch, -1, -1), sub.parents)
    blended = blend_transforms(sub.weights, chain.transforms)
    rot = blended[..., :3, :3]
    points = (rot @ rest[None, :, :, None])[..., 0] + blended[..., :3, 3] + transl[:, None, :]
    normals = (rot @ sub.rest_normals[None, :, :, None])[..., 0]
    normals = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return PosedSubset(points=points, normals=normals, joints=chain.joints + transl[:, None, :])


def pose_subset_reference(
    body: BodyModel,
    index: Int[np.ndarray, " K"],
    pose: Float[Tensor, "P 72"],
    transl: Float[Tensor, "P 3"],
    betas: Float[Tensor, " S"] | None = None,
) -> tuple[Float[Tensor, "P K 3"], Float[Tensor, "P J 3"]]:
    """The whole body posed by :meth:`BodyModel.pose` (no pose blendshapes), at ``index``; and its joints."""
    b = None if betas is None else betas[None].expand(pose.shape[0], -1)
    out = body.pose(pose, transl, betas=b, use_pose_blendshapes=False, dtype=pose.dtype)
    return out.vertices[:, torch.as_tensor(np.asarray(index))], out.joints
