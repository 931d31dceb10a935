"""Diffused skinning (FITE paper Eq. 4-6): the solver and the queryable skinning field.

* :func:`compute_diffused_skinning` (solver.py): body → :class:`SkinningField` on a cube grid
  (presets "64" and "128", config.py documents the energy and how its weights scale).
* :class:`SkinningField` (field.py): ``query(points)`` = w(p) for canonical points, the function
  stage one (Broyden correspondences) and stage two use; save/load as npz (float16 option).
* :func:`nearest_point_skinning` (reference.py): the nearest-surface-point baseline.
* metrics.py: the issue's "done when" figures of a field.

Inside: surface.py (canonical mesh, tangential weight gradients, samples), grid.py (cube and
trilinear maths), system.py (per-level normal equations, matrix-free), multigrid.py (V-cycle
PCG, nested coarse-to-fine, refinement box), kernels.py (compiled numba kernels).
"""

from fite_core.body.canonical import CanonicalBody, pose_canonical
from fite_core.skinning.config import SKINNING_PRESETS, SkinningConfig, SolverSettings, skinning_preset
from fite_core.skinning.field import SkinningField, load_skinning_field
from fite_core.skinning.grid import GridCube
from fite_core.skinning.reference import nearest_point_skinning
from fite_core.skinning.solver import SolveInfo, compute_diffused_skinning

__all__ = [
    "SKINNING_PRESETS",
    "CanonicalBody",
    "GridCube",
    "SkinningConfig",
    "SkinningField",
    "SolveInfo",
    "SolverSettings",
    "compute_diffused_skinning",
    "load_skinning_field",
    "nearest_point_skinning",
    "pose_canonical",
    "skinning_preset",
]
