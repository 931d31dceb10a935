"""Canonical clothed shapes as signed distance fields: thin layers over the body, lofted skirts.

The clothed field is ``smooth_union(body_sdf - thickness(p), loft_sdf(p), blend)``: the body
dilated by the layers' thickness where they cover it, joined (with a fillet) by the skirt's solid.
A skirt is a loft of horizontal ellipses fitted to the body: at each level, the smallest ellipse
of the level's aspect that holds the body's cross-section there, never narrower than the level
above (cloth falls from the widest point), plus ease, a flare that grows towards the hem, and
shallow vertical folds.

Dimension legend: N grid points, M grid points near the body, J joints, K loft levels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from jaxtyping import Float

from fite_core.body import SMPL_JOINT_NAMES
from fite_core.synthetic.canonical_body import CanonicalBody
from fite_core.synthetic.garment_skinning import SkirtRegion
from fite_core.synthetic.layers import LayerSpec, layer_fields
from fite_core.synthetic.sdf import BodySDF, EllipseLoft, loft_sdf, smooth_union, smoothstep

# Body parts a skirt is fitted around (the rest, e.g. the hands of an A-pose body, is ignored).
LOWER_BODY_JOINTS = (
    "pelvis",
    "spine1",
    "spine2",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_foot",
    "right_foot",
)
LOWER_BODY_MIN_WEIGHT = 0.5
MIN_SLAB_HALF_HEIGHT_M = 0.01


@dataclass(frozen=True)
class SkirtSpec:
    """A skirt's geometry, relative to the body's joints in the canonical pose.

    Attributes:
        top_frac: top height between the pelvis (0) and spine2 (1) joints.
        hem_segment: the leg segment the hem lies on: ``"thigh"`` (hip to knee) or ``"shin"``
            (knee to ankle).
        hem_frac: the hem's position along that segment (0: its upper joint, 1: its lower one).
        ease_m: clearance over the body.
        flare_m: extra radius at the hem.
        flare_power: shape of the flare along the depth (1: straight A-line, > 1: bell).
        fold_count: vertical folds around the skirt.
        fold_depth_m: radial depth of the folds at the hem (they vanish at the top).
        edge_radius_m: rounding of the top and hem rims.
        blend_m: fillet size where the skirt meets the body.
        levels: profile levels of the loft.
        top_fit: scale of the top level's ellipse (below 1: it tucks into the body's layer, so the
            fillet makes a waistband instead of a ledge).
        ease_depth: depth (0 top, 1 hem) over which the fit grows from ``top_fit`` to 1 and the
            ease from zero to ``ease_m``.
    """

    top_frac: float
    hem_segment: Literal["thigh", "shin"]
    hem_frac: float
    ease_m: float = 0.012
    flare_m: float = 0.04
    flare_power: float = 1.0
    fold_count: int = 8
    fold_depth_m: float = 0.008
    edge_radius_m: float = 0.006
    blend_m: float = 0.02
    levels: int = 12
    top_fit: float = 0.9
    ease_depth: float = 0.3


@dataclass(frozen=True, eq=False)
class SkirtShape:
    """A fitted skirt: its solid and its region (for skinning)."""

    loft: EllipseLoft
    region: SkirtRegion


def _mean_y(canon: CanonicalBody, joint: str) -> float:
    return 0.5 * float(canon.joint(f"left_{joint}")[1] + canon.joint(f"right_{joint}")[1])


def skirt_region(canon: CanonicalBody, spec: SkirtSpec) -> SkirtRegion:
    """Top and hem heights, midline and knee height of a skirt on ``canon``."""
    pelvis, spine2 = canon.joint("pelvis"), canon.joint("spine2")
    top = float(pelvis[1] + spec.top_frac * (spine2[1] - pelvis[1]))
    upper, lower = ("hip", "knee") if spec.hem_segment == "thigh" else ("knee", "ankle")
    hem = _mean_y(canon, upper) + spec.hem_frac * (_mean_y(canon, lower) - _mean_y(canon, upper))
    return SkirtRegion(top_y=top, hem_y=hem, centre_x=float(pelvis[0]), knee_y=_mean_y(canon, "knee"))


def fit_skirt(canon: CanonicalBody, spec: SkirtSpec) -> SkirtShape:
    """Fit a skirt loft around the canonical body's lower part."""
    region = skirt_region(canon, spec)
    lower_idx = [SMPL_JOINT_NAMES.index(j) for j in LOWER_BODY_JOINTS]
    lower = canon.vertices[canon.weights[:, lower_idx].sum(1) > LOWER_BODY_MIN_WEIGHT]
    heights = np.linspace(region.top_y, region.hem_y, spec.levels)
    half = max(0.5 * abs(heights[0] - heights[1]), MIN_SLAB_HALF_HEIGHT_M)
    span = lower[(lower[:, 1] <= region.top_y + half) & (lower[:, 1] >= region.hem_y - half)]
    cx = region.centre_x
    cz = 0.5 * float(span[:, 2].min() + span[:, 2].max())
    semi = np.zeros((spec.levels, 2))
    for k, y in enumerate(heights):
        slab = lower[np.abs(lower[:, 1] - y) <= half]
        if slab.shape[0] == 0:
            semi[k] = semi[k - 1] if k else (MIN_SLAB_HALF_HEIGHT_M, MIN_SLAB_HALF_HEIGHT_M)
            continue
        hx = max(float(np.abs(slab[:, 0] - cx).max()), MIN_SLAB_HALF_HEIGHT_M)
        hz = max(float(np.abs(slab[:, 2] - cz).max()), MIN_SLAB_HALF_HEIGHT_M)
        scale = float(np.hypot((slab[:, 0] - cx) / hx, (slab[:, 2] - cz) / hz).max())
        semi[k] = (scale * hx, scale * hz)
    semi = np.maximum.accumulate(semi, axis=0)  # never narrower than the level above
    depth = np.linspace(0.0, 1.0, spec.levels)
    ramp = smoothstep(depth, 0.0, spec.ease_depth)
    fit = spec.top_fit + (1.0 - spec.top_fit) * ramp
    semi = semi * fit[:, None] + (spec.ease_m * ramp + spec.flare_m * depth**spec.flare_power)[:, None]
    loft = EllipseLoft(
        heights=heights,
        centres=np.tile([cx, cz], (spec.levels, 1)),
        semi_axes=semi,
        fold_count=spec.fold_count,
        fold_depth=spec.fold_depth_m * depth,
        edge_radius=spec.edge_radius_m,
    )
    return SkirtShape(loft=loft, region=region)


def loft_bounds(loft: EllipseLoft, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds of a loft (folds included) grown by ``margin``."""
    reach = loft.semi_axes + loft.fold_depth[:, None]
    lo = np.array([(loft.centres[:, 0] - reach[:, 0]).min(), loft.bottom, (loft.centres[:, 1] - reach[:, 1]).min()])
    hi = np.array([(loft.centres[:, 0] + reach[:, 0]).max(), loft.top, (loft.centres[:, 1] + reach[:, 1]).max()])
    return lo - margin, hi + margin


def clothed_field(
    points: Float[np.ndarray, "N 3"],
    sdf: BodySDF,
    near_weights: Float[np.ndarray, "M J"],
    layers: tuple[LayerSpec, ...],
    skirt: SkirtShape | None,
    blend_m: float,
) -> Float[np.ndarray, " N"]:
    """The clothed shape's signed distance at the grid points (see the module docstring)."""
    values = sdf.values.copy()
    if layers:
        values[sdf.near] -= layer_fields(near_weights, layers).thickness
    if skirt is not None:
        values = smooth_union(values, loft_sdf(points, skirt.loft), blend_m)
    return values
