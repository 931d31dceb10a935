"""A human-sized test mesh and a posed-like attribute field, made without any body asset.

The mesh is the marching-cubes surface of a smooth union of capsules along a stick skeleton
with SMPL's 24 joints (pelvis at the origin, Y up, facing +Z, T-pose arms, hips spread), so it
has a real silhouette, self-occlusions and thin parts. The attribute is the LBS-posed position
of each vertex for a random pose (root orientation zero, no translation), with skinning weights
from the distance to the bones: what the stage-two caller passes as colour.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from skimage.measure import marching_cubes

from fite_core.body.joints import SMPL_PARENTS
from fite_core.body.lbs import lbs

# Rest joints (metres): a stick figure with SMPL's topology, hips spread as in the canonical pose.
JOINTS = np.array(
    [
        [0.0, 0.0, 0.0],
        [0.09, -0.09, 0.0],
        [-0.09, -0.09, 0.0],
        [0.0, 0.1, -0.01],
        [0.2, -0.5, 0.0],
        [-0.2, -0.5, 0.0],
        [0.0, 0.23, 0.0],
        [0.3, -0.9, -0.03],
        [-0.3, -0.9, -0.03],
        [0.0, 0.29, 0.01],
        [0.32, -0.96, 0.1],
        [-0.32, -0.96, 0.1],
        [0.0, 0.5, -0.01],
        [0.08, 0.42, 0.0],
        [-0.08, 0.42, 0.0],
        [0.0, 0.62, 0.03],
        [0.18, 0.43, -0.01],
        [-0.18, 0.43, -0.01],
        [0.45, 0.43, -0.02],
        [-0.45, 0.43, -0.02],
        [0.7, 0.43, -0.01],
        [-0.7, 0.43, -0.01],
        [0.78, 0.43, 0.0],
        [-0.78, 0.43, 0.0],
    ]
)
# Capsule radius of the bone ending at each joint (index = child joint).
RADII = np.array(
    [0.0, 0.09, 0.09, 0.13, 0.07, 0.07, 0.13, 0.05, 0.05, 0.13, 0.04, 0.04]
    + [0.06, 0.07, 0.07, 0.1, 0.06, 0.06, 0.045, 0.045, 0.035, 0.035, 0.03, 0.03]
)
SMOOTH_UNION = 0.03
WEIGHT_SHARPNESS = 0.004


@dataclass(frozen=True)
class HumanBlob:
    vertices: np.ndarray  # V x 3 float32
    faces: np.ndarray  # F x 3 int64
    weights: np.ndarray  # V x 24


def _bone_distances(points: np.ndarray) -> np.ndarray:
    """Distance of each point to each bone segment (parent joint -> joint j), N x 24 (col 0 = pelvis point)."""
    out = np.empty((points.shape[0], len(SMPL_PARENTS)))
    for j, p in enumerate(SMPL_PARENTS):
        a = JOINTS[max(p, 0)]
        b = JOINTS[j]
        ab = b - a
        t = np.clip(((points - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        out[:, j] = np.linalg.norm(points - (a + t[:, None] * ab), axis=1)
    return out


def make_human_blob(voxel: float = 0.02) -> HumanBlob:
    """The blob at voxel size ``voxel`` metres (0.02: ~9k faces; 0.01: ~40k faces)."""
    lo, hi = np.array([-0.9, -1.1, -0.25]), np.array([0.9, 0.8, 0.3])
    axes = [np.arange(lo[i], hi[i] + voxel, voxel) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    sdf = _bone_distances(grid)[:, 1:] - RADII[1:]
    # smooth minimum (log-sum-exp) of the capsule distances
    k = SMOOTH_UNION
    m = sdf.min(1)
    field = m - k * np.log(np.exp(-(sdf - m[:, None]) / k).sum(1))
    vol = field.reshape([len(a) for a in axes])
    verts, faces, _, _ = marching_cubes(vol, level=0.0, spacing=(voxel, voxel, voxel))
    verts = verts + lo
    d = _bone_distances(verts)[:, 1:]
    logits = -(d**2) / WEIGHT_SHARPNESS
    w = np.exp(logits - logits.max(1, keepdims=True))
    weights = np.zeros((verts.shape[0], len(SMPL_PARENTS)))
    # the weight of bone (parent -> j) goes to the parent joint, which rotates that bone
    for j in range(1, len(SMPL_PARENTS)):
        weights[:, SMPL_PARENTS[j]] += w[:, j - 1]
    weights /= weights.sum(1, keepdims=True)
    return HumanBlob(verts.astype(np.float32), faces.astype(np.int64), weights)


def posed_positions(blob: HumanBlob, num_poses: int, seed: int = 0, scale: float = 0.35) -> np.ndarray:
    """LBS-posed vertices (B x V x 3 float32) for random poses with zero root orientation."""
    rng = np.random.default_rng(seed)
    pose = scale * rng.standard_normal((num_poses, 72))
    pose[:, :3] = 0.0
    out = lbs(
        torch.tensor(pose),
        torch.tensor(blob.vertices, dtype=torch.float64),
        torch.tensor(JOINTS),
        torch.tensor(blob.weights),
        SMPL_PARENTS,
    )
    return out.vertices.numpy().astype(np.float32)
