"""Correspondence search: canonical candidates of posed points, and its two modes.

For a posed point x (scan translation removed), a canonical point p corresponds when the
forward skinning with the (fixed) diffused skinning field maps it onto x:

    LBS(p) = Σ_j w_j(p) T_j p = x,

with ``w = weights_fn(p)`` and ``T_j`` the rigid transforms from the canonical pose to the scan
pose. The search runs Broyden's method (:mod:`fite_core.template.broyden`) from one start per
initialisation bone b: the rigid inverse ``T_b^-1 x``. Rows (point x initialisation) are solved
in chunks of ``config.chunk_size`` to bound memory.

Starting inverse Jacobian (``config.jacobian_init``):
    ``"bone"`` (default): the inverse rotation of the initialising bone, i.e. the exact inverse
    Jacobian of LBS with the one-hot weight of that bone. It costs nothing, needs no gradient of
    the weight field (the real field is a trilinear grid, whose gradient is piecewise constant
    and noisy), and is exact where the start point lies deep in that bone's region; Broyden's
    updates learn the weight-gradient term where it is not. ``"finite_difference"``: the inverse
    of a central-difference Jacobian of the full LBS map at the start (6 extra weight look-ups
    per row); kept for comparison (see the tests and the benchmark).

Repeats: several starts often converge to the same root; with ``config.merge_distance > 0``
(default 1 mm) only the most accurate of them stays valid, so the network is evaluated once per root
(several times fewer evaluations in training) and the soft blend weighs distinct roots, not starts.

Gradients: the candidates are computed under ``torch.no_grad`` and depend on no trainable
parameter (the skinning field is fixed), so they carry no gradient; the loss is obtained by
evaluating the occupancy network *at* the candidates (:mod:`fite_core.template.aggregation`).
This is also why they can be cached.

The two modes of using it in training (``recompute``, ``cached``) are in
:mod:`fite_core.template.correspondence_modes`, above the training samples that carry the cache.

Dimension legend: B batch (scans), N posed points, I initialisations, J joints, S scans,
R rows (points x initialisations of a chunk), A active rows.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor

from fite_core.body.joints import POSE_DIM
from fite_core.body.lbs import relative_transforms, skin_points
from fite_core.errors import InvalidInputError, ShapeError
from fite_core.template.broyden import BroydenResult, broyden_solve, broyden_solve_reference
from fite_core.template.config import JACOBIAN_FINITE_DIFFERENCE, CorrespondenceConfig

if TYPE_CHECKING:
    from fite_core.body.model import BodyModel

log = logging.getLogger(__name__)

WeightsFn = Callable[[Float[Tensor, "... 3"]], Float[Tensor, "... J"]]
"""Skinning weights at canonical points, e.g. ``SkinningField.query``."""

Solver = Callable[..., BroydenResult]

SINGULAR_DET = 1e-8
"""Finite-difference Jacobians with ``|det|`` below this fall back to the bone's inverse rotation."""


@dataclass(frozen=True)
class Correspondences:
    """Canonical candidates of posed points.

    Attributes:
        candidates: canonical point found from each initialisation (best iterate).
        valid: converged (residual below the tolerance), inside the field's cube if one was given,
            and not a repeat of an earlier valid candidate of the same point (``merge_distance``).
        residual_norm: ``|LBS(candidate) - x|`` in metres.
        steps: Broyden steps taken.
    """

    candidates: Float[Tensor, "B N I 3"]
    valid: Bool[Tensor, "B N I"]
    residual_norm: Float[Tensor, "B N I"]
    steps: Int[Tensor, "B N I"]

    @property
    def has_candidate(self) -> Bool[Tensor, "B N"]:
        """Points with at least one valid candidate."""
        return self.valid.any(-1)

    def select(self, rows: Int[Tensor, " K"]) -> Correspondences:
        """The rows (batch entries) ``rows``."""
        return Correspondences(self.candidates[rows], self.valid[rows], self.residual_norm[rows], self.steps[rows])

    def to(self, device: str | torch.device) -> Correspondences:
        return Correspondences(
            self.candidates.to(device), self.valid.to(device), self.residual_norm.to(device), self.steps.to(device)
        )


