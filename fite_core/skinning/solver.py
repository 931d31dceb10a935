"""Diffused skinning (paper Eq. 4-6): the fast solve.

:func:`compute_diffused_skinning` poses the body in the canonical pose, samples its surface
(vertices plus area-uniform random points, each with its barycentric weights and tangential
weight gradient), builds the level systems of :mod:`fite_core.skinning.system` on a hierarchy of
grids and solves all joints together with :class:`fite_core.skinning.multigrid.Multigrid`.
Then every value is clamped to [0, 1] and each node's weights are divided by their sum. Nodes
whose clamped weights sum to (almost) zero take the weights of the nearest surface point
(an exact solve sums to one everywhere, as the data sum to one and their gradients to zero, so
this only guards against a badly converged solve).

Measured on the built-in default body (bench/bench_skinning.py, 2 shared cores, median of 3):
64³ in about 3.5 s and 128³ in about 13 s for all 24 joints, peak RSS 0.8 and 1.6 GiB; the
reference PointInterpolant takes about 36 s and 40 s. The very first run after an install also
compiles the numba kernels (cached on disk afterwards).

Dimension legend: R resolution, J joints, N nodes.
"""

from __future__ import annotations

import logging
import resource
import time
from dataclasses import dataclass

import numpy as np

from fite_core.body.canonical import CanonicalBody, pose_canonical
from fite_core.body.model import BodyModel
from fite_core.errors import ResourceLimitError
from fite_core.progress import NULL_PROGRESS, Progress
from fite_core.skinning import kernels
from fite_core.skinning.config import BYTES_PER_GIB, MIN_RESOLUTION, SkinningConfig
from fite_core.skinning.field import SkinningField
from fite_core.skinning.grid import GridCube, cube_around
from fite_core.skinning.multigrid import (
    Multigrid,
    PCGResult,
    estimated_peak_bytes,
    expected_fine_iterations,
    interpolate_full,
    level_resolutions,
)
from fite_core.skinning.reference import nearest_point_skinning
from fite_core.skinning.surface import SurfaceSamples, check_body, normal_offset_samples, sample_surface
from fite_core.skinning.system import LevelSystem, build_level, coarse_frame, crop_level

log = logging.getLogger(__name__)

STAGE_SETUP = "skinning.setup"
STAGE_SOLVE = "skinning.solve"
_KIB = 1024


@dataclass(frozen=True)
class SolveInfo:
    """Figures of one solve.

    Attributes:
        seconds: wall time of the whole computation (setup + solve + post-processing).
        setup_seconds: sampling and assembly of every level.
        solve_seconds: the multigrid/CG solve.
        levels: resolutions of the hierarchy, finest first.
        fine_iterations: PCG iterations on the finest level.
        fine_residual: largest relative residual (over joints) at the end.
        sum_error_before_clamp: largest |Σ_j w_j - 1| of the raw solution (solver accuracy).
        fallback_nodes: nodes that took the nearest-point weights (clamped sum ~ 0).
        samples: surface samples used.
        peak_rss_mb: the process's peak resident memory so far, MiB.
    """

    seconds: float
    setup_seconds: float
    solve_seconds: float
    levels: tuple[int, ...]
    fine_iterations: int
    fine_residual: float
    sum_error_before_clamp: float
    fallback_nodes: int
    samples: int
    peak_rss_mb: float

    def to_dict(self) -> dict[str, float | int | list[int]]:
        d = dict(self.__dict__)
        d["levels"] = list(self.levels)
        return d


def check_resources(config: SkinningConfig, num_joints: int, num_samples: int) -> None:
    """Refuse resolutions below the minimum, ones that cannot be coarsened, and ones that need too much memory."""
    r = config.resolution
    need = estimated_peak_bytes(max(r, 2), num_joints, config.solver, num_samples)
    need_gb = need / BYTES_PER_GIB
    if r < MIN_RESOLUTION:
        raise ResourceLimitError(
            f"skinning resolution {r} is below the minimum {MIN_RESOLUTION} (it would need {need_gb:.2f} GiB)",
            f"a resolution >= {MIN_RESOLUTION}, e.g. the presets 64 or 128",
        )
    levels = level_resolutions(r, config.solver)
    if levels[-1] > config.solver.max_coarse_direct:
        raise ResourceLimitError(
            f"skinning resolution {r} halves down to {levels[-1]} only, too large for the direct coarse solve",
            f"R = m x 2^k with m <= {config.solver.max_coarse_direct} (e.g. 48, 64, 96, 128, 192, 256)",
        )
    if need_gb > config.max_memory_gb:
        raise ResourceLimitError(
            f"skinning resolution {r} would need about {need_gb:.1f} GiB of memory "
            f"(limit {config.max_memory_gb:g} GiB)",
            f"a lower resolution or a higher max_memory_gb; 128 needs about "
            f"{estimated_peak_bytes(128, num_joints, config.solver, num_samples) / BYTES_PER_GIB:.1f} GiB",
        )


