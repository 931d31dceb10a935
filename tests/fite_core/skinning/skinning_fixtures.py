"""A small synthetic humanoid for the skinning tests: capsules on SMPL's 24-joint skeleton.

The surface is the marching-cubes level set of a union of capsules (watertight, left/right
symmetric); the weights are smooth made-up functions of the distance to each joint's bone.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from fite_core.body.joints import SMPL_PARENTS
from fite_core.body.model import BodyModel

# Rest joints (metres, Y up, left at +X), a T-pose about 1.5 m tall.
JOINTS = np.array(
    [
        [0.0, 0.0, 0.0],  # pelvis
        [0.09, -0.08, 0.0],  # left_hip
        [-0.09, -0.08, 0.0],
        [0.0, 0.12, 0.0],  # spine1
        [0.1, -0.45, 0.0],  # left_knee
        [-0.1, -0.45, 0.0],
        [0.0, 0.24, 0.0],  # spine2
        [0.1, -0.82, 0.0],  # left_ankle
        [-0.1, -0.82, 0.0],
        [0.0, 0.34, 0.0],  # spine3
        [0.1, -0.88, 0.1],  # left_foot
        [-0.1, -0.88, 0.1],
        [0.0, 0.5, 0.0],  # neck
        [0.07, 0.44, 0.0],  # left_collar
        [-0.07, 0.44, 0.0],
        [0.0, 0.6, 0.0],  # head
        [0.17, 0.44, 0.0],  # left_shoulder
        [-0.17, 0.44, 0.0],
        [0.42, 0.44, 0.0],  # left_elbow
        [-0.42, 0.44, 0.0],
        [0.64, 0.44, 0.0],  # left_wrist
        [-0.64, 0.44, 0.0],
        [0.72, 0.44, 0.0],  # left_hand
        [-0.72, 0.44, 0.0],
    ]
)
# Capsule radius per joint's bone.
RADII = np.array(
    [0.11, 0.075, 0.075, 0.11, 0.055, 0.055, 0.11, 0.045, 0.045, 0.1, 0.04, 0.04]
    + [0.05, 0.05, 0.05, 0.09, 0.045, 0.045, 0.04, 0.04, 0.035, 0.035, 0.03, 0.03]
)
BONE_TIP = 0.06  # leaf bones point this far along their parent bone
WEIGHT_SIGMA = 0.04
WEIGHT_FLOOR = 1e-3


def bones() -> tuple[np.ndarray, np.ndarray]:
    """Start and end of each joint's bone (to the mean of its children; leaves continue the parent bone)."""
    nj = len(SMPL_PARENTS)
    start, end = JOINTS.copy(), np.empty_like(JOINTS)
    for j in range(nj):
        kids = [k for k in range(nj) if SMPL_PARENTS[k] == j]
        if kids:
            end[j] = JOINTS[kids].mean(0)
        else:
            d = JOINTS[j] - JOINTS[SMPL_PARENTS[j]]
            end[j] = JOINTS[j] + BONE_TIP * d / np.linalg.norm(d)
    return start, end


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def bone_distances(points: np.ndarray) -> np.ndarray:
    start, end = bones()
    return np.stack([segment_distance(points, start[j], end[j]) for j in range(len(SMPL_PARENTS))], axis=1)


def smooth_weights(points: np.ndarray) -> np.ndarray:
    d = bone_distances(points)
    w = np.exp(-((d - d.min(1, keepdims=True)) ** 2) / (2 * WEIGHT_SIGMA**2))
    w /= w.sum(1, keepdims=True)
    w[w < WEIGHT_FLOOR] = 0.0
    return w / w.sum(1, keepdims=True)


@lru_cache(maxsize=4)
def _mesh(spacing: float) -> tuple[np.ndarray, np.ndarray]:
    from skimage.measure import marching_cubes

    lo, hi = JOINTS.min(0) - 0.15, JOINTS.max(0) + 0.15
    half = np.maximum(np.abs(lo[0]), np.abs(hi[0]))
    lo[0], hi[0] = -half, half  # symmetric about x = 0
    counts = np.ceil((hi - lo) / spacing).astype(int) + 1
    axes = [lo[a] + spacing * np.arange(counts[a]) for a in range(3)]
    axes[0] = spacing * (np.arange(counts[0]) - (counts[0] - 1) / 2)
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    sdf = (bone_distances(grid) - RADII[None, :]).min(1).reshape(*counts)
    import trimesh

    verts, faces, _, _ = marching_cubes(sdf, 0.0, spacing=(spacing,) * 3)
    verts = verts + np.array([axes[0][0], axes[1][0], axes[2][0]])
    tm = trimesh.Trimesh(verts, faces, process=True)  # merge duplicates
    tm.update_faces(tm.nondegenerate_faces())
    tm.remove_unreferenced_vertices()
    return np.asarray(tm.vertices, dtype=np.float64), np.asarray(tm.faces, dtype=np.int64)


def make_body(spacing: float = 0.03, name: str = "synthetic") -> BodyModel:
    """The synthetic humanoid as a :class:`BodyModel` (watertight, symmetric, 24 joints)."""
    verts, faces = _mesh(spacing)
    return BodyModel(
        vertices=verts.copy(),
        faces=faces.copy(),
        weights=smooth_weights(verts),
        joints=JOINTS.copy(),
        parents=np.array(SMPL_PARENTS),
        name=name,
    )
