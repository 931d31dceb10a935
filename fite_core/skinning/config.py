"""Configuration of the diffused skinning solve (paper Eq. 4-6) and its named presets.

The energy, per joint j, in unit-cube coordinates u = (x - cube corner) / side:

    E(w_j) = Σ_s α_s [ λ_p (w_j(p_s) - w_j^s)² + λ_g |∇_u w_j(p_s) - ∇_T w_j^s|² ]
             + λ_reg ∫_[0,1]³ |Δ_u w_j|² dV

How the weights relate to the reference (PoissonRecon's PointInterpolant, which also works in its
unit cube) and why they do not depend on the grid spacing:

* Surface terms. PointInterpolant sums its value and gradient terms over the input samples with
  unit weight each, and FITE's reference feeds it the body's vertices (SMPL: 6890). Here the
  surface terms are a quadrature of a surface integral: sample s stands for an area a_s of the
  surface (area A), and gets α_s = N_ref · a_s / A with N_ref = ``reference_sample_count``. So the
  total weight Σ α_s = N_ref is the reference's, whatever the number of our samples, and λ_p = 1000,
  λ_g = 0.05 mean what they mean there. Gradients are in unit-cube units (∇_u = side · ∇_x).
* Regulariser. ∫ |Δ_u w|² dV over the unit cube is discretised with the 7-point Laplacian at the
  grid nodes (spacing h_u = 1/R) and the volume element h_u³:
  h_u³ Σ_nodes |K0 w / h_u²|² = R · Σ_nodes |K0 w|². Halving the spacing doubles the per-node
  weight (∝ 1/h); the surface terms' per-sample weights stay the same. All three terms thus
  approximate resolution-independent integrals, and the same λ give consistent fields at 64³ and
  128³ (and on the coarse levels of the multigrid solver, which rediscretise the same energy).
* Normal offsets (beyond the paper, off in ``paper``-like configs with ``normal_offsets_m=()``):
  the gradient term makes the normal derivative vanish on the surface only; far from it the
  bi-Laplacian alone decides, and 5 cm out the weights drift by ~0.18 (L1) on the built-in body.
  Copies of the surface samples moved d along the normal, with the same targets and weight
  ``normal_offset_weight`` times the surface samples', ask for constancy along the normal off the
  surface too (kept only where no other body part is nearer: see
  :func:`fite_core.skinning.surface.normal_offset_samples`).
* Boundary: the Laplacian replicates the border nodes (zero normal difference at the cube faces),
  a natural, free-like boundary: nothing is imposed at the faces but flatness, matching the
  border-value query outside the cube.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from fite_core.errors import InvalidInputError

DEFAULT_MARGIN = 1.1
REFERENCE_VALUE_WEIGHT = 1000.0
REFERENCE_GRADIENT_WEIGHT = 0.05
REFERENCE_BILAPLACIAN_WEIGHT = 1.0
SMPL_VERTEX_COUNT = 6890
MIN_RESOLUTION = 16
DEFAULT_NORMAL_OFFSETS_M: tuple[float, ...] = (0.02, 0.04, 0.06)
DEFAULT_NORMAL_OFFSET_WEIGHT = 0.03
BYTES_PER_GIB = 1024**3


@dataclass(frozen=True)
class SolverSettings:
    """Settings of the multigrid-preconditioned conjugate-gradient solver.

    Attributes:
        coarsest_resolution: levels halve the resolution while it is even and above this; the
            coarsest level is solved directly (dense Cholesky up to 16³, else sparse LU).
        max_coarse_direct: refuse coarsest levels larger than this per axis (direct solve cost).
        smoothing_degree: degree of the Chebyshev (Jacobi-preconditioned) smoother, pre and post.
        chebyshev_ratio: the smoother damps eigenvalues of D⁻¹A in [λmax / ratio, λmax].
        power_iterations: power-iteration steps to estimate λmax of D⁻¹A per level.
        lambda_max_safety: λmax estimate x this factor (power iteration underestimates).
        fine_tolerance: finest-level PCG stops when every column's residual norm is below this
            fraction of its right-hand side's norm.
        level_tolerance: the same for the intermediate levels of the nested (coarse-to-fine) solve.
        max_fine_iterations: at most this many PCG iterations on the finest level.
        max_level_iterations: at most this many on each intermediate level.
        cubic_interpolation: carry solutions to the next finer level by tricubic interpolation
            (else trilinear) in the nested solve.
        refine_margin: the finest level is solved only in the box of the surface's cells grown
            by this many nodes (outside it the next-coarser solution, interpolated, is kept: the
            field is smooth there); ``None`` solves the finest level on the whole grid.
    """

    coarsest_resolution: int = 8
    max_coarse_direct: int = 24
    smoothing_degree: int = 2
    chebyshev_ratio: float = 20.0
    power_iterations: int = 12
    lambda_max_safety: float = 1.1
    fine_tolerance: float = 1e-3
    level_tolerance: float = 1e-3
    max_fine_iterations: int = 25
    max_level_iterations: int = 25
    cubic_interpolation: bool = True
    refine_margin: int | None = 8


@dataclass(frozen=True)
class SkinningConfig:
    """Configuration of :func:`fite_core.skinning.compute_diffused_skinning`.

    Attributes:
        resolution: grid nodes per axis (cell-centred nodes of a cube); presets 64 and 128.
        margin: cube side = largest extent of the canonical body's bounding box x margin.
        value_weight: λ_p, weight of the surface value term (reference: 1000).
        gradient_weight: λ_g, weight of the tangential-gradient term (reference: 0.05).
        bilaplacian_weight: λ_reg, weight of ∫|Δw|² (reference: 1).
        reference_sample_count: N_ref, the total weight of the surface terms (see module doc).
        num_surface_samples: random area-uniform surface samples (the body's vertices are added).
        include_vertices: also use every body vertex as a sample (weights exact there).
        normal_offsets_m: distances (metres) of the normal-offset sample layers; () for none.
        normal_offset_weight: factor on an offset layer's terms relative to the surface samples'.
        normal_offset_tolerance: an offset sample at distance d is dropped when the body is
            nearer than (1 - tolerance)·d (another part of the body is in the way).
        seed: seed of the surface sampling.
        num_threads: compute threads (``None``: all the machine offers).
        max_memory_gb: refuse a solve whose estimated peak memory exceeds this.
        normalise_eps: grid nodes whose clamped weights sum below this fall back to the
            nearest-surface-point weights (cannot happen for an exact solve; a safety net).
        solver: multigrid/CG settings.
    """

    resolution: int = 128
    margin: float = DEFAULT_MARGIN
    value_weight: float = REFERENCE_VALUE_WEIGHT
    gradient_weight: float = REFERENCE_GRADIENT_WEIGHT
    bilaplacian_weight: float = REFERENCE_BILAPLACIAN_WEIGHT
    reference_sample_count: int = SMPL_VERTEX_COUNT
    num_surface_samples: int = 200_000
    include_vertices: bool = True
    normal_offsets_m: tuple[float, ...] = DEFAULT_NORMAL_OFFSETS_M
    normal_offset_weight: float = DEFAULT_NORMAL_OFFSET_WEIGHT
    normal_offset_tolerance: float = 0.1
    seed: int = 0
    num_threads: int | None = None
    max_memory_gb: float = 6.0
    normalise_eps: float = 1e-6
    solver: SolverSettings = field(default_factory=SolverSettings)

    def __post_init__(self) -> None:
        object.__setattr__(self, "normal_offsets_m", tuple(float(d) for d in self.normal_offsets_m))
        if any(not d > 0.0 for d in self.normal_offsets_m):
            raise InvalidInputError(f"normal_offsets_m = {self.normal_offsets_m}", "positive distances in metres")
        if not 0.0 <= self.normal_offset_tolerance < 1.0:
            raise InvalidInputError(f"normal_offset_tolerance = {self.normal_offset_tolerance}", "a fraction in [0, 1)")
        if not self.margin >= 1.0:
            raise InvalidInputError(f"margin {self.margin}", "a cube margin >= 1.0 (1.1 by default)")
        for name in ("value_weight", "gradient_weight", "bilaplacian_weight", "normal_offset_weight"):
            if not getattr(self, name) >= 0.0:
                raise InvalidInputError(f"{name} = {getattr(self, name)}", "a weight >= 0")
        if self.bilaplacian_weight <= 0.0:
            raise InvalidInputError("bilaplacian_weight = 0", "a positive regulariser weight")
        if self.num_surface_samples < 0 or (self.num_surface_samples == 0 and not self.include_vertices):
            raise InvalidInputError(
                f"num_surface_samples = {self.num_surface_samples} with include_vertices={self.include_vertices}",
                "some surface samples: num_surface_samples > 0 or include_vertices",
            )

    def replace(self, **changes: Any) -> SkinningConfig:
        """A copy with some fields changed (``solver`` may be given as a dict of its fields)."""
        if isinstance(changes.get("solver"), dict):
            changes["solver"] = dataclasses.replace(self.solver, **changes["solver"])
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(data: dict[str, Any]) -> SkinningConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`InvalidInputError`."""
        data = dict(data)
        solver = data.pop("solver", {}) or {}
        known = {f.name for f in dataclasses.fields(SkinningConfig)}
        known_solver = {f.name for f in dataclasses.fields(SolverSettings)}
        unknown = sorted(set(data) - known) + sorted(f"solver.{k}" for k in set(solver) - known_solver)
        if unknown:
            raise InvalidInputError(f"unknown skinning config keys {unknown}", f"keys among {sorted(known)}")
        return SkinningConfig(**data, solver=SolverSettings(**solver))


SKINNING_PRESETS: dict[str, SkinningConfig] = {
    "64": SkinningConfig(resolution=64),
    "128": SkinningConfig(resolution=128),
}
"""Named presets: the grid resolution of the product (64³ fast, 128³ default)."""


def skinning_preset(name: str | int) -> SkinningConfig:
    """The preset called ``name`` ("64" or "128")."""
    key = str(name)
    if key not in SKINNING_PRESETS:
        raise InvalidInputError(f"unknown skinning preset {key!r}", f"one of {sorted(SKINNING_PRESETS)}")
    return SKINNING_PRESETS[key]