def peak_rss_mb() -> float:
    """Peak resident memory of this process, MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / _KIB


@dataclass
class Hierarchy:
    """The level systems of a solve: whole-grid levels for the nested solve, boxes for the refinement.

    Attributes:
        cube: the finest grid's cube.
        full: whole-grid levels, finest first (the finest grid itself unless it is refined in a box).
        boxes: the refinement levels (finest box first, then the boxes of the coarser levels),
            empty when the finest grid is solved whole.
        samples: surface samples used.
    """

    cube: GridCube
    full: list[LevelSystem]
    boxes: list[LevelSystem]
    samples: int


def solver_samples(mesh: CanonicalBody, config: SkinningConfig) -> SurfaceSamples:
    """The samples of the energy's data terms: surface samples, then the normal-offset layers (if any)."""
    rng = np.random.default_rng(config.seed)
    samples = sample_surface(mesh, config.num_surface_samples, config.include_vertices, rng)
    if config.normal_offsets_m and config.normal_offset_weight > 0.0:
        samples = samples.concat(
            normal_offset_samples(
                mesh, samples, config.normal_offsets_m, config.normal_offset_weight, config.normal_offset_tolerance
            )
        )
    return samples


def build_hierarchy(mesh: CanonicalBody, config: SkinningConfig) -> Hierarchy:
    """Sample the surface and assemble the systems of every level."""
    samples = solver_samples(mesh, config)
    cube = cube_around(mesh.vertices, config.margin, config.resolution)
    resolutions = level_resolutions(cube.resolution, config.solver)
    margin = config.solver.refine_margin
    refine = margin is not None and len(resolutions) > 1
    full = [build_level(samples, cube.with_resolution(r), config) for r in resolutions[1 if refine else 0 :]]
    boxes: list[LevelSystem] = []
    if refine:
        fine = build_level(samples, cube, config, refine_margin=margin)
        boxes.append(fine)
        frame = fine.frame
        for lvl in full:
            coarse = coarse_frame(frame, lvl.resolution)
            if coarse is None:  # too thin to coarsen further: the last box is solved directly
                break
            boxes.append(crop_level(lvl, coarse) if not coarse.is_full else lvl)
            frame = coarse
    return Hierarchy(cube=cube, full=full, boxes=boxes, samples=samples.count)


@dataclass
class GridSolution:
    """The raw solution of the linear systems (before clamping) and how it was obtained.

    Attributes:
        values: R x R x R x J weights, channel-last, float32.
        cube: the grid cube.
        results: PCG results per level (coarse to fine; the last is the finest).
        levels: resolutions of the hierarchy, finest first.
        samples: surface samples used.
        setup_seconds: sampling and assembly.
        solve_seconds: the solve.
    """

    values: np.ndarray
    cube: GridCube
    results: list[PCGResult]
    levels: tuple[int, ...]
    samples: int
    setup_seconds: float
    solve_seconds: float


