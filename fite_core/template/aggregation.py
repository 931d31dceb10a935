"""Occupancy of posed points from the occupancy of their canonical candidates.

A posed point may have several valid canonical candidates (where body parts touch) or none.

Training (:func:`soft_blend`): with per-candidate probabilities ``p_i = sigmoid(logit_i)``, the
point's probability is ``Σ_i a_i p_i`` with ``a = softmax(s · p)`` over the valid candidates only
(``s = blend_sharpness``, 5 in the reference): a soft maximum that still sends a gradient to every
valid candidate. Evaluation (:func:`max_logit`): the largest logit over the valid candidates.

Points without any valid candidate: their value is set to "outside" (probability 0, logit -inf,
:data:`NO_CANDIDATE_LOGIT`) and ``has_candidate`` is False; :func:`masked_bce` leaves them out
of the loss (they carry no information about the canonical shape).

Gradients flow only through the network evaluated at the candidates; the candidates
themselves are constants (see :mod:`fite_core.template.correspondence`).

Dimension legend: B batch, N posed points, I candidates per point, M valid candidates in all.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor

from fite_core.errors import ShapeError
from fite_core.template.config import AggregationConfig
from fite_core.template.network import OccupancyNetwork

NO_CANDIDATE_LOGIT = float("-inf")


@dataclass(frozen=True)
class AggregatedOccupancy:
    """Per-point result of an aggregation.

    Attributes:
        value: probability (:func:`soft_blend`) or logit (:func:`max_logit`) of each posed point.
        has_candidate: whether the point had a valid candidate (else ``value`` means "outside").
    """

    value: Float[Tensor, "B N"]
    has_candidate: Bool[Tensor, "B N"]


def _check(logits: Tensor, valid: Tensor) -> None:
    if logits.ndim != 3 or logits.shape != valid.shape:
        raise ShapeError(
            f"logits {tuple(logits.shape)} and valid mask {tuple(valid.shape)}",
            accepted="both B x N x I (one value per candidate)",
        )


def candidate_logits(
    network: OccupancyNetwork,
    candidates: Float[Tensor, "B N I 3"],
    valid: Bool[Tensor, "B N I"],
    pose: Float[Tensor, "B 72"],
) -> Float[Tensor, "B N I"]:
    """Network logits at the valid candidates only (the others get :data:`NO_CANDIDATE_LOGIT`)."""
    if candidates.ndim != 4 or candidates.shape[:3] != valid.shape or candidates.shape[-1] != 3:
        raise ShapeError(
            f"candidates {tuple(candidates.shape)} and valid mask {tuple(valid.shape)}",
            accepted="candidates B x N x I x 3 and a B x N x I mask",
        )
    batch_of = torch.nonzero(valid)[:, 0]
    code = network.embed_pose(pose)[batch_of]  # M E
    logits = network.decode(candidates[valid], code)
    out = logits.new_full(valid.shape, NO_CANDIDATE_LOGIT)
    out[valid] = logits
    return out


def candidate_logits_dense(
    network: OccupancyNetwork,
    candidates: Float[Tensor, "B N I 3"],
    valid: Bool[Tensor, "B N I"],
    pose: Float[Tensor, "B 72"],
) -> Float[Tensor, "B N I"]:
    """Reference of :func:`candidate_logits`: evaluate every candidate, then mask."""
    logits = network(candidates, pose)
    return torch.where(valid, logits, torch.full_like(logits, NO_CANDIDATE_LOGIT))


def soft_blend(
    logits: Float[Tensor, "B N I"], valid: Bool[Tensor, "B N I"], sharpness: float = AggregationConfig.blend_sharpness
) -> AggregatedOccupancy:
    """Training aggregation: ``Σ softmax(s p)_i p_i`` over valid candidates (probability 0 if none)."""
    _check(logits, valid)
    zero = torch.zeros_like(logits)
    prob = torch.where(valid, torch.sigmoid(torch.where(valid, logits, zero)), zero)
    # p is in [0, 1], so exp(s p) cannot overflow; invalid candidates get weight 0.
    weight = torch.where(valid, torch.exp(sharpness * prob), zero)
    total = weight.sum(-1)
    has = valid.any(-1)
    blended = (weight * prob).sum(-1) / torch.where(has, total, torch.ones_like(total))
    return AggregatedOccupancy(value=blended, has_candidate=has)


def max_logit(logits: Float[Tensor, "B N I"], valid: Bool[Tensor, "B N I"]) -> AggregatedOccupancy:
    """Evaluation aggregation: the largest logit over valid candidates (-inf if none)."""
    _check(logits, valid)
    masked = torch.where(valid, logits, torch.full_like(logits, NO_CANDIDATE_LOGIT))
    return AggregatedOccupancy(value=masked.max(-1).values, has_candidate=valid.any(-1))


def masked_bce(
    prob: Float[Tensor, "B N"], labels: Float[Tensor, "B N"], mask: Bool[Tensor, "B N"]
) -> Float[Tensor, ""]:
    """Mean binary cross-entropy over the masked points (0 with a gradient path if none)."""
    if prob.shape != labels.shape or prob.shape != mask.shape:
        raise ShapeError(
            f"prob {tuple(prob.shape)}, labels {tuple(labels.shape)}, mask {tuple(mask.shape)}",
            accepted="three tensors of the same B x N shape",
        )
    if not bool(mask.any()):
        return prob.sum() * 0.0
    return F.binary_cross_entropy(prob[mask], labels[mask])


def training_occupancy(
    network: OccupancyNetwork,
    candidates: Float[Tensor, "B N I 3"],
    valid: Bool[Tensor, "B N I"],
    pose: Float[Tensor, "B 72"],
    config: AggregationConfig | None = None,
) -> AggregatedOccupancy:
    """Probabilities of posed points for the training loss: network at the candidates, then :func:`soft_blend`."""
    cfg = config or AggregationConfig()
    return soft_blend(candidate_logits(network, candidates, valid, pose), valid, cfg.blend_sharpness)


def evaluation_logits(
    network: OccupancyNetwork,
    candidates: Float[Tensor, "B N I 3"],
    valid: Bool[Tensor, "B N I"],
    pose: Float[Tensor, "B 72"],
) -> AggregatedOccupancy:
    """Logits of posed points at evaluation: network at the candidates, then :func:`max_logit`."""
    return max_logit(candidate_logits(network, candidates, valid, pose), valid)
