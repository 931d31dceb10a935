"""Skinning weights of synthetic garments: the ground-truth deformation of the generator.

- Everywhere, the starting point is the body's weights at the closest canonical body point
  (barycentric): a thin layer moves with the skin under it.
- In a skirt or dress, away from the skin, the weights come from one of two models
  (:data:`SKIRT_MODELS`):

  ``"diffused"`` (default): the body's diffused skinning field (FITE's own model of how clothing
  moves: the weights of the nearest body parts, spread smoothly into space), queried at the
  vertex. FITE's canonical space is defined by this field, so the garment's skinning is the one
  FITE assumes; what is left for FITE to learn is the pose-dependent deformation (hem swing,
  wrinkles). Measured on the dress and skirt of ``fite synth`` (24 frames): the canonical
  occupancy of ``gt_canonical.ply`` at the field's correspondences of posed training samples
  explains their labels with IoU 0.76 / 0.89 (0.58 / 0.82 with ``"blended"``); the rest is the
  hem swing, which a pose-conditioned template can learn and a fixed canonical shape cannot.

  ``"blended"``: a smooth function of position mixing the pelvis, both hips and (lightly, below
  the knees) both knees, so the cloth hangs from the hips instead of following the legs. More
  like a real dress, but outside FITE's model: no canonical shape explains the posed scans under
  the diffused field, so the ground-truth
  canonical mesh is not a target FITE can reach; kept to test robustness. With depth ``s`` (0 at
  the top, 1 at the hem), left share ``λ = sigmoid((x - c) / width)``, leg share
  ``L = leg_share · smoothstep(s)`` and knee share ``κ = knee_share · smoothstep((y_knee - y) /
  knee_blend)``: pelvis ``1 - L``, hip ``L λ (1 - κ)``, knee ``L λ κ`` (``1 - λ`` on the right).
- The skin and skirt weights are mixed by
  ``m = smoothstep((y_top - y) / top_blend) · smoothstep(d / body_blend)``
  where d is the distance to the body: the skirt takes over below its top and away from the skin,
  while its rim around the legs (and everything on the skin) keeps the body's weights. ``m`` is
  continuous, so the weights are too, except where the closest body point jumps (only far from the
  skin, where ``m = 1`` hides it).

Dimension legend: M garment vertices, J joints, V body vertices.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import igl
import numpy as np
from jaxtyping import Float

from fite_core.body import SMPL_JOINT_NAMES
from fite_core.synthetic.canonical_body import CanonicalBody
from fite_core.synthetic.layers import LayerSpec, layer_fields
from fite_core.synthetic.sdf import closest_point_weights, sigmoid, smoothstep


@dataclass(frozen=True)
class SkirtSkinning:
    """How a skirt's weights are blended.

    Attributes:
        leg_share: weight of the legs (hips + knees) at the hem; the pelvis has the rest.
        knee_share: part of a leg's weight given to its knee, below the knees.
        knee_blend_m: height over which the knee share ramps in below the knee joints.
        lateral_width_m: width of the left/right transition across the midline.
        top_blend_m: height below the skirt's top over which its weights take over.
        body_blend_m: distance from the skin over which its weights take over.
    """

    leg_share: float = 0.55
    knee_share: float = 0.0
    knee_blend_m: float = 0.15
    lateral_width_m: float = 0.05
    top_blend_m: float = 0.06
    body_blend_m: float = 0.04


@dataclass(frozen=True)
class SkirtRegion:
    """Where a skirt is, in the canonical pose: its top and hem heights, midline and knee height."""

    top_y: float
    hem_y: float
    centre_x: float
    knee_y: float


@dataclass(frozen=True, eq=False)
class GarmentSkinning:
    """Weights and the per-vertex fields the deformation needs.

    Attributes:
        weights: skinning weights of the garment vertices (rows sum to one).
        body_distance: distance of each vertex to the canonical body surface.
        cloth: 1 on cloth, 0 on bare skin (layer coverage or skirt share).
        skirt: the skirt's share ``m`` of the weights (0 without a skirt).
        depth: 0 at the skirt's top, 1 at its hem (0 without a skirt).
        left: share of the left side across the midline (0.5 without a skirt).
    """

    weights: Float[np.ndarray, "M J"]
    body_distance: Float[np.ndarray, " M"]
    cloth: Float[np.ndarray, " M"]
    skirt: Float[np.ndarray, " M"]
    depth: Float[np.ndarray, " M"]
    left: Float[np.ndarray, " M"]


_J = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}

SKIRT_DIFFUSED = "diffused"
SKIRT_BLENDED = "blended"
SKIRT_MODELS = (SKIRT_DIFFUSED, SKIRT_BLENDED)

WeightsFn = Callable[[Float[np.ndarray, "M 3"]], Float[np.ndarray, "M J"]]
"""Skinning weights at canonical points (e.g. a diffused field's ``query_numpy``)."""


def skirt_fields(
    vertices: Float[np.ndarray, "M 3"], body_distance: Float[np.ndarray, " M"], region: SkirtRegion, sk: SkirtSkinning
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Skirt weights (M x 24), skirt share m, depth s and left share λ of each vertex."""
    x, y = vertices[:, 0], vertices[:, 1]
    depth = np.clip((region.top_y - y) / (region.top_y - region.hem_y), 0.0, 1.0)
    left = sigmoid((x - region.centre_x) / sk.lateral_width_m)
    legs = sk.leg_share * smoothstep(depth)
    knee = sk.knee_share * smoothstep((region.knee_y - y) / sk.knee_blend_m)
    w = np.zeros((vertices.shape[0], len(SMPL_JOINT_NAMES)))
    w[:, _J["pelvis"]] = 1.0 - legs
    for side, share in (("left", left), ("right", 1.0 - left)):
        w[:, _J[f"{side}_hip"]] = legs * share * (1.0 - knee)
        w[:, _J[f"{side}_knee"]] = legs * share * knee
    skirt = smoothstep((region.top_y - y) / sk.top_blend_m) * smoothstep(body_distance / sk.body_blend_m)
    return w, skirt, depth, left


def skirt_weights_reference(
    point: Float[np.ndarray, " 3"], body_distance: float, region: SkirtRegion, sk: SkirtSkinning
) -> tuple[dict[str, float], float]:
    """One point's skirt weights (by joint name, zero joints left out) and skirt share, written
    out formula by formula (slow reference of :func:`skirt_fields`)."""

    def ramp(t: float) -> float:
        t = min(max(t, 0.0), 1.0)
        return t * t * (3.0 - 2.0 * t)

    x, y = float(point[0]), float(point[1])
    s = min(max((region.top_y - y) / (region.top_y - region.hem_y), 0.0), 1.0)
    lam = 1.0 / (1.0 + math.exp(-(x - region.centre_x) / sk.lateral_width_m))
    legs = sk.leg_share * ramp(s)
    kappa = sk.knee_share * ramp((region.knee_y - y) / sk.knee_blend_m)
    weights = {
        "pelvis": 1.0 - legs,
        "left_hip": legs * lam * (1.0 - kappa),
        "left_knee": legs * lam * kappa,
        "right_hip": legs * (1.0 - lam) * (1.0 - kappa),
        "right_knee": legs * (1.0 - lam) * kappa,
    }
    share = ramp((region.top_y - y) / sk.top_blend_m) * ramp(body_distance / sk.body_blend_m)
    return {k: v for k, v in weights.items() if v != 0.0}, share


def garment_skinning(
    vertices: Float[np.ndarray, "M 3"],
    canon: CanonicalBody,
    layers: tuple[LayerSpec, ...],
    region: SkirtRegion | None,
    sk: SkirtSkinning | None,
    skirt_weights_fn: WeightsFn | None = None,
) -> GarmentSkinning:
    """Weights of a canonical garment mesh (see the module docstring).

    ``skirt_weights_fn`` gives the skirt's weights (the ``"diffused"`` model); ``None`` uses the
    pelvis/hip blend of :func:`skirt_fields` (``"blended"``).
    """
    sq, face, closest = igl.point_mesh_squared_distance(
        np.ascontiguousarray(vertices, np.float64), canon.vertices, canon.faces
    )
    distance = np.sqrt(sq)
    body_w = closest_point_weights(canon.vertices, canon.faces, canon.weights, face.astype(np.int64), closest)
    body_w /= body_w.sum(1, keepdims=True)
    cloth = layer_fields(body_w, layers).coverage
    m = vertices.shape[0]
    if region is None or sk is None:
        return GarmentSkinning(body_w, distance, cloth, np.zeros(m), np.zeros(m), np.full(m, 0.5))
    skirt_w, skirt, depth, left = skirt_fields(vertices, distance, region, sk)
    if skirt_weights_fn is not None:
        skirt_w = np.asarray(skirt_weights_fn(vertices), dtype=np.float64)
        skirt_w /= skirt_w.sum(1, keepdims=True)
    weights = (1.0 - skirt)[:, None] * body_w + skirt[:, None] * skirt_w
    return GarmentSkinning(
        weights=weights,
        body_distance=distance,
        cloth=np.maximum(cloth, skirt),
        skirt=skirt,
        depth=depth,
        left=left,
    )