def solve_grid(mesh: CanonicalBody, config: SkinningConfig, progress: Progress = NULL_PROGRESS) -> GridSolution:
    """Sample, assemble and solve the systems of every joint on the grid (no clamping)."""
    t0 = time.perf_counter()
    progress.update(STAGE_SETUP, 0, 2, message="sampling the surface")
    hier = build_hierarchy(mesh, config)
    cube = hier.cube
    progress.update(STAGE_SETUP, 1, 2, message="multigrid set-up")
    mg = Multigrid(hier.full, config.solver)
    mg_box = Multigrid(hier.boxes, config.solver) if hier.boxes else None
    progress.update(STAGE_SETUP, 2, 2)
    t_setup = time.perf_counter() - t0
    total = expected_fine_iterations(config.solver)

    def on_iteration(level: int, iteration: int, residual: float) -> None:
        progress.check_cancelled()
        if level == 0:
            progress.update(STAGE_SOLVE, min(iteration, total), total, loss=residual)

    def on_coarse_iteration(level: int, iteration: int, residual: float) -> None:
        progress.check_cancelled()

    progress.update(STAGE_SOLVE, 0, total)
    t1 = time.perf_counter()
    x, results = mg.solve_nested(on_coarse_iteration if mg_box else on_iteration, progress.check_cancelled)
    mg.release()
    if mg_box is not None:
        progress.check_cancelled()
        x = interpolate_full(x, cube.resolution, config.solver.cubic_interpolation)
        results.append(mg_box.refine(x, on_iteration))
        mg_box.release()
    progress.update(STAGE_SOLVE, total, total, loss=results[-1].residual if results else 0.0)
    levels = hier.full if mg_box is None else [hier.boxes[0], *hier.full]
    return GridSolution(
        values=x,
        cube=cube,
        results=results,
        levels=tuple(lv.resolution for lv in levels),
        samples=hier.samples,
        setup_seconds=t_setup,
        solve_seconds=time.perf_counter() - t1,
    )


def clamp_and_normalise(values: np.ndarray, cube: GridCube, mesh: CanonicalBody, eps: float) -> int:
    """Clamp to [0, 1] and renormalise in place; nodes summing below ``eps`` take the nearest-point weights.

    Returns the number of such fallback nodes.
    """
    flat = values.reshape(-1, values.shape[-1])
    bad = kernels.clamp_and_normalise(flat, eps)
    n_bad = int(bad.sum())
    if n_bad:
        log.warning("%d grid nodes summed to ~0 after clamping; using nearest-point weights there", n_bad)
        pts = cube.node_positions().reshape(-1, 3)[bad]
        flat[bad] = nearest_point_skinning(mesh, pts).astype(flat.dtype)
    return n_bad


def compute_diffused_skinning(
    body: BodyModel,
    canonical_pose: np.ndarray,
    config: SkinningConfig,
    progress: Progress = NULL_PROGRESS,
) -> SkinningField:
    """The diffused skinning field of ``body`` in ``canonical_pose`` (72 values), see the module doc.

    Raises:
        InvalidInputError: the body's mesh is not watertight or its weights do not sum to one.
        ResourceLimitError: the resolution is below 16, cannot be coarsened, or needs too much memory.
        CancelledError: ``progress`` asked to stop.
    """
    t0 = time.perf_counter()
    check_body(body)
    num_samples = config.num_surface_samples + (body.num_vertices if config.include_vertices else 0)
    num_samples *= 1 + len(config.normal_offsets_m)
    check_resources(config, body.num_joints, num_samples)
    mesh = pose_canonical(body, canonical_pose)
    with kernels.KERNEL_LOCK:  # the compiled kernels' thread pool serves one solve at a time
        kernels.set_threads(config.num_threads)
        sol = solve_grid(mesh, config, progress)
        progress.check_cancelled()
        x = sol.values
        sum_error = float(np.abs(x.reshape(-1, x.shape[-1]).sum(1, dtype=np.float64) - 1.0).max())
        n_bad = clamp_and_normalise(x, sol.cube, mesh, config.normalise_eps)
    grid = np.ascontiguousarray(np.moveaxis(x, 3, 0))  # J x R x R x R
    del x
    sol.values = grid
    fine = sol.results[-1] if sol.results else None
    info = SolveInfo(
        seconds=time.perf_counter() - t0,
        setup_seconds=sol.setup_seconds,
        solve_seconds=sol.solve_seconds,
        levels=sol.levels,
        fine_iterations=fine.iterations if fine else 0,
        fine_residual=fine.residual if fine else 0.0,
        sum_error_before_clamp=sum_error,
        fallback_nodes=n_bad,
        samples=sol.samples,
        peak_rss_mb=peak_rss_mb(),
    )
    log.info("diffused skinning %d^3: %s", sol.cube.resolution, info)
    return SkinningField(
        weights=grid,
        cube=sol.cube,
        body_fingerprint=body.fingerprint(),
        canonical_pose=np.asarray(canonical_pose, dtype=np.float32).copy(),
        config=config,
        joint_names=tuple(body.joint_names),
        solve_info=info.to_dict(),
    )
