"""Posing helpers of stage two: skeleton transforms canonical -> pose and position maps of poses.

FITE works relative to its canonical pose (hips ±15°): a canonical template point p moves to
``Σ_j w_j A_j^pose (A_j^canonical)^-1 p`` (:func:`fite_core.body.lbs.relative_transforms`). The
avatar's output uses the *full* pose (root orientation included) with the translation added at
the end; the position maps use the pose with its root orientation removed (first 3 values zeroed)
and no translation, rendered from the canonical template mesh and cached per pose.

Only the skeleton (rest joints and parents) is needed, so an avatar file carries it and animates
without the body model.

Dimension legend: B poses, J joints, V template mesh vertices, N template points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Float, Int
from torch import Tensor

from fite_core.avatar.render import PositionMaps, PosMapCache, RenderConfig, RenderMesh
from fite_core.body.lbs import blend_transforms, kinematic_chain, pose_to_rotations, relative_transforms, skin_points
from fite_core.body.model import BodyModel
from fite_core.errors import InvalidInputError, ShapeError

POSE_DIM = 72
ROOT_DIMS = 3
NORMAL_EPS = 1e-8


@dataclass(frozen=True, eq=False)
class Skeleton:
    """Rest joints and parents of the body, plus FITE's canonical pose.

    Attributes:
        joints: rest joint positions, metres.
        parents: parent of each joint (-1 for the root).
        canonical_pose: the 72 values of the canonical pose the template lives in.
    """

    joints: Float[np.ndarray, "J 3"]
    parents: Int[np.ndarray, " J"]
    canonical_pose: Float[np.ndarray, " 72"]

    @classmethod
    def from_body(cls, body: BodyModel, canonical_pose: np.ndarray) -> Skeleton:
        return cls(
            joints=np.asarray(body.joints, dtype=np.float64),
            parents=np.asarray(body.parents, dtype=np.int64),
            canonical_pose=np.asarray(canonical_pose, dtype=np.float64),
        )

    @property
    def num_joints(self) -> int:
        return int(self.joints.shape[0])

    def to_dict(self) -> dict[str, Tensor]:
        return {
            "joints": torch.as_tensor(self.joints, dtype=torch.float64),
            "parents": torch.as_tensor(self.parents, dtype=torch.int64),
            "canonical_pose": torch.as_tensor(self.canonical_pose, dtype=torch.float64),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Tensor]) -> Skeleton:
        return cls(d["joints"].numpy(), d["parents"].numpy(), d["canonical_pose"].numpy())


def check_motion(poses: object, transl: object | None) -> tuple[Float[np.ndarray, "T 72"], Float[np.ndarray, "T 3"]]:
    """Poses T x 72 and translations T x 3 (zeros when ``None``) as float64; finite, same length."""
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim == 1:
        p = p[None]
    if p.ndim != 2 or p.shape[1] != POSE_DIM or p.shape[0] < 1:
        raise ShapeError(f"poses have shape {p.shape}", f"T x {POSE_DIM} axis-angle values (T >= 1)")
    t = np.zeros((p.shape[0], 3)) if transl is None else np.asarray(transl, dtype=np.float64).reshape(-1, 3)
    if t.shape != (p.shape[0], 3):
        raise ShapeError(f"{t.shape[0]} translations for {p.shape[0]} poses", "one translation (3 values) per pose")
    if not (np.isfinite(p).all() and np.isfinite(t).all()):
        raise InvalidInputError("poses or translations contain NaN or Inf", "finite values")
    return p, t


def skinning_transforms(skeleton: Skeleton, poses: Float[Tensor, "B 72"]) -> Float[Tensor, "B J 4 4"]:
    """A_j of each pose (rest -> pose), no translation."""
    j = skeleton.num_joints
    rot = pose_to_rotations(poses, j)
    joints = torch.as_tensor(skeleton.joints, dtype=poses.dtype, device=poses.device)
    return kinematic_chain(rot, joints.expand(poses.shape[0], -1, -1), skeleton.parents.tolist()).transforms


def canonical_transforms(skeleton: Skeleton, poses: Float[Tensor, "B 72"]) -> Float[Tensor, "B J 4 4"]:
    """Relative transforms canonical -> pose (root orientation included, no translation)."""
    canon = torch.as_tensor(skeleton.canonical_pose, dtype=poses.dtype, device=poses.device)[None]
    source = skinning_transforms(skeleton, canon).expand(poses.shape[0], -1, -1, -1)
    return relative_transforms(source, skinning_transforms(skeleton, poses))


def without_root(poses: Float[np.ndarray, "B 72"]) -> Float[np.ndarray, "B 72"]:
    """The poses with the root orientation (first 3 values) zeroed."""
    out = np.array(poses, dtype=np.float64, copy=True)
    out[:, :ROOT_DIMS] = 0.0
    return out


def pose_template(
    points: Float[Tensor, "N 3"], weights: Float[Tensor, "N J"], transforms: Float[Tensor, "B J 4 4"]
) -> Float[Tensor, "B N 3"]:
    """LBS of canonical points."""
    return skin_points(points.expand(transforms.shape[0], -1, -1), weights, transforms)


def pose_normals(
    normals: Float[Tensor, "N 3"], weights: Float[Tensor, "N J"], transforms: Float[Tensor, "B J 4 4"]
) -> Float[Tensor, "B N 3"]:
    """Normals rotated by the blended rotation, normalised."""
    rot = blend_transforms(weights, transforms)[..., :3, :3]
    return F.normalize((rot @ normals[None, :, :, None])[..., 0], dim=-1, eps=NORMAL_EPS)


def position_maps(
    mesh: RenderMesh,
    vertex_weights: Float[np.ndarray, "V J"],
    skeleton: Skeleton,
    poses: Float[np.ndarray, "B 72"],
    config: RenderConfig,
    cache: PosMapCache | None = None,
) -> PositionMaps:
    """Position maps of ``poses`` (root orientation removed, no translation), via ``cache``.

    LBS of the mesh runs only for the poses the cache misses.
    """
    cache = cache if cache is not None else PosMapCache()
    local = without_root(np.asarray(poses, dtype=np.float64).reshape(-1, POSE_DIM))
    verts = torch.as_tensor(mesh.vertices, dtype=torch.float32)
    weights = torch.as_tensor(vertex_weights, dtype=torch.float32)

    def posed(indices: list[int]) -> Tensor:
        with torch.no_grad():
            tf = canonical_transforms(skeleton, torch.as_tensor(local[indices], dtype=torch.float32))
            return pose_template(verts, weights, tf)

    return cache.render(mesh, posed, config, poses=[p.astype(np.float32) for p in local])
