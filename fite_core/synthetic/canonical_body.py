"""The body in FITE's canonical pose (hips spread), the frame every synthetic garment is built in.

The canonical body itself is :class:`fite_core.body.canonical.CanonicalBody` (re-exported here for
the generator's modules); this module adds the SMPL-skeleton check the generator needs.
"""

from __future__ import annotations

import torch

from fite_core.body import SMPL_JOINT_NAMES, BodyModel, canonical_pose
from fite_core.body.canonical import CanonicalBody, pose_canonical
from fite_core.errors import InvalidInputError

# LBS runs in float64 so that canonical -> posed round trips are exact to ~1e-12 m.
POSE_DTYPE = torch.float64


def check_smpl_body(body: BodyModel) -> None:
    """The generator places garments by SMPL joint names: the body must have SMPL's 24 joints."""
    if tuple(body.joint_names) != SMPL_JOINT_NAMES:
        raise InvalidInputError(
            f"body {body.name!r} has joints {list(body.joint_names)[:4]}... ({body.num_joints})",
            "a body on the SMPL skeleton (24 joints in SMPL's order and names)",
        )


def synthetic_canonical(body: BodyModel, hip_angle_deg: float) -> CanonicalBody:
    """``body`` (on the SMPL skeleton) in the canonical pose with the hips spread by ±hip_angle_deg,
    posed as :meth:`BodyModel.pose` shows it (pose blendshapes included)."""
    check_smpl_body(body)
    return pose_canonical(body, canonical_pose(hip_angle_deg), pose_blendshapes=True)


__all__ = ["POSE_DTYPE", "CanonicalBody", "check_smpl_body", "synthetic_canonical"]
