"""A scan's points in the body's frame (Y up, metres), its floor, and what its shape says about the pose.

Dimension legend: N points.

The user names the scan's up axis and units (``--up z --units mm``); the points are turned into
SMPL's frame with :data:`fite_core.data.axes.Z_UP_TO_Y_UP`, the same rotation the project's Z-up
motions go through, and scaled to metres. A fit found in that frame is the fit of the scan as the
project reads it after the same conversion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from jaxtyping import Bool, Float

from fite_core.data.axes import Z_UP_TO_Y_UP
from fite_core.errors import InvalidInputError

ScanUp = Literal["y", "z"]
ScanUnits = Literal["m", "cm", "mm"]
UP_CHOICES: tuple[str, ...] = ("y", "z")
UNIT_SCALE: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}
UP = np.array([0.0, 1.0, 0.0])
FLOOR_NORMAL_COS = 0.9  # normals within ~25 degrees of up count as a floor's
FLOOR_BAND_M = 0.03  # floor candidates lie this close above the lowest points
FLOOR_MIN_FRACTION = 0.02  # a floor holds at least this share of the points
UPPER_BAND = (0.55, 0.85)  # heights (fractions of the scan's) where the arms' span is read
ARM_CLEARANCE_M = 0.12  # arm points lie this far beyond the shoulders' half width
HIPS_FRACTION = 0.45  # arm points lie above this fraction of the height
MIN_ARM_POINTS = 20


def frame_rotation(up: str) -> Float[np.ndarray, "3 3"]:
    """The rotation taking the scan's axes to Y-up (identity for ``"y"``)."""
    if up not in UP_CHOICES:
        raise InvalidInputError(f"up axis {up!r}", "y (the scan is Y-up, SMPL's convention) or z")
    return np.eye(3) if up == "y" else Z_UP_TO_Y_UP


def unit_scale(units: str) -> float:
    """Metres per scan unit."""
    if units not in UNIT_SCALE:
        raise InvalidInputError(f"units {units!r}", f"one of {', '.join(UNIT_SCALE)}")
    return UNIT_SCALE[units]


def to_body_frame(points: Float[np.ndarray, "N 3"], up: str = "y", units: str = "m") -> Float[np.ndarray, "N 3"]:
    """Scan points in Y-up metres."""
    return np.asarray(points, np.float64) @ frame_rotation(up).T * unit_scale(units)


def rotate_normals(normals: Float[np.ndarray, "N 3"], up: str = "y") -> Float[np.ndarray, "N 3"]:
    """Normals in the Y-up frame (units do not change directions)."""
    return np.asarray(normals, np.float64) @ frame_rotation(up).T


def floor_mask(
    points: Float[np.ndarray, "N 3"], normals: Float[np.ndarray, "N 3"], tolerance_m: float
) -> Bool[np.ndarray, " N"]:
    """Points of a floor plane under the person: a band of upward-facing points at the bottom of the
    scan holding at least :data:`FLOOR_MIN_FRACTION` of the points, and everything up to
    ``tolerance_m`` above its median height. All ``False`` when there is no such floor (a person's soles
    face down, the tops of the feet lie higher)."""
    heights = points[:, 1]
    low = float(np.percentile(heights, 0.5))
    candidates = (normals[:, 1] > FLOOR_NORMAL_COS) & (heights < low + FLOOR_BAND_M)
    if candidates.sum() < FLOOR_MIN_FRACTION * len(points):
        return np.zeros(len(points), dtype=bool)
    plane = float(np.median(heights[candidates]))
    return heights < plane + tolerance_m


@dataclass(frozen=True)
class ScanShape:
    """What the scan's shape says before any fit.

    Attributes:
        bottom: lowest height (the soles), metres.
        top: highest height (the head, or raised hands), metres.
        centre: centre of the points' horizontal extent at mid-height, and the middle height.
        lateral_yaw: angle (radians, about +Y from +X) of the horizontal principal axis of the upper
            body: the body's left-right direction up to its sign.
        arm_span_m: horizontal extent along that axis in the upper body (the arms' span).
        lateral_centre: the upper body's middle along that axis (metres, as ``points @ axis``).
        forward_hint: +1 when the feet point along the facing of ``lateral_yaw`` (left = lateral
            axis, facing = lateral x up), -1 when against it, 0 when the feet do not say.
    """

    bottom: float
    top: float
    centre: Float[np.ndarray, " 3"]
    lateral_yaw: float
    arm_span_m: float
    forward_hint: int
    lateral_centre: float = 0.0

    @property
    def height(self) -> float:
        return self.top - self.bottom


