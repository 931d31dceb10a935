"""The body in FITE's canonical pose (hips spread), the frame every synthetic garment is built in.

Dimension legend: V body vertices, F body faces, J joints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float, Int

from fite_core.body import SMPL_JOINT_NAMES, BodyModel, canonical_pose
from fite_core.errors import InvalidInputError

# LBS runs in float64 so that canonical -> posed round trips are exact to ~1e-12 m.
POSE_DTYPE = torch.float64


@dataclass(frozen=True, eq=False)
class CanonicalBody:
    """A body posed in the canonical pose.

    Attributes:
        body: the minimal body (rest = T-pose).
        pose: the canonical pose (72 axis-angle values).
        vertices: body vertices in the canonical pose.
        faces: body triangles.
        joints: joint positions in the canonical pose.
        transforms: skinning transforms A_j of the rest pose to the canonical pose.
    """

    body: BodyModel
    pose: Float[np.ndarray, " 72"]
    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    joints: Float[np.ndarray, "J 3"]
    transforms: Float[np.ndarray, "J 4 4"]

    @property
    def weights(self) -> Float[np.ndarray, "V J"]:
        return self.body.weights

    def joint(self, name: str) -> Float[np.ndarray, " 3"]:
        """Canonical position of the named SMPL joint."""
        return self.joints[SMPL_JOINT_NAMES.index(name)]

    def joint_mask(self, names: tuple[str, ...]) -> Float[np.ndarray, " J"]:
        """1 for the named joints, 0 elsewhere."""
        mask = np.zeros(self.body.num_joints)
        mask[[SMPL_JOINT_NAMES.index(n) for n in names]] = 1.0
        return mask


def check_smpl_body(body: BodyModel) -> None:
    """The generator places garments by SMPL joint names: the body must have SMPL's 24 joints."""
    if tuple(body.joint_names) != SMPL_JOINT_NAMES:
        raise InvalidInputError(
            f"body {body.name!r} has joints {list(body.joint_names)[:4]}... ({body.num_joints})",
            "a body on the SMPL skeleton (24 joints in SMPL's order and names)",
        )


def pose_canonical(body: BodyModel, hip_angle_deg: float) -> CanonicalBody:
    """Pose ``body`` in the canonical pose (hips spread by ±hip_angle_deg)."""
    check_smpl_body(body)
    pose = canonical_pose(hip_angle_deg).astype(np.float64)
    out = body.pose(pose, dtype=POSE_DTYPE)
    return CanonicalBody(
        body=body,
        pose=pose,
        vertices=out.vertices[0].numpy(),
        faces=np.asarray(body.faces, np.int64),
        joints=out.joints[0].numpy(),
        transforms=out.transforms[0].numpy(),
    )
