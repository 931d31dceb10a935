"""Up-axis conversion of SMPL motion: Z-up (AMASS) to Y-up (SMPL, this project).

Dimension legend: T frames.

Rotating the whole world by ``R = rot_x(-90 deg)`` (which maps +Z to +Y and +Y to -Z) changes a
motion as follows: the root orientation becomes ``R @ R_root`` (composed as axis-angle), the other
joints are unchanged (they are relative to their parents). A posed point is
``R_root (p - j0) + j0 + t`` (``j0`` = the rest root joint), so the translation becomes
``R t + (R - I) j0``. When ``j0`` is not known, the usual AMASS practice ``R t`` is used, which
differs from the exact result by the constant offset ``(R - I) j0`` (the motion is the same, shifted).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from jaxtyping import Float

# rot_x(-90 deg): x' = x, y' = z, z' = -y.
Z_UP_TO_Y_UP: Float[np.ndarray, "3 3"] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True, eq=False)
class ConvertedMotion:
    """Poses and translations after an up-axis conversion."""

    poses: Float[np.ndarray, "T 72"]
    transl: Float[np.ndarray, "T 3"]


def compose_root(rotation: Float[np.ndarray, "3 3"], root: Float[np.ndarray, "T 3"]) -> Float[np.ndarray, "T 3"]:
    """Axis-angle of ``rotation @ rodrigues(root)`` for each frame (robust near 180 degrees)."""
    from scipy.spatial.transform import Rotation

    composed = Rotation.from_matrix(rotation) * Rotation.from_rotvec(root)
    return composed.as_rotvec()


def z_up_to_y_up(
    poses: Float[np.ndarray, "T 72"],
    transl: Float[np.ndarray, "T 3"],
    root_joint: Float[np.ndarray, " 3"] | None = None,
) -> ConvertedMotion:
    """Convert a Z-up motion to Y-up (see the module docstring); inputs are not modified."""
    out = np.array(poses, dtype=np.float64, copy=True)
    out[:, :3] = compose_root(Z_UP_TO_Y_UP, out[:, :3])
    t = np.asarray(transl, dtype=np.float64) @ Z_UP_TO_Y_UP.T
    if root_joint is not None:
        j0 = np.asarray(root_joint, dtype=np.float64).reshape(3)
        t = t + (Z_UP_TO_Y_UP - np.eye(3)) @ j0
    return ConvertedMotion(poses=out, transl=t)
