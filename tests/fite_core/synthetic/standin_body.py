"""A small stand-in body made in the tests: a capsule humanoid on SMPL's 24 joints (T-pose, Y up,
facing +Z, left at +X, metres), meshed by marching cubes, weights from the nearest bones."""

from __future__ import annotations

import numpy as np

from fite_core.body import SMPL_JOINT_NAMES, SMPL_PARENTS, BodyModel
from fite_core.synthetic.extract import extract_closed_mesh
from fite_core.synthetic.sdf import Grid, capsule_sdf, round_cone_sdf, smooth_union

J = {n: i for i, n in enumerate(SMPL_JOINT_NAMES)}
_MID = {
    "pelvis": (0.0, 0.0, 0.0),
    "spine1": (0.0, 0.1, -0.01),
    "spine2": (0.0, 0.22, -0.01),
    "spine3": (0.0, 0.3, 0.0),
    "neck": (0.0, 0.5, -0.01),
    "head": (0.0, 0.58, 0.02),
}
_SIDE = {  # left side; the right side mirrors x
    "hip": (0.09, -0.07, 0.0),
    "knee": (0.1, -0.48, 0.01),
    "ankle": (0.1, -0.88, -0.02),
    "foot": (0.1, -0.93, 0.1),
    "collar": (0.07, 0.42, -0.01),
    "shoulder": (0.18, 0.44, -0.01),
    "elbow": (0.44, 0.44, -0.02),
    "wrist": (0.68, 0.44, -0.02),
    "hand": (0.76, 0.44, -0.02),
}


def rest_joints() -> np.ndarray:
    joints = np.zeros((24, 3))
    for name, p in _MID.items():
        joints[J[name]] = p
    for name, p in _SIDE.items():
        joints[J[f"left_{name}"]] = p
        joints[J[f"right_{name}"]] = (-p[0], p[1], p[2])
    return joints


def _limbs(j: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
    limbs = []
    for s in ("left", "right"):
        limbs += [
            (j[J[f"{s}_hip"]], j[J[f"{s}_knee"]], 0.075, 0.05),
            (j[J[f"{s}_knee"]], j[J[f"{s}_ankle"]], 0.05, 0.035),
            (j[J[f"{s}_ankle"]], j[J[f"{s}_foot"]] + (0.0, 0.0, 0.05), 0.035, 0.028),
            (j[J[f"{s}_collar"]], j[J[f"{s}_shoulder"]], 0.05, 0.048),
            (j[J[f"{s}_shoulder"]], j[J[f"{s}_elbow"]], 0.045, 0.038),
            (j[J[f"{s}_elbow"]], j[J[f"{s}_wrist"]], 0.038, 0.03),
            (
                j[J[f"{s}_wrist"]],
                j[J[f"{s}_hand"]] + np.array([0.06, 0.0, 0.0]) * np.sign(j[J[f"{s}_hand"]][0]),
                0.03,
                0.022,
            ),
        ]
    return limbs


def _field(points: np.ndarray, j: np.ndarray) -> np.ndarray:
    d = np.full(points.shape[0], np.inf)
    for x in (-0.06, 0.06):
        d = smooth_union(d, capsule_sdf(points, np.array([x, -0.02, 0.0]), np.array([x, 0.38, 0.0]), 0.1), 0.03)
    d = smooth_union(d, capsule_sdf(points, j[J["neck"]], j[J["head"]], 0.05), 0.02)
    d = smooth_union(d, np.linalg.norm(points - (0.0, 0.66, 0.01), axis=1) - 0.1, 0.03)
    for a, b, ra, rb in _limbs(j):
        d = smooth_union(d, round_cone_sdf(points, a, b, ra, rb), 0.03)
    return d


def _bones(j: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(owner joint, start, end): each parent->child segment is owned by the parent; leaves get
    a short extension of their own."""
    bones = [(SMPL_PARENTS[c], j[SMPL_PARENTS[c]], j[c]) for c in range(1, 24)]
    bones.append((J["head"], j[J["head"]], j[J["head"]] + (0.0, 0.18, 0.0)))
    for s, sx in (("left", 1.0), ("right", -1.0)):
        bones.append((J[f"{s}_hand"], j[J[f"{s}_hand"]], j[J[f"{s}_hand"]] + (0.08 * sx, 0.0, 0.0)))
        bones.append((J[f"{s}_foot"], j[J[f"{s}_foot"]], j[J[f"{s}_foot"]] + (0.0, 0.0, 0.06)))
    return bones


def nearest_bone_weights(vertices: np.ndarray, j: np.ndarray, softness: float = 0.015) -> np.ndarray:
    bones = _bones(j)
    dist = np.stack([capsule_sdf(vertices, a, b, 0.0) for _, a, b in bones], 1)
    score = np.exp(-(dist - dist.min(1, keepdims=True)) / softness)
    w = np.zeros((vertices.shape[0], 24))
    for k, (owner, _, _) in enumerate(bones):
        w[:, owner] += score[:, k]
    return w / w.sum(1, keepdims=True)


def make_standin_body(resolution: int = 72) -> BodyModel:
    """The capsule humanoid (about 1.7 m tall) as a :class:`BodyModel`."""
    j = rest_joints()
    grid = Grid.around(np.array([-0.9, -1.0, -0.15]), np.array([0.9, 0.8, 0.2]), resolution)
    values = _field(grid.points(), j).reshape(grid.shape)
    mesh = extract_closed_mesh(values, grid, "stand-in body")
    return BodyModel(
        vertices=mesh.vertices,
        faces=mesh.faces,
        weights=nearest_bone_weights(mesh.vertices, j),
        joints=j,
        parents=np.array(SMPL_PARENTS),
        name="standin",
    )
