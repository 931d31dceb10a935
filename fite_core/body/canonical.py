"""The canonical pose of FITE: all zeros except the hips spread apart about z, and the body in it.

FITE does everything in this pose (not the T-pose) so that the space between the legs is
not ambiguous. With SMPL's axes, a positive rotation about +z of the left hip (pose[5]) and
a negative one of the right hip (pose[8]) move the feet outward.

:func:`pose_canonical` poses a body in it (:class:`CanonicalBody`), the one canonical body of the
library: the skinning solver, the baselines and the synthetic generator all use it.

Dimension legend: V body vertices, F body faces, J joints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float, Int

from fite_core.body.joints import JOINT_INDEX, POSE_DIM
from fite_core.body.model import BodyModel
from fite_core.errors import InvalidInputError, ShapeError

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


@dataclass(frozen=True, eq=False)
class CanonicalBody:
    """A body posed in a canonical pose (float64 LBS, so canonical <-> posed round trips are exact).

    Attributes:
        body: the minimal body (rest = T-pose).
        pose: the canonical pose (72 axis-angle values).
        vertices: body vertices in the canonical pose, metres.
        faces: body triangles.
        weights: the body's skinning weights per vertex (float64; rows sum to one).
        joints: joint positions in the canonical pose.
        transforms: skinning transforms A_j of the rest pose to the canonical pose.
    """

    body: BodyModel
    pose: Float[np.ndarray, " 72"]
    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    weights: Float[np.ndarray, "V J"]
    joints: Float[np.ndarray, "J 3"]
    transforms: Float[np.ndarray, "J 4 4"]

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self.body.joint_names)

    @property
    def num_joints(self) -> int:
        return int(self.weights.shape[1])

    def joint(self, name: str) -> Float[np.ndarray, " 3"]:
        """Canonical position of the named joint."""
        return self.joints[self._index(name)]

    def joint_mask(self, names: tuple[str, ...]) -> Float[np.ndarray, " J"]:
        """1 for the named joints, 0 elsewhere."""
        mask = np.zeros(self.num_joints)
        mask[[self._index(n) for n in names]] = 1.0
        return mask

    def _index(self, name: str) -> int:
        if name not in self.joint_names:
            raise InvalidInputError(f"body {self.body.name!r} has no joint {name!r}", ", ".join(self.joint_names))
        return self.joint_names.index(name)


def pose_canonical(
    body: BodyModel, pose: Float[np.ndarray, " 72"] | None = None, pose_blendshapes: bool = False
) -> CanonicalBody:
    """Pose ``body`` in ``pose`` (default: :func:`canonical_pose`) by float64 LBS.

    ``pose_blendshapes``: also apply the body's pose blendshapes, if it has any (FITE's reference
    poses the canonical body by LBS only, the default; the synthetic generator builds its garments
    on the body as :meth:`BodyModel.pose` shows it, with them).
    """
    p = np.asarray(canonical_pose() if pose is None else pose, dtype=np.float64)
    if p.shape != (3 * body.num_joints,):
        raise ShapeError(f"canonical pose has shape {p.shape}", f"({3 * body.num_joints},) axis-angle values")
    out = body.pose(torch.as_tensor(p), use_pose_blendshapes=pose_blendshapes, dtype=torch.float64)
    return CanonicalBody(
        body=body,
        pose=p,
        vertices=out.vertices[0].numpy(),
        faces=np.asarray(body.faces, np.int64),
        weights=np.asarray(body.weights, np.float64),
        joints=out.joints[0].numpy(),
        transforms=out.transforms[0].numpy(),
    )
