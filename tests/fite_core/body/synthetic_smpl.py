"""A tiny SMPL-like model made in the tests: a stick figure with SMPL's 24 joints."""

from __future__ import annotations

import numpy as np

from fite_core.body.joints import SMPL_PARENTS
from testkit.analytic_body import REST_JOINTS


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
