"""The "done when" figures of a skinning field (issue 3), measured against the body it was solved for.

* grid: weight range and the largest |Σ_j w_j - 1| over all nodes.
* surface: per-point L1 error Σ_j |w_j - w_j^s| on random surface points (ground truth:
  barycentric vertex weights), mean and 95th percentile.
* normal offsets: mean L1 change of the weights when surface points move outward along the
  normal (2 cm and 5 cm by default).
* smoothness: the largest L1 weight jump between two neighbouring grid nodes that both lie in the
  clothing shell (outside the body, within 10 cm of it), for the field and for the nearest-point
  baseline evaluated on the same nodes; also over the "outer" shell (both nodes at least one node
  spacing off the surface), where the jump is the diffusion's, not the body weights' own.
* mirror: for a left/right symmetric body, mean L1 between w(p) and the joint-swapped w(mirror p)
  on points around the body.

Dimension legend: N points, J joints, R resolution.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from fite_core.body.canonical import CanonicalBody
from fite_core.body.joints import mirror_joint_permutation
from fite_core.skinning.field import SkinningField
from fite_core.skinning.reference import closest_surface_points, nearest_point_skinning
from fite_core.skinning.surface import random_surface_points

DEFAULT_POINTS = 50_000
DEFAULT_OFFSETS_M = (0.02, 0.05)
SHELL_M = 0.10
SYMMETRY_TOLERANCE_M = 1e-3
PERCENTILE = 95.0
_MIRROR_PAD_M = 0.10
_TINY = 1e-30


@dataclass(frozen=True)
class SkinningFigures:
    """Figures of one field (see the module doc); ``None`` where a figure does not apply."""

    resolution: int
    min_weight: float
    max_weight: float
    max_sum_error: float
    surface_l1_mean: float
    surface_l1_p95: float
    offset_l1_mean: dict[str, float]
    shell_max_jump: float
    baseline_shell_max_jump: float
    shell_jump_ratio: float
    outer_shell_max_jump: float
    baseline_outer_shell_max_jump: float
    outer_shell_jump_ratio: float
    shell_nodes: int
    mirror_l1_mean: float | None

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def grid_checks(field: SkinningField) -> tuple[float, float, float]:
    """(min weight, max weight, largest |Σ_j w_j - 1|) over the grid."""
    w = field.weights
    sums = w.astype(np.float64).sum(0)
    return float(w.min()), float(w.max()), float(np.abs(sums - 1.0).max())


def surface_points(
    mesh: CanonicalBody, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random surface points with their normals and barycentric ground-truth weights."""
    face, bary = random_surface_points(mesh, count, rng)
    corners = mesh.faces[face]
    pts = np.einsum("nk,nkc->nc", bary, mesh.vertices[corners])
    wts = np.einsum("nk,nkj->nj", bary, mesh.weights[corners])
    tri = mesh.vertices[corners]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1), _TINY)[:, None]
    return pts, n, wts


@dataclass(frozen=True)
class ShellJumps:
    """Largest neighbour jumps (L1 over joints) in the clothing shell.

    Attributes:
        field: over all neighbour pairs of shell nodes.
        baseline: the nearest-point baseline on the same pairs.
        field_outer / baseline_outer: the same over pairs whose nodes are both at least one node
            spacing from the surface (leaving out the layer where the body's own weights, not the
            diffusion, set the jump).
        nodes: shell nodes.
    """

    field: float
    baseline: float
    field_outer: float
    baseline_outer: float
    nodes: int


def shell_jumps(field: SkinningField, mesh: CanonicalBody, shell_m: float = SHELL_M) -> ShellJumps:
    """Largest neighbour jump in the shell (outside the body, within ``shell_m``), field vs nearest-point baseline."""
    import igl

    cube = field.cube
    r = cube.resolution
    pos = cube.node_positions().reshape(-1, 3)
    lo, hi = mesh.vertices.min(0) - shell_m, mesh.vertices.max(0) + shell_m
    cand = np.flatnonzero(np.all((pos >= lo) & (pos <= hi), axis=1))
    dist, face, bary = closest_surface_points(mesh, pos[cand])
    wn = igl.fast_winding_number(
        np.ascontiguousarray(mesh.vertices), np.ascontiguousarray(mesh.faces), np.ascontiguousarray(pos[cand])
    )
    sel = (dist <= shell_m) & (wn < 0.5)
    shell = np.zeros(r**3, dtype=bool)
    shell[cand[sel]] = True
    outer = np.zeros(r**3, dtype=bool)
    outer[cand[sel & (dist >= cube.spacing)]] = True
    baseline = np.zeros((r**3, mesh.num_joints), dtype=np.float32)
    baseline[cand[sel]] = np.einsum("nk,nkj->nj", bary[sel], mesh.weights[mesh.faces[face[sel]]])
    grid = np.moveaxis(field.weights, 0, -1).reshape(-1, field.num_joints).astype(np.float32)
    best = {"field": 0.0, "baseline": 0.0, "field_outer": 0.0, "baseline_outer": 0.0}
    shell_ids = np.flatnonzero(shell)
    idx3 = np.stack(np.unravel_index(shell_ids, (r, r, r)), axis=1)
    for axis, stride in enumerate((r * r, r, 1)):
        a = shell_ids[idx3[:, axis] < r - 1]
        b = a + stride
        both = shell[b]
        a, b = a[both], b[both]
        if a.size == 0:
            continue
        jf = np.abs(grid[a] - grid[b]).sum(1)
        jb = np.abs(baseline[a] - baseline[b]).sum(1)
        out = outer[a] & outer[b]
        best["field"] = max(best["field"], float(jf.max()))
        best["baseline"] = max(best["baseline"], float(jb.max()))
        if out.any():
            best["field_outer"] = max(best["field_outer"], float(jf[out].max()))
            best["baseline_outer"] = max(best["baseline_outer"], float(jb[out].max()))
    return ShellJumps(nodes=int(shell_ids.size), **best)


