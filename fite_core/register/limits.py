"""Joint limits of the SMPL skeleton, per axis-angle component, for the registration's pose prior.

The limits bound each joint's axis-angle components (x, y, z in the parent's frame, degrees), a
box that contains anatomical motion with room to spare (the built-in dance lies inside it); the
root (the global orientation) is free. In SMPL's axes a knee bends by a positive rotation about x,
a left elbow by a negative rotation about y (a right one by a positive), a left arm comes down by
a negative rotation about z; the right side mirrors the left (x kept, y and z negated).
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float

from fite_core.body.joints import NUM_SMPL_JOINTS, SMPL_JOINT_NAMES

Range = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
FREE = (-180.0, 180.0)

_LEFT: dict[str, Range] = {  # degrees (x, y, z); right side mirrored
    "hip": ((-130.0, 45.0), (-50.0, 50.0), (-35.0, 75.0)),
    "knee": ((-20.0, 155.0), (-30.0, 30.0), (-65.0, 65.0)),
    "ankle": ((-50.0, 60.0), (-35.0, 35.0), (-35.0, 35.0)),
    "foot": ((-30.0, 30.0), (-20.0, 20.0), (-20.0, 20.0)),
    "collar": ((-35.0, 35.0), (-30.0, 50.0), (-40.0, 30.0)),
    "shoulder": ((-100.0, 100.0), (-120.0, 70.0), (-110.0, 70.0)),
    "elbow": ((-40.0, 40.0), (-165.0, 15.0), (-75.0, 75.0)),
    "wrist": ((-70.0, 70.0), (-70.0, 70.0), (-90.0, 90.0)),
    "hand": ((-35.0, 35.0), (-35.0, 35.0), (-35.0, 35.0)),
}
_MIDDLE: dict[str, Range] = {
    "pelvis": (FREE, FREE, FREE),
    "spine1": ((-35.0, 70.0), (-45.0, 45.0), (-40.0, 40.0)),
    "spine2": ((-30.0, 45.0), (-35.0, 35.0), (-35.0, 35.0)),
    "spine3": ((-30.0, 45.0), (-35.0, 35.0), (-35.0, 35.0)),
    "neck": ((-50.0, 65.0), (-65.0, 65.0), (-50.0, 50.0)),
    "head": ((-50.0, 50.0), (-65.0, 65.0), (-45.0, 45.0)),
}


def _mirror(r: Range) -> Range:
    (xl, xh), (yl, yh), (zl, zh) = r
    return ((xl, xh), (-yh, -yl), (-zh, -zl))


def joint_limits_deg(names: tuple[str, ...] = SMPL_JOINT_NAMES) -> Float[np.ndarray, "J 3 2"]:
    """Lower and upper limit of each joint's axis-angle components, degrees."""
    out = np.empty((len(names), 3, 2))
    for j, name in enumerate(names):
        if name.startswith("left_"):
            r = _LEFT[name[5:]]
        elif name.startswith("right_"):
            r = _mirror(_LEFT[name[6:]])
        else:
            r = _MIDDLE[name]
        out[j] = np.array(r)
    return out


def joint_limits(names: tuple[str, ...] = SMPL_JOINT_NAMES) -> Float[np.ndarray, "2 72"]:
    """(lower, upper) of the flat 72-value pose vector, radians."""
    lim = np.radians(joint_limits_deg(names))
    return np.stack([lim[..., 0].reshape(-1), lim[..., 1].reshape(-1)])


def within_limits(pose: Float[np.ndarray, "B 72"], margin_deg: float = 0.0) -> np.ndarray:
    """Whether each pose lies within the limits (grown by ``margin_deg``)."""
    lo, hi = joint_limits()
    m = np.radians(margin_deg)
    p = np.asarray(pose, np.float64).reshape(-1, 3 * NUM_SMPL_JOINTS)
    return ((p >= lo - m) & (p <= hi + m)).all(1)
