"""An analytic, smooth skinning field on an SMPL-like 24-joint skeleton, for the template tests and benchmarks.

Weights: softmax over joints of ``-d_j(p)² / τ`` with d_j the distance of p to the bone segment of
joint j (from the joint to its chosen child, or a short stub for end joints). Smooth, positive,
summing to one, defined everywhere: a stand-in for the diffused skinning field's ``query``.
The skeleton is given directly in canonical space (the canonical pose is its rest pose).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from fite_core.body.joints import JOINT_INDEX, SMPL_PARENTS
from fite_core.body.lbs import kinematic_chain, pose_to_rotations

# Rough SMPL-like rest joint positions (metres, Y up, left at +X).
REST_JOINTS = np.array(
    [
        [0.0, 0.0, 0.0],  # pelvis
        [0.08, -0.08, 0.0],  # left_hip
        [-0.08, -0.08, 0.0],
        [0.0, 0.1, 0.0],  # spine1
        [0.1, -0.45, 0.0],  # left_knee
        [-0.1, -0.45, 0.0],
        [0.0, 0.22, 0.0],  # spine2
        [0.1, -0.85, 0.0],  # left_ankle
        [-0.1, -0.85, 0.0],
        [0.0, 0.32, 0.0],  # spine3
        [0.1, -0.9, 0.12],  # left_foot
        [-0.1, -0.9, 0.12],
        [0.0, 0.5, 0.0],  # neck
        [0.08, 0.42, 0.0],  # left_collar
        [-0.08, 0.42, 0.0],
        [0.0, 0.6, 0.0],  # head
        [0.18, 0.42, 0.0],  # left_shoulder
        [-0.18, 0.42, 0.0],
        [0.45, 0.42, 0.0],  # left_elbow
        [-0.45, 0.42, 0.0],
        [0.7, 0.42, 0.0],  # left_wrist
        [-0.7, 0.42, 0.0],
        [0.78, 0.42, 0.0],  # left_hand
        [-0.78, 0.42, 0.0],
    ]
)
CANONICAL_JOINTS = torch.tensor(REST_JOINTS, dtype=torch.float32)
NUM_JOINTS = 24
TEMPERATURE = 0.01  # m²
_CHILD = {0: 3, 1: 4, 2: 5, 3: 6, 4: 7, 5: 8, 6: 9, 7: 10, 8: 11, 9: 12, 12: 15, 13: 16, 14: 17, 16: 18, 17: 19}
_CHILD.update({18: 20, 19: 21, 20: 22, 21: 23})
_STUB = {10: (0.0, 0.0, 0.08), 11: (0.0, 0.0, 0.08), 15: (0.0, 0.15, 0.0), 22: (0.08, 0, 0), 23: (-0.08, 0, 0)}


def _segments() -> tuple[Tensor, Tensor]:
    start = CANONICAL_JOINTS.clone()
    end = start.clone()
    for j in range(NUM_JOINTS):
        if j in _CHILD:
            end[j] = CANONICAL_JOINTS[_CHILD[j]]
        else:
            end[j] = start[j] + torch.tensor(_STUB[j])
    return start, end


SEG_START, SEG_END = _segments()


def segment_distance_sq(points: Tensor) -> Tensor:
    """Squared distance of points (..., 3) to each bone segment -> (..., J)."""
    a = SEG_START.to(points)
    ab = SEG_END.to(points) - a
    ap = points[..., None, :] - a
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1)).clamp(0.0, 1.0)
    return (ap - t[..., None] * ab).pow(2).sum(-1)


def analytic_weights(points: Tensor) -> Tensor:
    """The analytic field: softmax of -d² / τ over the joints, (..., 3) -> (..., 24)."""
    return torch.softmax(-segment_distance_sq(points) / TEMPERATURE, -1)


def analytic_transforms(pose: Tensor) -> Tensor:
    """Canonical-to-posed joint transforms (B, 24, 4, 4) of poses (B, 72), no translation."""
    rot = pose_to_rotations(pose)
    joints = CANONICAL_JOINTS.to(pose).expand(pose.shape[0], -1, -1)
    return kinematic_chain(rot, joints, SMPL_PARENTS).transforms


def arm_down_pose(angle: float = -1.35) -> Tensor:
    """A (1, 72) pose with the left arm lowered about z so the left forearm hangs beside the hip."""
    pose = torch.zeros(1, 72)
    pose[0, 3 * JOINT_INDEX["left_shoulder"] + 2] = angle
    return pose


def random_pose(batch: int, std: float = 0.3, seed: int = 0) -> Tensor:
    """Random poses, root included."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 72, generator=g) * std


def points_near_bones(count: int, bones: list[int], spread: float = 0.04, seed: int = 0) -> Tensor:
    """Canonical points around the segments of ``bones`` (count, 3)."""
    g = torch.Generator().manual_seed(seed)
    b = torch.tensor(bones)[torch.randint(len(bones), (count,), generator=g)]
    t = torch.rand(count, 1, generator=g)
    base = SEG_START[b] + t * (SEG_END[b] - SEG_START[b])
    return base + spread * torch.randn(count, 3, generator=g)