def scan_shape(points: Float[np.ndarray, "N 3"]) -> ScanShape:
    """Height, principal axes, arm span and the feet's direction of a Y-up scan (see :class:`ScanShape`)."""
    h = points[:, 1]
    bottom, top = float(h.min()), float(h.max())
    height = max(top - bottom, 1e-6)
    frac = (h - bottom) / height
    upper = points[(frac > UPPER_BAND[0]) & (frac < UPPER_BAND[1])]
    if len(upper) < 10:
        upper = points
    xz = upper[:, [0, 2]]
    centre_xz = 0.5 * (xz.min(0) + xz.max(0))
    cov = np.cov((xz - xz.mean(0)).T)
    evals, evecs = np.linalg.eigh(cov)
    lateral = evecs[:, int(np.argmax(evals))]  # (x, z)
    yaw = math.atan2(float(lateral[1]), float(lateral[0]))
    along = xz @ lateral
    span = float(along.max() - along.min())
    # the facing when the lateral axis is the body's left (as at yaw_root(yaw)): (x, z) = (-sin, cos)
    facing = np.array([-lateral[1], lateral[0]])
    feet = points[frac < 0.04]
    ankles = points[(frac > 0.06) & (frac < 0.12)]
    hint = 0
    if len(feet) >= 10 and len(ankles) >= 10:
        shift = float((feet[:, [0, 2]].mean(0) - ankles[:, [0, 2]].mean(0)) @ facing)
        if abs(shift) > 0.01:
            hint = 1 if shift > 0 else -1
    centre = np.array([centre_xz[0], bottom + 0.5 * height, centre_xz[1]])
    return ScanShape(bottom, top, centre, yaw, span, hint, float(0.5 * (along.max() + along.min())))


def arm_angles(
    points: Float[np.ndarray, "N 3"], shape: ScanShape, half_width: float, shoulder_height: float, default: float
) -> tuple[float, float]:
    """Angle from hanging straight down (radians) of the arm on the positive and on the negative side of
    the lateral axis: the median direction from the shoulder of the points beyond the torso
    (``half_width`` + :data:`ARM_CLEARANCE_M` from the middle) above the hips; ``default`` for a side
    with no such points (arms along the body)."""
    axis = np.array([math.cos(shape.lateral_yaw), math.sin(shape.lateral_yaw)])
    along = points[:, [0, 2]] @ axis - shape.lateral_centre
    above = points[:, 1] > shape.bottom + HIPS_FRACTION * shape.height
    out = []
    for sign in (1.0, -1.0):
        side = above & (sign * along > half_width + ARM_CLEARANCE_M)
        if side.sum() < MIN_ARM_POINTS:
            out.append(default)
            continue
        angle = np.arctan2(sign * along[side] - half_width, shoulder_height - points[side, 1])
        out.append(float(np.clip(np.median(angle), 0.0, math.pi)))
    return out[0], out[1]


def yaw_root(yaw: float) -> Float[np.ndarray, " 3"]:
    """Root axis-angle turning the body (left at +X, facing +Z) so that its left points along the
    horizontal direction at angle ``yaw`` from +X (about +Y). Rotating by ``a`` about +Y takes +X to
    (cos a, 0, -sin a): ``a = -yaw``."""
    return np.array([0.0, -yaw, 0.0])


def check_height(shape: ScanShape, min_m: float, max_m: float, source: str | None = None) -> None:
    """Refuse a scan whose height is no person's (wrong units or up axis, most likely)."""
    if not min_m <= shape.height <= max_m:
        raise InvalidInputError(
            f"the scan is {shape.height:.3g} m tall along the up axis after the units and up-axis conversion",
            f"a person {min_m}-{max_m} m tall: give the scan's units (--units m|cm|mm) and up axis (--up y|z)",
            source,
        )
