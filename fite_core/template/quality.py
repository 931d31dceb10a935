"""How good a template is: volumetric IoU against a reference shape, and slice topology.

Dimension legend: Q query points, V vertices, F faces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int

from fite_core.errors import InvalidInputError
from fite_core.template.sampling import inside_mask

DEFAULT_IOU_POINTS = 200_000
BOX_PADDING_M = 0.05


@dataclass(frozen=True)
class VolumeIoU:
    """Volumetric IoU of two closed meshes, estimated on uniform points in their joint box."""

    iou: float
    precision: float  # fraction of the prediction's volume inside the reference
    recall: float  # fraction of the reference's volume inside the prediction
    num_points: int


def volumetric_iou(
    pred_vertices: Float[np.ndarray, "V 3"],
    pred_faces: Int[np.ndarray, "F 3"],
    ref_vertices: Float[np.ndarray, "W 3"],
    ref_faces: Int[np.ndarray, "G 3"],
    num_points: int = DEFAULT_IOU_POINTS,
    seed: int = 0,
) -> VolumeIoU:
    """IoU of the volumes of two closed meshes (generalised winding numbers at random points)."""
    if num_points < 1000:
        raise InvalidInputError(f"num_points = {num_points}", "at least 1000 points for a meaningful IoU")
    lo = np.minimum(pred_vertices.min(0), ref_vertices.min(0)) - BOX_PADDING_M
    hi = np.maximum(pred_vertices.max(0), ref_vertices.max(0)) + BOX_PADDING_M
    q = np.random.default_rng(seed).uniform(lo, hi, size=(num_points, 3))
    a = inside_mask(pred_vertices, pred_faces, q)
    b = inside_mask(ref_vertices, ref_faces, q)
    inter = float((a & b).sum())
    union = float((a | b).sum())
    return VolumeIoU(
        iou=inter / union if union else 1.0,
        precision=inter / max(float(a.sum()), 1.0),
        recall=inter / max(float(b.sum()), 1.0),
        num_points=num_points,
    )
