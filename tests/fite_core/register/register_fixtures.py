"""Shared inputs of the registration tests: the stand-in body with a small synthetic shape space, and
scans made from it in known poses (built once per test session)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import torch

from fite_core.body import JOINT_INDEX, BodyModel
from fite_core.data.sampling import sample_surface
from fite_core.register.config import RegisterConfig, ScanPrepConfig
from fite_core.register.inputs import RegisterScan, prepare_scan
from fite_core.register.posing import vertex_normals
from tests.fite_core.synthetic.synth_fixtures import standin

NEAREST = 40  # vertices each joint's regressor row combines


def _regressor(vertices: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """Rows of NEAREST vertices each, affine weights (summing to one) reproducing each joint exactly."""
    reg = np.zeros((len(joints), len(vertices)))
    for j, p in enumerate(joints):
        idx = np.argsort(np.linalg.norm(vertices - p, axis=1))[:NEAREST]
        a = np.vstack([vertices[idx].T, np.ones(NEAREST)])  # 4 x K
        w = np.linalg.lstsq(a, np.append(p, 1.0), rcond=None)[0]
        reg[j, idx] = w
    return reg


@functools.cache
def shaped_standin() -> BodyModel:
    """The stand-in body with two shape components: a uniform scale and a vertical stretch about the
    pelvis (per unit beta: +100 %), joints regressed from the vertices."""
    base = standin()
    centre = base.joints[JOINT_INDEX["pelvis"]]
    rel = base.vertices - centre
    stretch = np.zeros_like(rel)
    stretch[:, 1] = rel[:, 1]
    dirs = np.stack([rel, stretch], 2)
    return dataclasses.replace(base, shape_dirs=dirs, joint_regressor=_regressor(base.vertices, base.joints), _cache={})


def known_pose() -> np.ndarray:
    """A mild pose away from the canonical one: turned, arms down, a knee and a hip bent."""
    pose = np.zeros(72)
    pose[1] = 0.5  # root turned about +Y
    pose[3 * JOINT_INDEX["left_shoulder"] + 2] = -0.9
    pose[3 * JOINT_INDEX["right_shoulder"] + 2] = 0.8
    pose[3 * JOINT_INDEX["left_knee"]] = 0.5
    pose[3 * JOINT_INDEX["right_hip"]] = -0.35
    pose[3 * JOINT_INDEX["spine2"]] = 0.1
    pose[3 * JOINT_INDEX["left_hip"] + 2] = 0.2
    pose[3 * JOINT_INDEX["right_hip"] + 2] = -0.2
    return pose


def posed_mesh(body: BodyModel, pose: np.ndarray, transl: np.ndarray, betas: np.ndarray | None) -> np.ndarray:
    b = None if betas is None else torch.as_tensor(np.asarray(betas)[None])
    with torch.no_grad():
        out = body.pose(torch.as_tensor(pose[None]), torch.as_tensor(transl[None]), betas=b, dtype=torch.float64)
    return out.vertices[0].numpy()


def clothed_scan(
    body: BodyModel,
    pose: np.ndarray,
    transl: np.ndarray,
    betas: np.ndarray | None = None,
    gap_m: float = 0.005,
    name: str = "scan",
    prep: ScanPrepConfig | None = None,
    seed: int = 0,
) -> RegisterScan:
    """The body posed, every vertex pushed ``gap_m`` out along its normal (tight clothing), sampled."""
    verts = posed_mesh(body, pose, transl, betas)
    verts = verts + gap_m * vertex_normals(verts, body.faces)
    prep = prep or small_config().prep
    samples = sample_surface(verts, body.faces, prep.points, seed=seed)
    return prepare_scan(name, samples.points, samples.normals, prep, vertices=verts, faces=body.faces, seed=seed)


def small_config() -> RegisterConfig:
    """The fast preset, a little smaller still."""
    base = RegisterConfig.preset_config("fast")
    return dataclasses.replace(
        base,
        prep=dataclasses.replace(base.prep, points=4000, fit_points=1200),
        optim=dataclasses.replace(base.optim, body_points=1200, rigid_steps=20, pose_steps=150, sequence_steps=60),
    )
