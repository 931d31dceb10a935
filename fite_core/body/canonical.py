"""The canonical pose of FITE: all zeros except the hips spread apart about z.

FITE does everything in this pose (not the T-pose) so that the space between the legs is
not ambiguous. With SMPL's axes, a positive rotation about +z of the left hip (pose[5]) and
a negative one of the right hip (pose[8]) move the feet outward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from jaxtyping import Float

from fite_core.body.joints import JOINT_INDEX, POSE_DIM

DEFAULT_HIP_ANGLE_DEG = 15.0


@dataclass(frozen=True)
class CanonicalPoseConfig:
    """The canonical pose: hip spread in degrees (FITE's reference uses 15)."""

    hip_angle_deg: float = DEFAULT_HIP_ANGLE_DEG

    def pose(self) -> Float[np.ndarray, " 72"]:
        return canonical_pose(self.hip_angle_deg)


def canonical_pose(hip_angle_deg: float = DEFAULT_HIP_ANGLE_DEG) -> Float[np.ndarray, " 72"]:
    """The 72-value canonical pose with the hips spread by ``±hip_angle_deg`` about z."""
    pose = np.zeros(POSE_DIM, dtype=np.float32)
    angle = math.radians(hip_angle_deg)
    pose[3 * JOINT_INDEX["left_hip"] + 2] = angle
    pose[3 * JOINT_INDEX["right_hip"] + 2] = -angle
    return pose