# ---------------------------------------------------------------------------------------- maths


def skin_with_field(
    points: Float[Tensor, "B N 3"], weights_fn: WeightsFn, transforms: Float[Tensor, "B J 4 4"]
) -> Float[Tensor, "B N 3"]:
    """Forward LBS of canonical points with the weights of the field at those points."""
    return skin_points(points, weights_fn(points), transforms)


def _skin_rows(
    points: Float[Tensor, "A 3"],
    batch: Int[Tensor, " A"],
    weights_fn: WeightsFn,
    affine: Float[Tensor, "B J 12"],
) -> Float[Tensor, "A 3"]:
    """Forward LBS of rows that each belong to batch entry ``batch[a]`` (sorted ascending)."""
    if points.shape[0] == 0:
        return points.clone()
    weights = weights_fn(points)
    counts = torch.bincount(batch, minlength=affine.shape[0]).tolist()
    blended = torch.cat([w @ affine[k] for k, w in enumerate(weights.split(counts)) if w.shape[0] > 0])
    m = blended.reshape(-1, 3, 4)
    return (m[..., :3] @ points[..., None])[..., 0] + m[..., 3]


def start_points(
    points: Float[Tensor, "B N 3"], transforms: Float[Tensor, "B J 4 4"], bones: Sequence[int]
) -> Float[Tensor, "B N I 3"]:
    """Rigid inverses ``T_b^-1 x`` for each initialisation bone b."""
    inv = torch.linalg.inv(transforms[:, list(bones)])  # B I 4 4
    rot, trans = inv[:, None, :, :3, :3], inv[:, None, :, :3, 3]
    return (rot @ points[:, :, None, :, None])[..., 0] + trans


def bone_inverse_jacobians(transforms: Float[Tensor, "B J 4 4"], bones: Sequence[int]) -> Float[Tensor, "B I 3 3"]:
    """Inverse Jacobian of LBS with one-hot weights of each bone: the inverse of its linear part."""
    return torch.linalg.inv(transforms[:, list(bones), :3, :3])


def finite_difference_jacobians(
    skin_fn: Callable[[Float[Tensor, "R 3"]], Float[Tensor, "R 3"]], points: Float[Tensor, "R 3"], step: float
) -> Float[Tensor, "R 3 3"]:
    """Central-difference Jacobian ``d skin / d p`` (columns = partial derivatives), one call of ``skin_fn``."""
    eye = torch.eye(3, dtype=points.dtype, device=points.device) * step
    shifted = torch.cat([points[None] + eye[:, None], points[None] - eye[:, None]])  # 6 R 3
    q = skin_fn(shifted.reshape(-1, 3)).reshape(6, -1, 3)
    return ((q[:3] - q[3:]) / (2.0 * step)).permute(1, 2, 0)


def duplicate_candidates(
    candidates: Float[Tensor, "B N I 3"],
    valid: Bool[Tensor, "B N I"],
    residual_norm: Float[Tensor, "B N I"],
    distance: float,
) -> Bool[Tensor, "B N I"]:
    """Valid candidates within ``distance`` of a better valid candidate of the same point.

    "Better": a lower residual norm (ties: the earlier start), so each cluster of repeats keeps
    its most accurate member.
    """
    num = candidates.shape[-2]
    close = (candidates[..., :, None, :] - candidates[..., None, :, :]).norm(dim=-1) < distance  # ... I I
    r_i, r_k = residual_norm[..., :, None], residual_norm[..., None, :]
    earlier = torch.ones(num, num, dtype=torch.bool, device=candidates.device).tril(-1)  # [i, k]: k < i
    better = (r_k < r_i) | ((r_k == r_i) & earlier)
    return valid & (close & better & valid[..., None, :]).any(-1)


