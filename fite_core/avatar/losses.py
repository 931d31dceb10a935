"""Stage two's losses (paper Eq. 10-13) with the weights of :class:`~fite_core.avatar.config.LossConfig`.

Terms, averaged as the reference (and POP) average them: the two Chamfer terms are means over
points of a per-point squared distance; the normal, residual, correction and feature terms are
means over *every element* (points x 3 components, or points x C_geom), not sums over x, y, z
(a sum would weigh them 3x more than the paper's weights mean). B poses are averaged too.

- ``point_to_plane``: pred -> GT, mean over points of ``((q_k - x_nn(k)) · n_nn(k))²`` with x_nn
  the nearest GT point of q_k and n_nn its normal (metres²);
- ``point_to_point``: GT -> pred, mean over points of ``|x_i - q_nn(i)|²`` with q_nn the nearest
  predicted point (metres²);
- ``normal``: mean over points and components of ``|n_k - n_nn(k)|`` (the reference's
  ``F.l1_loss(..., reduction="mean")``) to the nearest GT point's normal;
- ``residual``: mean over points and components of ``r_k²`` (posed, scaled residuals, metres²);
- ``correction``: mean over points and components of ``c_k²`` (template corrections, metres²);
- ``geom``: mean of ``g²`` over all entries of the geometric features used.

The old averaging (sum over x, y, z) is exactly this one with the normal, residual and
correction weights x 3; ``bench/bench_loss_averaging.py`` measures both on a small run.

Nearest neighbours come from :mod:`fite_core.avatar.nearest` (indices without gradient, then a
differentiable gather). :func:`chamfer_terms` is the data part; :func:`avatar_loss` adds the
regularisers and weights, with the normal and residual weights of the current step passed in (see
:meth:`LossConfig.normal_weight_at` and :meth:`LossConfig.residual_weight_at`).

Dimension legend: B batch (poses), N predicted points, M ground-truth points, G C_geom.
"""

from __future__ import annotations

from dataclasses import dataclass

from jaxtyping import Float
from torch import Tensor

from fite_core.avatar.config import LossConfig
from fite_core.avatar.model import AvatarOutput
from fite_core.avatar.nearest import DEFAULT_CHUNK, gather_points, nearest_indices
from fite_core.errors import ShapeError


@dataclass(frozen=True)
class ChamferTerms:
    """Unweighted data terms (tensors, differentiable)."""

    point_to_plane: Tensor
    point_to_point: Tensor
    normal: Tensor


@dataclass(frozen=True)
class LossTerms:
    """Weighted total (differentiable) and every unweighted term as a float, for reporting."""

    total: Tensor
    point_to_plane: float
    point_to_point: float
    normal: float
    residual: float
    correction: float
    geom: float
    normal_weight: float
    residual_weight: float

    def as_dict(self) -> dict[str, float]:
        return {
            "total": float(self.total.detach()),
            "point_to_plane": self.point_to_plane,
            "point_to_point": self.point_to_point,
            "normal": self.normal,
            "residual": self.residual,
            "correction": self.correction,
            "geom": self.geom,
            "normal_weight": self.normal_weight,
            "residual_weight": self.residual_weight,
        }


def _check_cloud(name: str, t: Tensor, batch: int | None = None) -> None:
    if t.ndim != 3 or t.shape[2] != 3 or (batch is not None and t.shape[0] != batch):
        want = f"{batch} x M x 3" if batch is not None else "B x M x 3"
        raise ShapeError(f"{name} has shape {tuple(t.shape)}", accepted=want)


def chamfer_terms(
    pred_points: Float[Tensor, "B N 3"],
    pred_normals: Float[Tensor, "B N 3"],
    gt_points: Float[Tensor, "B M 3"],
    gt_normals: Float[Tensor, "B M 3"],
    method: str = "auto",
    chunk_size: int = DEFAULT_CHUNK,
) -> ChamferTerms:
    """Point-to-plane (pred -> GT), point-to-point (GT -> pred) and normal L1 (pred -> GT) terms."""
    _check_cloud("pred_points", pred_points)
    b = pred_points.shape[0]
    _check_cloud("gt_points", gt_points, b)
    if pred_normals.shape != pred_points.shape or gt_normals.shape != gt_points.shape:
        raise ShapeError(
            f"normals {tuple(pred_normals.shape)} / {tuple(gt_normals.shape)} for points "
            f"{tuple(pred_points.shape)} / {tuple(gt_points.shape)}",
            accepted="one normal per point, same shapes as the points",
        )
    to_gt = nearest_indices(pred_points, gt_points, method, chunk_size)
    to_pred = nearest_indices(gt_points, pred_points, method, chunk_size)
    near_gt = gather_points(gt_points, to_gt)
    near_gt_n = gather_points(gt_normals, to_gt)
    p2plane = (((pred_points - near_gt) * near_gt_n).sum(-1) ** 2).mean()
    p2p = ((gt_points - gather_points(pred_points, to_pred)) ** 2).sum(-1).mean()
    normal = (pred_normals - near_gt_n).abs().mean()
    return ChamferTerms(point_to_plane=p2plane, point_to_point=p2p, normal=normal)


def avatar_loss(
    output: AvatarOutput,
    geom: Float[Tensor, "N G"],
    gt_points: Float[Tensor, "B M 3"],
    gt_normals: Float[Tensor, "B M 3"],
    config: LossConfig,
    normal_weight: float | None = None,
    method: str = "auto",
    residual_weight: float | None = None,
) -> LossTerms:
    """Weighted loss of one batch; ``normal_weight`` defaults to ``config.normal`` and ``residual_weight``
    to ``config.residual`` (pass ``config.normal_weight_at(step, total)`` and
    ``config.residual_weight_at(step, total)`` to follow the schedules)."""
    data = chamfer_terms(output.points, output.normals, gt_points, gt_normals, method)
    residual = (output.residuals**2).mean()
    correction = (output.corrections**2).mean()
    geom_reg = (geom**2).mean()
    w_normal = config.normal if normal_weight is None else normal_weight
    w_residual = config.residual if residual_weight is None else residual_weight
    total = (
        config.point_to_plane * data.point_to_plane
        + config.point_to_point * data.point_to_point
        + w_normal * data.normal
        + w_residual * residual
        + config.correction * correction
        + config.geom * geom_reg
    )
    return LossTerms(
        total=total,
        point_to_plane=float(data.point_to_plane.detach()),
        point_to_point=float(data.point_to_point.detach()),
        normal=float(data.normal.detach()),
        residual=float(residual.detach()),
        correction=float(correction.detach()),
        geom=float(geom_reg.detach()),
        normal_weight=float(w_normal),
        residual_weight=float(w_residual),
    )


def total_from_terms(terms: LossTerms, config: LossConfig) -> float:
    """The weighted total recomputed from the reported terms (a check of the bookkeeping)."""
    return (
        config.point_to_plane * terms.point_to_plane
        + config.point_to_point * terms.point_to_point
        + terms.normal_weight * terms.normal
        + terms.residual_weight * terms.residual
        + config.correction * terms.correction
        + config.geom * terms.geom
    )


__all__ = ["ChamferTerms", "LossTerms", "avatar_loss", "chamfer_terms", "total_from_terms"]
