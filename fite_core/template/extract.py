"""Template extraction (paper Eq. 7): canonical occupancy -> watertight mesh -> even points.

The occupancy network is conditioned on one training pose (the one of smallest L1 norm), its
logit is evaluated on a grid over the canonical cube, the zero level set is meshed by marching
cubes (scikit-image), the largest connected component kept, and N_c points are spread evenly on
the surface with normals; skinning weights come from the diffused skinning field.

Dimension legend: N points, R grid resolution, M mesh vertices, Nc template points, J joints.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from jaxtyping import Float
from skimage.measure import marching_cubes
from torch import Tensor

from fite_core.data.sampling import sample_surface
from fite_core.errors import InvalidInputError
from fite_core.progress import NULL_PROGRESS, Progress

log = logging.getLogger(__name__)

LogitFn = Callable[[Float[Tensor, "N 3"]], Float[Tensor, " N"]]
WeightFn = Callable[[Float[Tensor, "N 3"]], Float[Tensor, "N J"]]

OUTSIDE_LOGIT = -1e3  # padding value around the grid: guarantees a closed level set
EVEN_SAMPLING_OVERSAMPLE = 4  # candidates per kept point for the even (voxel-thinned) sampling


@dataclass(frozen=True)
class ExtractionConfig:
    """How the template is extracted.

    Attributes:
        resolution: marching-cubes grid resolution over the cube (reference: 256).
        cube_margin: cube side = max extent of the canonical body x this (reference: 1.1).
        num_points: template points N_c (reference: 50000).
        chunk: points per network evaluation.
        level: the logit level set (0 = occupancy 0.5).
    """

    resolution: int = 128
    cube_margin: float = 1.1
    num_points: int = 50_000
    chunk: int = 65_536
    level: float = 0.0

    def __post_init__(self) -> None:
        if not 16 <= self.resolution <= 1024:
            raise InvalidInputError(f"extraction resolution {self.resolution}", "16 to 1024")
        if self.num_points < 1:
            raise InvalidInputError(f"num_points {self.num_points}", "at least 1")


@dataclass(frozen=True)
class Cube:
    """An axis-aligned cube: centre and side length (metres)."""

    centre: Float[np.ndarray, " 3"]
    side: float

    @staticmethod
    def around(points: Float[np.ndarray, "N 3"], margin: float) -> Cube:
        lo, hi = points.min(0), points.max(0)
        return Cube(centre=(lo + hi) / 2.0, side=float((hi - lo).max() * margin))

    @property
    def origin(self) -> Float[np.ndarray, " 3"]:
        return self.centre - self.side / 2.0

    def grid_points(self, resolution: int) -> Float[np.ndarray, "R R R 3"]:
        """Sample positions at voxel corners, ``resolution`` per axis, indexed [x, y, z]."""
        axis = np.linspace(0.0, self.side, resolution)
        gx, gy, gz = np.meshgrid(axis, axis, axis, indexing="ij")
        return np.stack([gx, gy, gz], -1) + self.origin


@dataclass(frozen=True)
class ExtractedSurface:
    """The meshed level set: one component, plus how many components were dropped."""

    mesh: trimesh.Trimesh
    dropped_components: int


def template_pose_index(poses: Float[np.ndarray, "T 72"]) -> int:
    """Index of the training pose of smallest L1 norm (paper Eq. 7), over the 69 non-root values.

    The root orientation is not a condition of the occupancy network, so it is left out.
    """
    if poses.ndim != 2 or poses.shape[1] != 72 or poses.shape[0] == 0:
        raise InvalidInputError(f"poses of shape {poses.shape}", "T x 72 with T >= 1")
    return int(np.abs(poses[:, 3:]).sum(1).argmin())


@torch.no_grad()
def evaluate_grid(
    logit_fn: LogitFn,
    cube: Cube,
    resolution: int,
    chunk: int,
    device: str | torch.device = "cpu",
    progress: Progress = NULL_PROGRESS,
) -> Float[np.ndarray, "R R R"]:
    """The logit at every grid point, evaluated in chunks."""
    pts = cube.grid_points(resolution).reshape(-1, 3)
    out = np.empty(pts.shape[0], dtype=np.float32)
    total = (pts.shape[0] + chunk - 1) // chunk
    for i, start in enumerate(range(0, pts.shape[0], chunk)):
        progress.check_cancelled()
        batch = torch.as_tensor(pts[start : start + chunk], dtype=torch.float32, device=device)
        out[start : start + chunk] = logit_fn(batch).float().cpu().numpy()
        progress.update("template.extract.grid", i + 1, total)
    return out.reshape(resolution, resolution, resolution)


def mesh_level_set(grid: Float[np.ndarray, "R R R"], cube: Cube, level: float = 0.0) -> ExtractedSurface:
    """Marching cubes of ``grid > level`` (inside = larger values), largest component only.

    The grid is padded by one outside layer, so the surface is always closed.
    """
    resolution = grid.shape[0]
    if grid.max() <= level or grid.min() >= level:
        raise InvalidInputError(
            f"the occupancy has no {level} level set in the cube (logits in [{grid.min():.3g}, {grid.max():.3g}])",
            "a trained network whose shape lies inside the canonical cube",
        )
    padded = np.pad(grid, 1, constant_values=OUTSIDE_LOGIT)
    spacing = cube.side / (resolution - 1)
    verts, faces, _normals, _values = marching_cubes(padded, level=level, spacing=(spacing,) * 3)
    verts = verts - spacing + cube.origin  # undo the padding offset
    mesh = trimesh.Trimesh(verts, faces, process=True)
    parts = mesh.split(only_watertight=False)
    largest = max(parts, key=lambda m: len(m.faces))
    if largest.volume < 0:  # a fresh mesh, not Trimesh.invert(): that keeps stale cached normals
        largest = trimesh.Trimesh(largest.vertices, largest.faces[:, ::-1], process=False)
    return ExtractedSurface(mesh=largest, dropped_components=len(parts) - 1)


def even_surface_points(
    mesh: trimesh.Trimesh, count: int, seed: int
) -> tuple[Float[np.ndarray, "Nc 3"], Float[np.ndarray, "Nc 3"]]:
    """``count`` points spread evenly over the surface, with their face normals.

    Area-weighted random candidates (x EVEN_SAMPLING_OVERSAMPLE), thinned to one per voxel of a
    grid whose cell size is chosen so that at least ``count`` cells are occupied, then an exact
    random subset: a blue-noise-like spread at the cost of one sort.
    """
    rng = np.random.default_rng(seed)
    n_candidates = count * EVEN_SAMPLING_OVERSAMPLE
    samples = sample_surface(np.asarray(mesh.vertices), np.asarray(mesh.faces), n_candidates, seed=seed)
    pts, normals = samples.points, samples.normals
    # cell size: start from the spacing of `count` points on this area, shrink until enough cells
    cell = np.sqrt(mesh.area / count)
    for _ in range(30):
        keys = np.floor(pts / cell).astype(np.int64)
        _, first = np.unique(keys, axis=0, return_index=True)
        if len(first) >= count:
            break
        cell *= 0.85
    else:
        first = np.arange(n_candidates)
    keep = rng.choice(first, size=count, replace=False) if len(first) >= count else first
    keep.sort()
    return pts[keep], normals[keep]


def query_weights(weight_fn: WeightFn, points: np.ndarray, chunk: int, device: str | torch.device) -> np.ndarray:
    """Skinning weights of canonical points from the field, in chunks."""
    out = []
    with torch.no_grad():
        for start in range(0, len(points), chunk):
            batch = torch.as_tensor(points[start : start + chunk], dtype=torch.float32, device=device)
            out.append(weight_fn(batch).float().cpu().numpy())
    return np.concatenate(out, 0).astype(np.float64)