def inside_bounds(points: Float[Tensor, "... 3"], bounds: Float[Tensor, "2 3"]) -> Bool[Tensor, "..."]:
    """Whether each point lies in the axis-aligned box ``bounds = [min, max]`` (inclusive)."""
    return ((points >= bounds[0]) & (points <= bounds[1])).all(-1)


def pose_transforms(
    body: BodyModel, poses: Float[np.ndarray, "S 72"] | Tensor, canonical_pose: Float[np.ndarray, " 72"] | Tensor
) -> Float[Tensor, "S J 4 4"]:
    """Transforms from the canonical pose to each pose (no translation), for :class:`CorrespondenceProvider`."""
    poses_t = torch.as_tensor(np.asarray(poses), dtype=torch.float32).reshape(-1, POSE_DIM)
    canon = torch.as_tensor(np.asarray(canonical_pose), dtype=torch.float32).reshape(1, POSE_DIM)
    target = body.pose(poses_t, use_pose_blendshapes=False).transforms
    source = body.pose(canon, use_pose_blendshapes=False).transforms.expand_as(target)
    return relative_transforms(source, target)


# ---------------------------------------------------------------------------------------- search


def _check_inputs(points: Tensor, transforms: Tensor, config: CorrespondenceConfig, bounds: Tensor | None) -> None:
    if points.ndim != 3 or points.shape[2] != 3:
        raise ShapeError(f"points have shape {tuple(points.shape)}", accepted="B x N x 3 posed points")
    if transforms.ndim != 4 or transforms.shape[0] != points.shape[0] or transforms.shape[2:] != (4, 4):
        raise ShapeError(
            f"transforms have shape {tuple(transforms.shape)} for points {tuple(points.shape)}",
            accepted=f"{points.shape[0]} x J x 4 x 4 (one set of joint transforms per batch entry)",
        )
    num_joints = transforms.shape[1]
    if max(config.init_bones) >= num_joints:
        raise InvalidInputError(
            f"init_bones {config.init_bones} for {num_joints} joints", f"joint indices below {num_joints}"
        )
    if bounds is not None and bounds.shape != (2, 3):
        raise ShapeError(f"bounds have shape {tuple(bounds.shape)}", accepted="2 x 3 (min corner, max corner)")


