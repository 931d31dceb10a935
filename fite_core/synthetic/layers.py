"""Thin garment layers over the body (a top, leggings, a bodice): where they are and how thick.

A layer covers the body where the body's skinning weights of its joints dominate: the coverage at
a point is the summed weight of those joints at the closest body point, sharpened by a smooth
ramp, so its edges (sleeve ends, waistband) fall between two joints and fade over a few
centimetres instead of stepping.

Dimension legend: M points, J joints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from jaxtyping import Float

from fite_core.body import SMPL_JOINT_NAMES
from fite_core.errors import InvalidInputError
from fite_core.synthetic.sdf import smoothstep

# Coverage ramps from 0 to 1 while the layer's joints' summed weight goes from 0.35 to 0.65.
COVERAGE_RAMP = (0.35, 0.65)


@dataclass(frozen=True)
class LayerSpec:
    """A thin layer of cloth over the body parts driven by ``joints``.

    Attributes:
        name: a label (``"top"``, ``"leggings"``, ...).
        joints: SMPL joint names whose body regions the layer covers.
        thickness_m: how far the layer stands off the skin.
    """

    name: str
    joints: tuple[str, ...]
    thickness_m: float

    def __post_init__(self) -> None:
        unknown = [j for j in self.joints if j not in SMPL_JOINT_NAMES]
        if unknown:
            raise InvalidInputError(f"layer {self.name!r} names unknown joints {unknown}", "SMPL joint names")


@dataclass(frozen=True, eq=False)
class LayerFields:
    """Per point: total layer thickness and cloth coverage (max over layers) in [0, 1]."""

    thickness: Float[np.ndarray, " M"]
    coverage: Float[np.ndarray, " M"]


def layer_fields(closest_weights: Float[np.ndarray, "M J"], layers: tuple[LayerSpec, ...]) -> LayerFields:
    """Thickness and coverage of ``layers`` at points whose closest body point has these weights."""
    m = closest_weights.shape[0]
    thickness = np.zeros(m)
    coverage = np.zeros(m)
    for layer in layers:
        idx = [SMPL_JOINT_NAMES.index(j) for j in layer.joints]
        cov = smoothstep(closest_weights[:, idx].sum(1), *COVERAGE_RAMP)
        thickness = np.maximum(thickness, layer.thickness_m * cov)
        coverage = np.maximum(coverage, cov)
    return LayerFields(thickness=thickness, coverage=coverage)


def max_thickness(layers: tuple[LayerSpec, ...]) -> float:
    return max((layer.thickness_m for layer in layers), default=0.0)