def is_mirror_symmetric(mesh: CanonicalBody, tolerance_m: float = SYMMETRY_TOLERANCE_M) -> bool:
    """Whether the mesh (vertices) is symmetric under x → -x, within ``tolerance_m``."""
    from scipy.spatial import cKDTree

    mirrored = mesh.vertices * np.array([-1.0, 1.0, 1.0])
    dist, _ = cKDTree(mesh.vertices).query(mirrored)
    return bool(dist.max() <= tolerance_m)


def mirror_error(field: SkinningField, mesh: CanonicalBody, count: int, rng: np.random.Generator) -> float:
    """Mean L1 between w(p) and the left/right-swapped w(-x, y, z) on points around the body."""
    lo, hi = mesh.vertices.min(0) - _MIRROR_PAD_M, mesh.vertices.max(0) + _MIRROR_PAD_M
    half = count // 2
    box = lo + rng.random((count - half, 3)) * (hi - lo)
    surf, _, _ = surface_points(mesh, half, rng)
    pts = np.concatenate([box, surf])
    perm = mirror_joint_permutation(mesh.joint_names)
    w = field.query_numpy(pts)
    wm = field.query_numpy(pts * np.array([-1.0, 1.0, 1.0]))[:, perm]
    return float(np.abs(w - wm).sum(1).mean())


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else float("nan")


def evaluate_field(
    field: SkinningField,
    mesh: CanonicalBody,
    num_points: int = DEFAULT_POINTS,
    offsets_m: tuple[float, ...] = DEFAULT_OFFSETS_M,
    seed: int = 0,
) -> SkinningFigures:
    """All figures of ``field`` for the canonical body ``mesh`` it was solved for."""
    rng = np.random.default_rng(seed)
    w_min, w_max, sum_err = grid_checks(field)
    pts, normals, truth = surface_points(mesh, num_points, rng)
    w = field.query_numpy(pts)
    l1 = np.abs(w - truth).sum(1)
    offsets = {}
    for d in offsets_m:
        moved = field.query_numpy(pts + d * normals)
        offsets[f"{round(d * 100)}cm"] = float(np.abs(moved - w).sum(1).mean())
    jumps = shell_jumps(field, mesh)
    mirror = mirror_error(field, mesh, num_points, rng) if is_mirror_symmetric(mesh) else None
    return SkinningFigures(
        resolution=field.resolution,
        min_weight=w_min,
        max_weight=w_max,
        max_sum_error=sum_err,
        surface_l1_mean=float(l1.mean()),
        surface_l1_p95=float(np.percentile(l1, PERCENTILE)),
        offset_l1_mean=offsets,
        shell_max_jump=jumps.field,
        baseline_shell_max_jump=jumps.baseline,
        shell_jump_ratio=_ratio(jumps.field, jumps.baseline),
        outer_shell_max_jump=jumps.field_outer,
        baseline_outer_shell_max_jump=jumps.baseline_outer,
        outer_shell_jump_ratio=_ratio(jumps.field_outer, jumps.baseline_outer),
        shell_nodes=jumps.nodes,
        mirror_l1_mean=mirror,
    )


def baseline_surface_error(mesh: CanonicalBody, count: int, seed: int = 0) -> float:
    """Mean surface L1 error of the nearest-point baseline (≈ 0: a sanity check of the figures)."""
    pts, _, truth = surface_points(mesh, count, np.random.default_rng(seed))
    return float(np.abs(nearest_point_skinning(mesh, pts) - truth).sum(1).mean())
