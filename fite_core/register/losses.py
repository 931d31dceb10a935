"""The registration's terms, plain functions of tensors (weights are applied by the caller).

Dimension legend: B body points, M scan points, S shape coefficients.

- :func:`outside_loss`: one-sided; a body point outside the scan surface (signed distance > 0) costs
  its squared distance, a point inside costs nothing: the body lies inside the clothing.
- :func:`scan_to_body_loss`: each scan point's signed distance along the normal of its nearest body
  point, less the expected cloth gap, through a robust (Geman-McClure) kernel of a small scale: tight
  clothing pulls the body onto itself, loose clothing (residuals much larger than the scale) hardly.
- :func:`body_to_scan_loss`: body points to their nearest scan points, squared (the coarse start only).
- :func:`joint_limit_loss`: pose components beyond their joint limits, squared.
- :func:`pose_l2_loss`, :func:`temporal_loss`, :func:`betas_loss`: quadratic priors.
"""

from __future__ import annotations

import numpy as np
import torch
from jaxtyping import Float, Int
from scipy.spatial import cKDTree
from torch import Tensor

from fite_core.errors import ShapeError


def outside_loss(sdf: Float[Tensor, " B"]) -> Float[Tensor, ""]:
    """Mean of ``max(sdf, 0)^2`` (metres squared)."""
    return torch.relu(sdf).square().mean()


def geman_mcclure(residual: Float[Tensor, "..."], scale: float) -> Float[Tensor, "..."]:
    """``r^2 / (r^2 + scale^2)``: quadratic below ``scale``, bounded by one above it."""
    r2 = residual.square()
    return r2 / (r2 + scale * scale)


def nearest_indices(queries: Float[Tensor, "M 3"], points: Float[Tensor, "B 3"]) -> Int[Tensor, " M"]:
    """Index of each query's nearest point (a KD-tree on detached values: no gradient flows through
    the choice)."""
    pts = points.detach().cpu().double().numpy()
    qs = queries.detach().cpu().double().numpy()
    _, idx = cKDTree(pts).query(qs)
    return torch.as_tensor(np.asarray(idx), dtype=torch.long, device=queries.device)


def nearest_indices_reference(queries: Float[Tensor, "M 3"], points: Float[Tensor, "B 3"]) -> Int[Tensor, " M"]:
    """:func:`nearest_indices` by brute force (all pairwise distances)."""
    return torch.cdist(queries.detach().double(), points.detach().double()).argmin(1)


def scan_to_body_loss(
    scan_points: Float[Tensor, "M 3"],
    body_points: Float[Tensor, "B 3"],
    body_normals: Float[Tensor, "B 3"],
    nearest: Int[Tensor, " M"],
    scale: float,
    offset: float = 0.0,
    cutoff: float = 0.0,
) -> Float[Tensor, ""]:
    """Mean robust residual of the scan points against their nearest body points' tangent planes.

    The residual of scan point ``s`` with nearest body point ``b`` (normal ``n``) is
    ``(s - b) . n - offset``: zero when the scan lies ``offset`` outside the body. ``cutoff`` > 0
    clamps the residual to ``cutoff * scale`` before the kernel: a scan point farther than that
    (loose clothing) costs the same wherever the body is and pulls not at all, where the kernel's
    tail alone would still draw a limb toward a skirt or dress.
    """
    if body_points.shape != body_normals.shape:
        raise ShapeError(f"body points {tuple(body_points.shape)}, normals {tuple(body_normals.shape)}", "B x 3 both")
    near = body_points[nearest]
    residual = ((scan_points - near) * body_normals[nearest]).sum(-1) - offset
    if cutoff > 0:
        residual = residual.clamp(-cutoff * scale, cutoff * scale)
    return geman_mcclure(residual, scale).mean()


def scan_nearest_indices(body_points: Float[Tensor, "B 3"], scan_tree: cKDTree) -> Int[Tensor, " B"]:
    """Index of each body point's nearest scan point (in the tree's points; no gradient)."""
    _, idx = scan_tree.query(body_points.detach().cpu().double().numpy())
    return torch.as_tensor(np.asarray(idx), dtype=torch.long, device=body_points.device)


def body_to_scan_loss(
    body_points: Float[Tensor, "B 3"], scan_tree: cKDTree, scan_points: Float[Tensor, "M 3"]
) -> Float[Tensor, ""]:
    """Mean squared distance of the body points to their nearest scan points (metres squared)."""
    near = scan_points[scan_nearest_indices(body_points, scan_tree)]
    return (body_points - near).square().sum(-1).mean()


def joint_limit_loss(
    pose: Float[Tensor, "P 72"], lower: Float[Tensor, " 72"], upper: Float[Tensor, " 72"]
) -> Float[Tensor, ""]:
    """Sum over poses of the squared excess of each component beyond its limits (radians^2)."""
    return (torch.relu(lower - pose).square() + torch.relu(pose - upper).square()).sum()


def pose_l2_loss(pose: Float[Tensor, "P 72"]) -> Float[Tensor, ""]:
    """Squared joint rotations but the root's (radians^2), summed."""
    return pose[:, 3:].square().sum()


def temporal_loss(pose: Float[Tensor, "P 72"], previous: Float[Tensor, "P 72"]) -> Float[Tensor, ""]:
    """Squared change of the joint rotations but the root's from ``previous`` (radians^2), summed."""
    return (pose[:, 3:] - previous[:, 3:]).square().sum()


def betas_loss(betas: Float[Tensor, " S"]) -> Float[Tensor, ""]:
    """Squared shape coefficients, summed."""
    return betas.square().sum()
