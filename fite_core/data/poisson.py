"""Screened Poisson reconstruction of an oriented point cloud into a closed triangle mesh.

Dimension legend: N points, V vertices, F faces.

The evaluation protocol (paper 4.1) meshes every method's output before measuring it. This wraps
pymeshlab's ``generate_surface_reconstruction_screened_poisson`` (Kazhdan and Hoppe's screened
Poisson, in-process: no external binary, no temporary grid files). Parameters come from
:class:`PoissonConfig`. The faces are oriented like the normals (outward
normals give an outward-facing mesh with positive volume).

The result is closed (every edge shared by exactly two faces) when the points sample a closed
surface; for an open patch Poisson returns an open mesh, which is reported in
:attr:`PoissonMesh.is_closed` (and logged), not refused.

pymeshlab needs the system libraries ``libGL.so.1`` and ``libOpenGL.so.0`` (Debian: ``libgl1``,
``libopengl0``) to import, but no display.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from types import ModuleType

import numpy as np
from jaxtyping import Float, Int

from fite_core.config_io import check_positive, check_positive_int
from fite_core.data.validate import check_cloud
from fite_core.errors import InvalidInputError

logger = logging.getLogger(__name__)

MIN_POINTS = 16  # pymeshlab returns an empty mesh from a handful of points
PYMESHLAB_PIN = "pymeshlab==2025.7.post1"
SYSTEM_PACKAGES = "libgl1 libopengl0"
MAX_POISSON_DEPTH = 12  # 4096³ cells: beyond it pymeshlab runs out of memory on a person-sized cloud


@dataclass(frozen=True)
class PoissonConfig:
    """Screened Poisson reconstruction parameters (the names of pymeshlab's filter in brackets).

    Attributes:
        depth: maximum octree depth [depth]; the finest cell is ``scale`` x bbox / 2^depth.
        full_depth: depth up to which the octree is complete [fulldepth].
        scale: ratio of the reconstruction cube to the points' bounding cube [scale].
        samples_per_node: minimum points per octree node; larger values smooth noisy clouds
            [samplespernode].
        point_weight: screening weight, how strongly the surface is pulled through the points
            (0 gives unscreened Poisson) [pointweight].
        iterations: Gauss-Seidel relaxations per level [iters].
        threads: worker threads [threads]; 1 by default: with more threads than free cores the
            OpenMP solver spins and gets several times slower (measured on 2 shared cores).
    """

    depth: int = 9
    full_depth: int = 5
    scale: float = 1.1
    samples_per_node: float = 1.5
    point_weight: float = 4.0
    iterations: int = 8
    threads: int = 1

    def __post_init__(self) -> None:
        check_positive_int("poisson.depth", self.depth, MAX_POISSON_DEPTH)
        check_positive_int("poisson.full_depth", self.full_depth, self.depth)
        check_positive_int("poisson.iterations", self.iterations)
        check_positive_int("poisson.threads", self.threads)
        check_positive("poisson.scale", self.scale)
        check_positive("poisson.samples_per_node", self.samples_per_node)
        weight = self.point_weight
        if isinstance(weight, bool) or not isinstance(weight, int | float) or weight < 0:
            raise InvalidInputError(f"poisson.point_weight = {self.point_weight!r}", "a number >= 0")
        if self.scale < 1:
            raise InvalidInputError(f"poisson.scale = {self.scale}", "a ratio >= 1 (the cube must hold the points)")


@dataclass(frozen=True, eq=False)
class PoissonMesh:
    """A reconstructed mesh.

    Attributes:
        vertices: vertex positions (float64).
        faces: triangles (int64), oriented like the input normals.
        is_closed: every edge is shared by exactly two faces (watertight, manifold edges).
        num_input_points: points the mesh was reconstructed from.
    """

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    is_closed: bool
    num_input_points: int


def edges_closed(faces: Int[np.ndarray, "F 3"]) -> bool:
    """Whether every undirected edge of ``faces`` is used by exactly two faces."""
    if len(faces) == 0:
        return False
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool((counts == 2).all())


def _pymeshlab() -> ModuleType:
    try:
        import pymeshlab
    except ImportError as err:  # missing package or missing libGL
        raise ImportError(
            f"screened Poisson meshing needs pymeshlab ({PYMESHLAB_PIN}) and the Debian packages "
            f"{SYSTEM_PACKAGES}: {err}"
        ) from err
    return pymeshlab


def poisson_reconstruct(
    points: Float[np.ndarray, "N 3"],
    normals: Float[np.ndarray, "N 3"],
    config: PoissonConfig | None = None,
    source: str | None = None,
) -> PoissonMesh:
    """Screened Poisson mesh of an oriented point cloud (see the module docstring)."""
    cfg = config or PoissonConfig()
    cloud = check_cloud(points, normals, source)
    if len(cloud.points) < MIN_POINTS:
        raise InvalidInputError(
            f"{len(cloud.points)} points are too few to mesh", f"at least {MIN_POINTS} oriented points", source
        )
    pymeshlab = _pymeshlab()
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=cloud.points, v_normals_matrix=cloud.normals))
    ms.generate_surface_reconstruction_screened_poisson(
        depth=cfg.depth,
        fulldepth=cfg.full_depth,
        scale=float(cfg.scale),
        samplespernode=float(cfg.samples_per_node),
        pointweight=float(cfg.point_weight),
        iters=cfg.iterations,
        threads=cfg.threads,
        preclean=False,
    )
    out = ms.current_mesh()
    vertices = np.asarray(out.vertex_matrix(), dtype=np.float64)
    faces = np.asarray(out.face_matrix(), dtype=np.int64)
    if len(faces) == 0 or not np.isfinite(vertices).all():
        raise InvalidInputError(
            f"screened Poisson gave no surface from {len(cloud.points)} points",
            "points that sample a surface, with normals pointing consistently (e.g. outward)",
            source,
        )
    closed = edges_closed(faces)
    if not closed:
        logger.warning("%sPoisson mesh is not closed (open input surface?)", f"{source}: " if source else "")
    return PoissonMesh(vertices=vertices, faces=faces, is_closed=closed, num_input_points=len(cloud.points))
