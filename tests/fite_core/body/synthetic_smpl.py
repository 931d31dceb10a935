"""A tiny SMPL-like model made in the tests: a stick figure with SMPL's 24 joints."""

from __future__ import annotations

import numpy as np

from fite_core.body.joints import SMPL_PARENTS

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
        [0.0, 0.28, 0.0],  # spine3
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


def make_smpl_arrays(num_verts_per_joint: int = 8, num_betas: int = 4, seed: int = 0) -> dict[str, np.ndarray]:
    """Arrays under the official SMPL keys (dense), with random but valid contents."""
    rng = np.random.default_rng(seed)
    nj = len(SMPL_PARENTS)
    verts = np.concatenate([j + 0.03 * rng.standard_normal((num_verts_per_joint, 3)) for j in REST_JOINTS])
    nv = verts.shape[0]
    owner = np.repeat(np.arange(nj), num_verts_per_joint)
    weights = np.zeros((nv, nj))
    weights[np.arange(nv), owner] = 0.8
    parent_of_owner = np.array([max(SMPL_PARENTS[o], 0) for o in owner])
    weights[np.arange(nv), parent_of_owner] += 0.2
    faces = np.stack([np.arange(nv - 2), np.arange(1, nv - 1), np.arange(2, nv)], 1)
    regressor = np.zeros((nj, nv))
    regressor[owner, np.arange(nv)] = 1.0 / num_verts_per_joint
    kintree = np.stack([np.array(SMPL_PARENTS, dtype=np.int64), np.arange(nj)])
    kintree[0, 0] = 2**32 - 1
    return {
        "v_template": verts,
        "f": faces.astype(np.uint32),
        "weights": weights,
        "J_regressor": regressor,
        "J": regressor @ verts,
        "kintree_table": kintree.astype(np.uint32),
        "shapedirs": 0.01 * rng.standard_normal((nv, 3, num_betas)),
        "posedirs": 0.001 * rng.standard_normal((nv, 3, 207)),
    }