def search_correspondences(
    points: Float[Tensor, "B N 3"],
    transforms: Float[Tensor, "B J 4 4"],
    weights_fn: WeightsFn,
    config: CorrespondenceConfig | None = None,
    bounds: Float[Tensor, "2 3"] | None = None,
    solver: Solver = broyden_solve,
) -> Correspondences:
    """Canonical candidates of posed points (translation removed), one per initialisation bone.

    Args:
        points: posed points.
        transforms: canonical-to-posed joint transforms of each batch entry (no translation).
        weights_fn: skinning weights of the fixed field at canonical points.
        config: bones, steps, tolerance, chunk size, Jacobian start.
        bounds: the field's canonical cube ``[min, max]``; candidates outside are not valid.
        solver: :func:`broyden_solve` (fast) or :func:`broyden_solve_reference` (slow, clear).
    """
    cfg = config or CorrespondenceConfig()
    _check_inputs(points, transforms, cfg, bounds)
    batch, num_points = points.shape[:2]
    num_inits = cfg.num_inits
    with torch.no_grad():
        points = points.detach()
        transforms = transforms.detach().to(points.dtype)
        affine = transforms[..., :3, :].reshape(batch, transforms.shape[1], 12)
        starts = start_points(points, transforms, cfg.init_bones).reshape(batch * num_points, num_inits, 3)
        bone_h = bone_inverse_jacobians(transforms, cfg.init_bones)  # B I 3 3
        flat_x = points.reshape(batch * num_points, 3)
        flat_b = torch.arange(batch, device=points.device).repeat_interleave(num_points)
        per_chunk = max(1, cfg.chunk_size // num_inits)
        results = []
        for lo in range(0, batch * num_points, per_chunk):
            hi = min(lo + per_chunk, batch * num_points)
            row_b = flat_b[lo:hi].repeat_interleave(num_inits)
            target = flat_x[lo:hi].repeat_interleave(num_inits, 0)

            def residual(rows: Tensor, p: Tensor, row_b: Tensor = row_b, target: Tensor = target) -> Tensor:
                return _skin_rows(p, row_b[rows], weights_fn, affine) - target[rows]

            start = starts[lo:hi].reshape(-1, 3)
            h0 = bone_h[flat_b[lo:hi]].reshape(-1, 3, 3)
            if cfg.jacobian_init == JACOBIAN_FINITE_DIFFERENCE:
                h0 = _finite_difference_start(start, row_b, weights_fn, affine, cfg.fd_step, h0)
            results.append(solver(residual, start, h0, cfg.max_steps, cfg.tolerance))
        shape = (batch, num_points, num_inits)
        candidates = torch.cat([r.points for r in results]).reshape(*shape, 3)
        residual_norm = torch.cat([r.residual_norm for r in results]).reshape(shape)
        valid = torch.cat([r.converged for r in results]).reshape(shape)
        steps = torch.cat([r.steps for r in results]).reshape(shape)
        if bounds is not None:
            valid = valid & inside_bounds(candidates, bounds.to(candidates))
        if cfg.merge_distance > 0:
            parts = zip(
                candidates.reshape(-1, num_inits, 3).split(per_chunk),
                valid.reshape(-1, num_inits).split(per_chunk),
                residual_norm.reshape(-1, num_inits).split(per_chunk),
                strict=True,
            )
            dup = torch.cat([duplicate_candidates(c, v, r, cfg.merge_distance) for c, v, r in parts])
            valid = valid & ~dup.reshape(shape)
    log.debug(
        "correspondences: %d points x %d inits, %.1f%% valid, mean %.1f steps",
        batch * num_points,
        num_inits,
        100.0 * float(valid.float().mean()),
        float(steps.float().mean()),
    )
    return Correspondences(candidates=candidates, valid=valid, residual_norm=residual_norm, steps=steps)


def _finite_difference_start(
    start: Tensor, row_b: Tensor, weights_fn: WeightsFn, affine: Tensor, step: float, fallback: Tensor
) -> Tensor:
    rows6 = row_b.repeat(6)
    order = torch.argsort(rows6, stable=True)
    inverse_order = torch.argsort(order)

    def skin(p: Tensor) -> Tensor:  # rows of the 6 shifted copies, sorted by batch entry for _skin_rows
        return _skin_rows(p[order], rows6[order], weights_fn, affine)[inverse_order]

    jac = finite_difference_jacobians(skin, start, step)
    det = torch.linalg.det(jac)
    ok = torch.isfinite(det) & (det.abs() > SINGULAR_DET)
    safe = torch.where(ok[:, None, None], jac, torch.eye(3, dtype=jac.dtype, device=jac.device).expand_as(jac))
    return torch.where(ok[:, None, None], torch.linalg.inv(safe), fallback)


def search_correspondences_reference(
    points: Float[Tensor, "B N 3"],
    transforms: Float[Tensor, "B J 4 4"],
    weights_fn: WeightsFn,
    config: CorrespondenceConfig | None = None,
    bounds: Float[Tensor, "2 3"] | None = None,
) -> Correspondences:
    """:func:`search_correspondences` with the one-row-at-a-time solver (slow; a few points only)."""
    return search_correspondences(points, transforms, weights_fn, config, bounds, solver=broyden_solve_reference)


@dataclass(frozen=True)
class CorrespondenceSearch:
    """The search with its fixed inputs: the weight field, its cube and the config."""

    weights_fn: WeightsFn
    config: CorrespondenceConfig
    bounds: Float[Tensor, "2 3"] | None = None

    def __call__(self, points: Float[Tensor, "B N 3"], transforms: Float[Tensor, "B J 4 4"]) -> Correspondences:
        return search_correspondences(points, transforms, self.weights_fn, self.config, self.bounds)
