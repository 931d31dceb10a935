"""The starting fits of a scan, from the scan itself: facing, arms, translation.

- facing: the horizontal principal axis of the upper body is the body's left-right axis up to its
  sign; the candidates turn the body every 180 (or 90) degrees from it, the direction the feet point
  in tried first;
- arms: the span of the upper body along that axis against the body's shoulder width and arm length
  gives the arms' angle from the vertical (a T-pose spans the arm span, hanging arms the hips);
- legs: the canonical pose's hip spread; the other joints at zero;
- translation: the body's soles on the scan's lowest points, its horizontal middle on the scan's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float

from fite_core.body.canonical import canonical_pose
from fite_core.body.joints import JOINT_INDEX
from fite_core.body.model import BodyModel
from fite_core.register.frame import ScanShape, arm_angles, yaw_root
from fite_core.register.posing import BodySubset, pose_subset

DEFAULT_ARM_ANGLE = math.radians(15.0)  # arms along the body: slightly away from it


@dataclass(frozen=True)
class Start:
    """A starting fit: pose and translation, and the facing it was made for (radians about +Y)."""

    pose: Float[np.ndarray, " 72"]
    transl: Float[np.ndarray, " 3"]
    yaw: float


def scan_arm_angles(body: BodyModel, points: Float[np.ndarray, "N 3"], shape: ScanShape) -> tuple[float, float]:
    """The arms' angles from hanging down on the positive and negative side of the scan's lateral axis
    (:func:`~fite_core.register.frame.arm_angles`, the body's shoulders scaled to the scan's height)."""
    shoulder = body.joints[JOINT_INDEX["left_shoulder"]]
    half_width = abs(float(shoulder[0] - body.joints[JOINT_INDEX["spine3"]][0]))
    lowest = float(body.vertices[:, 1].min())
    scale = shape.height / max(body.height, 1e-6)
    shoulder_height = shape.bottom + (float(shoulder[1]) - lowest) * scale
    return arm_angles(points, shape, half_width * scale, shoulder_height, DEFAULT_ARM_ANGLE)


def start_pose(shape: ScanShape, yaw: float, left_angle: float, right_angle: float) -> Float[np.ndarray, " 72"]:
    """Canonical legs, the arms at their angles from hanging down, the root turned to ``yaw``."""
    pose = canonical_pose().astype(np.float64)
    pose[3 * JOINT_INDEX["left_shoulder"] + 2] = -(0.5 * math.pi - left_angle)
    pose[3 * JOINT_INDEX["right_shoulder"] + 2] = 0.5 * math.pi - right_angle
    pose[:3] = yaw_root(yaw)
    return pose


def place(sub: BodySubset, shape: ScanShape, pose: Float[np.ndarray, " 72"], betas: torch.Tensor | None) -> np.ndarray:
    """The translation putting the posed body's soles on the scan's bottom and its middle on the scan's."""
    with torch.no_grad():
        pts = pose_subset(sub, torch.as_tensor(pose[None], dtype=torch.float32), torch.zeros(1, 3), betas).points[0]
    p = pts.double().numpy()
    mid = 0.5 * (p.min(0) + p.max(0))
    return np.array([shape.centre[0] - mid[0], shape.bottom - p[:, 1].min(), shape.centre[2] - mid[2]])


def yaw_candidates(shape: ScanShape, count: int) -> list[float]:
    """Facings to try: the principal axis as left (or as right when the feet say so) first, then the
    opposite, then (``count`` 4) the two at right angles."""
    first = shape.lateral_yaw if shape.forward_hint >= 0 else shape.lateral_yaw + math.pi
    out = [first, first + math.pi, first + 0.5 * math.pi, first - 0.5 * math.pi][:count]
    return [math.atan2(math.sin(a), math.cos(a)) for a in out]


def starts(
    body: BodyModel,
    sub: BodySubset,
    points: Float[np.ndarray, "N 3"],
    shape: ScanShape,
    count: int,
    betas: torch.Tensor | None,
) -> list[Start]:
    """The starting fits of a scan, one per facing of :func:`yaw_candidates`; the body's left arm takes
    the angle of the scan's arm on the side its left faces."""
    positive, negative = scan_arm_angles(body, points, shape)
    out = []
    for yaw in yaw_candidates(shape, count):
        # the body's left points along (cos yaw, sin yaw): the positive side when within 90 degrees of the axis
        left_positive = math.cos(yaw - shape.lateral_yaw) >= 0
        left, right = (positive, negative) if left_positive else (negative, positive)
        pose = start_pose(shape, yaw, left, right)
        out.append(Start(pose, place(sub, shape, pose, betas), yaw))
    return out


def moved_start(
    sub: BodySubset, shape: ScanShape, pose: Float[np.ndarray, " 72"], betas: torch.Tensor | None
) -> Float[np.ndarray, " 3"]:
    """The translation of a previous frame's pose placed on this scan (as :func:`place`)."""
    return place(sub, shape, pose, betas)
