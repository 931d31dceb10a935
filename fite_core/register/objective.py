"""One scan's fitting problem and its objective: the terms of :mod:`fite_core.register.losses`, weighted.

Dimension legend: M scan points read by the fit, K body points posed, S shape coefficients.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float
from scipy.spatial import cKDTree
from torch import Tensor

from fite_core.register import losses
from fite_core.register.config import LossWeights, RegisterConfig
from fite_core.register.frame import ScanShape, scan_shape
from fite_core.register.inputs import RegisterScan
from fite_core.register.limits import joint_limits
from fite_core.register.posing import BodySubset, pose_subset
from fite_core.register.sdf import SDFGrid, build_sdf_grid, sample_sdf


@dataclass(frozen=True, eq=False)
class ScanProblem:
    """What the fit of one scan reads, computed once per scan.

    Attributes:
        name: the scan's name.
        grid: the scan's signed-distance grid.
        points: the scan points the scan-to-body term reads (a fixed subset).
        shape: the scan's height, principal axes and arm span.
        tree: a KD-tree of ``points``.
    """

    name: str
    grid: SDFGrid
    points: Float[Tensor, "M 3"]
    shape: ScanShape
    tree: cKDTree


def scan_problem(scan: RegisterScan, config: RegisterConfig, device: str = "cpu") -> ScanProblem:
    """The grid and point subset of ``scan`` (seeded by ``config.optim.seed``)."""
    prep = config.prep
    grid = build_sdf_grid(scan.points, scan.normals, prep.sdf_voxel_m, prep.sdf_margin_m, prep.sdf_neighbours)
    rng = np.random.default_rng(config.optim.seed)
    count = min(prep.fit_points, len(scan.points))
    pick = rng.choice(len(scan.points), size=count, replace=False)
    points = torch.as_tensor(scan.points[pick], dtype=torch.float32, device=device)
    return ScanProblem(scan.name, grid.to(device), points, scan_shape(scan.points), cKDTree(scan.points[pick]))


@dataclass(frozen=True)
class Terms:
    """The objective's weighted terms at one step (floats, for reports)."""

    total: float
    outside: float
    scan_to_body: float
    prior: float


class Objective:
    """The weighted sum of the terms for a batch of one scan's parameters.

    Args:
        sub: the body at the posed subset.
        problem: the scan.
        weights: the terms' weights.
    """

    def __init__(self, sub: BodySubset, problem: ScanProblem, weights: LossWeights) -> None:
        self.sub = sub
        self.problem = problem
        self.weights = weights
        lo, hi = joint_limits()
        device = problem.points.device
        self.lower = torch.as_tensor(lo, dtype=torch.float32, device=device)
        self.upper = torch.as_tensor(hi, dtype=torch.float32, device=device)
        self._nearest: Tensor | None = None
        self._scan_nearest: Tensor | None = None

    def __call__(
        self,
        pose: Float[Tensor, "1 72"],
        transl: Float[Tensor, "1 3"],
        betas: Float[Tensor, " S"] | None = None,
        previous: Float[Tensor, "1 72"] | None = None,
        scale: float | None = None,
        body_to_scan: float = 0.0,
        outside_scale: float = 1.0,
        refresh: bool = True,
    ) -> tuple[Tensor, Terms]:
        """The objective and its terms; ``scale``: the robust scale (default: the final one);
        ``body_to_scan``: the weight of the body-to-scan term (0: left out); ``outside_scale``: a factor on
        the outside term's weight; ``refresh``: find the nearest-point correspondences again (else the
        last call's are used: they move little between steps)."""
        w = self.weights
        scale = w.robust_scale_m if scale is None else scale
        posed = pose_subset(self.sub, pose, transl, betas)
        pts, nrm = posed.points[0], posed.normals[0]
        outside = losses.outside_loss(sample_sdf(self.problem.grid, pts))
        if refresh or self._nearest is None:
            self._nearest = losses.nearest_indices(self.problem.points, pts)
        nearest = self._nearest
        s2b = losses.scan_to_body_loss(self.problem.points, pts, nrm, nearest, scale, w.cloth_offset_m, w.robust_cutoff)
        prior = w.joint_limits * losses.joint_limit_loss(pose, self.lower, self.upper)
        prior = prior + w.pose_l2 * losses.pose_l2_loss(pose)
        if previous is not None:
            prior = prior + w.temporal * losses.temporal_loss(pose, previous)
        if betas is not None:
            prior = prior + w.betas * losses.betas_loss(betas)
        total = outside_scale * w.outside * outside + w.scan_to_body * s2b + prior
        if body_to_scan > 0:
            if refresh or self._scan_nearest is None:
                self._scan_nearest = losses.scan_nearest_indices(pts, self.problem.tree)
            near = self.problem.points[self._scan_nearest]
            total = total + body_to_scan * (pts - near).square().sum(-1).mean()
        with torch.no_grad():
            terms = Terms(float(total), float(w.outside * outside), float(w.scan_to_body * s2b), float(prior))
        return total, terms
