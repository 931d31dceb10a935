"""Pose-dependent garment deformation, applied in the canonical pose before skinning.

Two effects, both smooth functions of the canonical position and of the pose:

- **Wrinkles** around a joint j (elbow, knee, waist): a displacement along the canonical normal
  ``g(p) r_j(p) A_j(θ) m_j(p, θ) sin(2π t_j(p) / λ_j + φ_j(θ))``, where ``t_j`` is the position
  along the bone, ``r_j`` a Gaussian falloff around the joint, ``g`` the cloth mask (no wrinkles on
  skin), ``A_j = amplitude (1 - cos α_j) / 2`` grows with the joint's rotation angle ``α_j``,
  ``φ_j = phase_gain α_j + twist_gain (θ_j · u_j)`` shifts with the bend and the twist about the
  bone axis ``u_j``, and ``m_j = max(0, 1 + inner_bias n · d_j)`` deepens the folds on the inner
  side of the bend ``d_j = (θ_j / α_j) × u_j``.
- **Hem swing**: the lower part of a skirt/dress moves in the direction of the hip flexion:
  ``s(p)² gain Σ_leg mix_leg(p) h(Δ_leg(θ))`` where ``Δ_leg = (R_hip(θ) - R_hip(canonical)) (knee -
  hip)`` (the knee's displacement in the pelvis frame), ``h`` its horizontal part clamped to
  ``max_m``, and ``s`` the depth down the skirt (0 at the waist, 1 at the hem).

Dimension legend: M garment vertices, J joints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float

from fite_core.body import SMPL_JOINT_NAMES, rodrigues

UP_AXIS = 1
_TINY = 1e-12


@dataclass(frozen=True)
class WrinkleSite:
    """Wrinkles around one joint.

    Attributes:
        joint: the joint whose rotation drives them (e.g. ``left_elbow``).
        toward: the joint that, with ``joint``, gives the bone axis along which they run.
        radius_m: Gaussian falloff radius around the joint.
        wavelength_m: distance between two folds along the bone.
        amplitude_m: displacement at a full (180°) bend.
        phase_gain: phase shift per radian of bend.
        twist_gain: phase shift per radian of twist about the bone.
        inner_bias: how much deeper the folds are on the inner side of the bend (0: uniform).
    """

    joint: str
    toward: str
    radius_m: float = 0.09
    wavelength_m: float = 0.035
    amplitude_m: float = 0.005
    phase_gain: float = 2.0
    twist_gain: float = 1.0
    inner_bias: float = 0.5


@dataclass(frozen=True)
class HemSwing:
    """The hem of a skirt or dress following the hip flexion.

    Attributes:
        gain: fraction of the knee's displacement given to the hem.
        max_m: largest swing, metres.
        side_mix: 0: both legs swing the whole hem equally; 1: each leg only its own side.
    """

    gain: float = 0.3
    max_m: float = 0.06
    side_mix: float = 0.5


def _local_axis_angle(pose: Float[np.ndarray, " 72"], joint: str) -> Float[np.ndarray, " 3"]:
    j = SMPL_JOINT_NAMES.index(joint)
    return np.asarray(pose, np.float64)[3 * j : 3 * j + 3]


def _rotation(axis_angle: Float[np.ndarray, " 3"]) -> Float[np.ndarray, "3 3"]:
    return rodrigues(torch.as_tensor(axis_angle, dtype=torch.float64)).numpy()


@dataclass(frozen=True)
class SiteState:
    """The pose-dependent quantities of one wrinkle site (shared by the fast and reference paths)."""

    centre: Float[np.ndarray, " 3"]
    axis: Float[np.ndarray, " 3"]
    inner: Float[np.ndarray, " 3"]
    amplitude: float
    phase: float


def site_state(site: WrinkleSite, joints: Float[np.ndarray, "J 3"], pose: Float[np.ndarray, " 72"]) -> SiteState:
    """Where the site is (canonical), its bone axis, and amplitude/phase for ``pose``."""
    centre = joints[SMPL_JOINT_NAMES.index(site.joint)]
    bone = joints[SMPL_JOINT_NAMES.index(site.toward)] - centre
    axis = bone / max(float(np.linalg.norm(bone)), _TINY)
    theta = _local_axis_angle(pose, site.joint)
    angle = float(np.linalg.norm(theta))
    bend_axis = theta / angle if angle > _TINY else np.zeros(3)
    inner = np.cross(bend_axis, axis)
    amplitude = site.amplitude_m * 0.5 * (1.0 - math.cos(angle))
    phase = site.phase_gain * angle + site.twist_gain * float(theta @ axis)
    return SiteState(centre=centre, axis=axis, inner=inner, amplitude=amplitude, phase=phase)


def wrinkle_offsets(
    vertices: Float[np.ndarray, "M 3"],
    normals: Float[np.ndarray, "M 3"],
    cloth: Float[np.ndarray, " M"],
    sites: tuple[WrinkleSite, ...],
    joints: Float[np.ndarray, "J 3"],
    pose: Float[np.ndarray, " 72"],
) -> Float[np.ndarray, "M 3"]:
    """Canonical-space wrinkle displacement of every vertex (vectorised)."""
    height = np.zeros(vertices.shape[0])
    for site in sites:
        st = site_state(site, joints, pose)
        rel = vertices - st.centre
        falloff = np.exp(-0.5 * (rel * rel).sum(1) / site.radius_m**2)
        t = rel @ st.axis
        inner = np.maximum(0.0, 1.0 + site.inner_bias * (normals @ st.inner))
        height += falloff * inner * st.amplitude * np.sin(2.0 * math.pi * t / site.wavelength_m + st.phase)
    return (cloth * height)[:, None] * normals


def wrinkle_offsets_reference(
    vertices: Float[np.ndarray, "M 3"],
    normals: Float[np.ndarray, "M 3"],
    cloth: Float[np.ndarray, " M"],
    sites: tuple[WrinkleSite, ...],
    joints: Float[np.ndarray, "J 3"],
    pose: Float[np.ndarray, " 72"],
) -> Float[np.ndarray, "M 3"]:
    """Slow per-vertex reference of :func:`wrinkle_offsets`."""
    states = [site_state(s, joints, pose) for s in sites]
    out = np.zeros_like(vertices, dtype=np.float64)
    for i, (p, n) in enumerate(zip(vertices, normals, strict=True)):
        h = 0.0
        for site, st in zip(sites, states, strict=True):
            d = p - st.centre
            falloff = math.exp(-0.5 * float(d @ d) / site.radius_m**2)
            bias = max(0.0, 1.0 + site.inner_bias * float(n @ st.inner))
            h += (
                falloff
                * bias
                * st.amplitude
                * math.sin(2.0 * math.pi * float(d @ st.axis) / site.wavelength_m + st.phase)
            )
        out[i] = cloth[i] * h * n
    return out


def knee_displacement(
    pose: Float[np.ndarray, " 72"],
    canonical: Float[np.ndarray, " 72"],
    rest_joints: Float[np.ndarray, "J 3"],
    side: str,
) -> Float[np.ndarray, " 3"]:
    """How far the hip rotation of ``pose`` moves the knee, relative to the canonical pose, in the
    pelvis frame: (R_hip(θ) - R_hip(canonical)) (knee - hip), rest-pose offsets."""
    hip, knee = f"{side}_hip", f"{side}_knee"
    offset = rest_joints[SMPL_JOINT_NAMES.index(knee)] - rest_joints[SMPL_JOINT_NAMES.index(hip)]
    rot = _rotation(_local_axis_angle(pose, hip)) - _rotation(_local_axis_angle(canonical, hip))
    return rot @ offset


def hem_swing_offsets(
    depth: Float[np.ndarray, " M"],
    skirt: Float[np.ndarray, " M"],
    left: Float[np.ndarray, " M"],
    swing: HemSwing,
    pose: Float[np.ndarray, " 72"],
    canonical: Float[np.ndarray, " 72"],
    rest_joints: Float[np.ndarray, "J 3"],
) -> Float[np.ndarray, "M 3"]:
    """Canonical-space hem displacement of every vertex.

    Args:
        depth: 0 at the skirt's top, 1 at its hem.
        skirt: how much each vertex belongs to the skirt (0 on the body and the top).
        left: how much each vertex is on the left (+x) side, in [0, 1].
    """
    out = np.zeros((depth.shape[0], 3))
    for side, share in (("left", left), ("right", 1.0 - left)):
        delta = knee_displacement(pose, canonical, rest_joints, side)
        delta[UP_AXIS] = 0.0
        length = float(np.linalg.norm(delta))
        if length > swing.max_m / max(swing.gain, _TINY):
            delta = delta * (swing.max_m / max(swing.gain, _TINY) / length)
        mix = swing.side_mix * share + (1.0 - swing.side_mix) * 0.5
        out += (swing.gain * mix)[:, None] * delta[None, :]
    return (skirt * depth * depth)[:, None] * out
