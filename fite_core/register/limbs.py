"""A search over each limb's configuration, out of the local minima a gradient fit ends in.

Dimension legend: C candidates, K body points posed, L a limb's body points, M scan points.

A gradient fit that starts with a limb far from the scan's (a leg raised, an elbow bent between two
frames of a sequence) often ends with the limb folded into the torso or pointing the wrong way: every
small move makes the objective worse. For each limb (an arm: shoulder and elbow; a leg: hip and
knee) :func:`limb_candidates` gives a fixed set of configurations: the upper segment pointing
along each of :data:`DIRECTIONS` directions spread over the sphere (in its parent's frame), the
lower segment straight or bent by :data:`BENDS_DEG` with the upper segment turned about itself by
:data:`TWISTS_DEG`, those within the joint limits kept. :func:`limb_costs` scores them all at once,
the rest of the body held where the fit left it, by two cheap terms:

- outside: the limb's body points outside the scan (the scan's signed-distance grid) through the
  robust kernel, summed over the limb's points and divided by all body points: a limb wholly outside
  costs its share of the body (a squared distance would make the landscape so steep that a
  configuration near the right one but partly outside never ranks);
- coverage: each scan point's distance along the normal of its nearest body point (the rest of the
  body's found once, the limb's per candidate), less the cloth gap, through the robust kernel: a
  scan limb no body limb explains costs.

The :data:`REFINE_TOP` best candidates and the fitted configuration then take a few gradient steps
on the same cost at once (:func:`refine_candidates`, correspondences found again each step).

:func:`search_limbs` takes each limb's best configuration where it scores better than the fitted one;
the caller refines the result with the full objective and keeps it only when that is lower.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Bool, Float
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from torch import Tensor

from fite_core.body.joints import JOINT_INDEX, SMPL_PARENTS
from fite_core.register.limits import joint_limits, within_limits
from fite_core.register.losses import geman_mcclure
from fite_core.register.posing import BodySubset, pose_subset
from fite_core.register.sdf import SDFGrid, sample_sdf

DIRECTIONS = 32  # directions of the upper segment (a Fibonacci sphere)
BENDS_DEG = (45.0, 90.0, 135.0)  # bends of the lower segment (elbow, knee) besides straight
TWISTS_DEG = (-90.0, 0.0, 90.0, 180.0)  # turns of the upper segment about itself, for a bent limb
COVERAGE_SCALE_M = 0.03  # robust scale of the coverage term
COVERAGE_POINTS = 1000  # scan points the coverage term reads (the first of the fit's random subset)
REFINE_TOP = 6  # best candidates refined by gradient steps
COST_CHUNK = 64  # candidates scored at once
LIMB_SHARE = 0.5  # a body point belongs to a limb when the limb's joints carry this share of its weight


@dataclass(frozen=True)
class Limb:
    """A limb: its upper and lower joint and the lower segment's bending axis (in the lower joint's
    frame, the sign of a bend within the joint limits)."""

    name: str
    upper: str
    lower: str
    bend_axis: tuple[float, float, float]


LIMBS: tuple[Limb, ...] = (
    Limb("left_arm", "left_shoulder", "left_elbow", (0.0, -1.0, 0.0)),
    Limb("right_arm", "right_shoulder", "right_elbow", (0.0, 1.0, 0.0)),
    Limb("left_leg", "left_hip", "left_knee", (1.0, 0.0, 0.0)),
    Limb("right_leg", "right_hip", "right_knee", (1.0, 0.0, 0.0)),
)


def fibonacci_directions(count: int) -> Float[np.ndarray, "C 3"]:
    """``count`` unit vectors spread evenly over the sphere."""
    k = np.arange(count) + 0.5
    y = 1.0 - 2.0 * k / count
    r = np.sqrt(np.maximum(1.0 - y * y, 0.0))
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    return np.stack([r * np.cos(phi), y, r * np.sin(phi)], 1)


def _turning(a: np.ndarray, b: np.ndarray) -> Rotation:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(np.dot(a, b))
    if s < 1e-9:
        if c > 0:
            return Rotation.identity()
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(math.pi * perp / np.linalg.norm(perp))
    return Rotation.from_rotvec(axis / s * math.atan2(s, c))


def limb_candidates(limb: Limb, rest_joints: Float[np.ndarray, "J 3"]) -> Float[np.ndarray, "C 6"]:
    """Axis-angle values (upper joint's 3, lower joint's 3) of the limb's configurations (see the
    module docstring), those within the joint limits."""
    up, low = JOINT_INDEX[limb.upper], JOINT_INDEX[limb.lower]
    rest_dir = rest_joints[low] - rest_joints[up]
    rest_dir = rest_dir / np.linalg.norm(rest_dir)
    bend_axis = np.asarray(limb.bend_axis)
    out = []
    for d in fibonacci_directions(DIRECTIONS):
        base = _turning(rest_dir, d)
        out.append(np.concatenate([base.as_rotvec(), np.zeros(3)]))
        for twist in TWISTS_DEG:
            upper = Rotation.from_rotvec(math.radians(twist) * d) * base
            for bend in BENDS_DEG:
                out.append(np.concatenate([upper.as_rotvec(), math.radians(bend) * bend_axis]))
    cand = np.array(out)
    return cand[within_limits(_as_pose(cand, up, low))]


def _as_pose(cand: Float[np.ndarray, "C 6"], up: int, low: int) -> Float[np.ndarray, "C 72"]:
    pose = np.zeros((len(cand), 72))
    pose[:, 3 * up : 3 * up + 3] = cand[:, :3]
    pose[:, 3 * low : 3 * low + 3] = cand[:, 3:]
    return pose


def limb_mask(sub: BodySubset, limb: Limb) -> Bool[np.ndarray, " K"]:
    """The body points the limb's joints (the upper one and every joint below it) move."""
    top = JOINT_INDEX[limb.upper]
    below = {top}
    for j, parent in enumerate(SMPL_PARENTS):
        if parent in below:
            below.add(j)
    weights = sub.weights.detach().cpu().double().numpy()
    return weights[:, sorted(below)].sum(1) >= LIMB_SHARE


def _restricted(sub: BodySubset, mask: Bool[np.ndarray, " K"]) -> BodySubset:
    m = torch.as_tensor(mask, device=sub.rest.device)
    return dataclasses.replace(
        sub,
        index=sub.index[m],
        rest=sub.rest[m],
        rest_normals=sub.rest_normals[m],
        weights=sub.weights[m],
        shape_dirs=None if sub.shape_dirs is None else sub.shape_dirs[m],
    )


@dataclass(frozen=True, eq=False)
class LimbProblem:
    """What scoring one limb's candidates reads: the limb's body points, the rest of the body posed
    once (its points' coverage residuals), the scan points and the grid."""

    limb: Limb
    sub: BodySubset
    grid: SDFGrid
    scan: Float[np.ndarray, "M 3"]
    scan_t: Float[Tensor, "M 3"]
    d_fixed: Float[np.ndarray, " M"]
    r_fixed: Float[Tensor, " M"]
    pose: Float[Tensor, "1 72"]
    transl: Float[Tensor, "1 3"]
    betas: Tensor | None
    lower: Float[Tensor, " 6"]
    upper: Float[Tensor, " 6"]
    points: int
    outside_weight: float
    limit_weight: float
    offset: float


def limb_problem(
    sub: BodySubset,
    grid: SDFGrid,
    scan_points: Float[Tensor, "M 3"],
    pose: Float[np.ndarray, " 72"],
    transl: Float[np.ndarray, " 3"],
    betas: Tensor | None,
    limb: Limb,
    outside_weight: float,
    offset: float = 0.0,
    limit_weight: float = 10.0,
) -> LimbProblem:
    """The :class:`LimbProblem` of ``limb`` with the other joints at ``pose``."""
    device = sub.rest.device
    mask = limb_mask(sub, limb)
    up, low = JOINT_INDEX[limb.upper], JOINT_INDEX[limb.lower]
    pose_t = torch.as_tensor(pose[None], dtype=torch.float32, device=device)
    tr = torch.as_tensor(transl[None], dtype=torch.float32, device=device)
    scan_t = scan_points[:COVERAGE_POINTS].detach().float()
    scan = scan_t.cpu().double().numpy()
    with torch.no_grad():
        fixed = pose_subset(_restricted(sub, ~mask), pose_t, tr, betas)
    f_pts, f_nrm = fixed.points[0].cpu().double().numpy(), fixed.normals[0].cpu().double().numpy()
    d_fixed, i_fixed = cKDTree(f_pts).query(scan)
    r_fixed = np.abs(np.einsum("mc,mc->m", scan - f_pts[i_fixed], f_nrm[i_fixed]) - offset)
    lo, hi = joint_limits()
    cols = np.r_[3 * up : 3 * up + 3, 3 * low : 3 * low + 3]
    return LimbProblem(
        limb, _restricted(sub, mask), grid, scan, scan_t, d_fixed,
        torch.as_tensor(r_fixed, dtype=torch.float32, device=device), pose_t, tr, betas,
        torch.as_tensor(lo[cols], dtype=torch.float32, device=device),
        torch.as_tensor(hi[cols], dtype=torch.float32, device=device),
        len(mask), outside_weight, limit_weight, offset,
    )  # fmt: skip


def limb_cost(problem: LimbProblem, candidates: Float[Tensor, "C 6"]) -> Float[Tensor, " C"]:
    """Each candidate's cost (module docstring; differentiable in ``candidates``, the correspondences
    held): the coverage term (in [0, 1]), the outside term (in [0, 1]) times ``outside_weight`` and the squared
    excess over the joint limits times ``limit_weight``."""
    up, low = JOINT_INDEX[problem.limb.upper], JOINT_INDEX[problem.limb.lower]
    count = candidates.shape[0]
    base = problem.pose.expand(count, -1)
    poses = torch.cat([base[:, : 3 * up], candidates[:, :3], base[:, 3 * up + 3 : 3 * low], candidates[:, 3:],
                       base[:, 3 * low + 3 :]], 1)  # fmt: skip
    posed = pose_subset(problem.sub, poses, problem.transl.expand(count, -1), problem.betas)
    sdf = sample_sdf(problem.grid, posed.points.reshape(-1, 3)).reshape(count, -1)
    outside = geman_mcclure(torch.relu(sdf), COVERAGE_SCALE_M).sum(1) / problem.points
    pts_np = posed.points.detach().cpu().double().numpy()
    cover = []
    for c in range(count):
        d_limb, i_limb = cKDTree(pts_np[c]).query(problem.scan)
        idx = torch.as_tensor(np.asarray(i_limb), dtype=torch.long, device=candidates.device)
        r_limb = (((problem.scan_t - posed.points[c][idx]) * posed.normals[c][idx]).sum(-1) - problem.offset).abs()
        use = torch.as_tensor(d_limb < problem.d_fixed, device=candidates.device)
        cover.append(geman_mcclure(torch.where(use, r_limb, problem.r_fixed), COVERAGE_SCALE_M).mean())
    limits = (torch.relu(problem.lower - candidates).square() + torch.relu(candidates - problem.upper).square()).sum(1)
    return torch.stack(cover) + problem.outside_weight * outside + problem.limit_weight * limits


def limb_costs(problem: LimbProblem, candidates: Float[np.ndarray, "C 6"]) -> Float[np.ndarray, " C"]:
    """:func:`limb_cost` of many candidates (no gradient), in chunks."""
    out = []
    with torch.no_grad():
        for start in range(0, len(candidates), COST_CHUNK):
            chunk = torch.as_tensor(candidates[start : start + COST_CHUNK], dtype=torch.float32)
            out.append(limb_cost(problem, chunk.to(problem.scan_t.device)).cpu().double().numpy())
    return np.concatenate(out)


def refine_candidates(
    problem: LimbProblem, candidates: Float[np.ndarray, "T 6"], steps: int = 30, lr: float = 0.05
) -> tuple[Float[np.ndarray, "T 6"], Float[np.ndarray, " T"]]:
    """Adam on :func:`limb_cost` from each candidate at once; the candidates and their costs after it."""
    params = torch.tensor(candidates, dtype=torch.float32, device=problem.scan_t.device, requires_grad=True)
    opt = torch.optim.Adam([params], lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        limb_cost(problem, params).sum().backward()
        opt.step()
    final = params.detach().cpu().double().numpy()
    return final, limb_costs(problem, final)


@dataclass(frozen=True)
class LimbSearch:
    """What :func:`search_limbs` did: the pose with each limb's best configuration, and the limbs it moved."""

    pose: Float[np.ndarray, " 72"]
    moved: tuple[str, ...]


def search_limbs(
    sub: BodySubset,
    grid: SDFGrid,
    scan_points: Float[Tensor, "M 3"],
    pose: Float[np.ndarray, " 72"],
    transl: Float[np.ndarray, " 3"],
    betas: Tensor | None,
    outside_weight: float,
    offset: float = 0.0,
    min_gain: float = 0.0,
) -> LimbSearch:
    """Each limb in turn: its candidates scored, the :data:`REFINE_TOP` best (and the fitted
    configuration) refined by :func:`refine_candidates`; the best taken where it beats the fitted
    configuration by more than ``min_gain``."""
    rest = sub.joints.detach().cpu().double().numpy()
    current = np.array(pose, dtype=np.float64)
    moved = []
    for limb in LIMBS:
        up, low = JOINT_INDEX[limb.upper], JOINT_INDEX[limb.lower]
        problem = limb_problem(sub, grid, scan_points, current, transl, betas, limb, outside_weight, offset)
        fitted = np.concatenate([current[3 * up : 3 * up + 3], current[3 * low : 3 * low + 3]])[None]
        fitted_cost = float(limb_costs(problem, fitted)[0])
        cand = limb_candidates(limb, rest)
        cost = limb_costs(problem, cand)
        top = np.concatenate([fitted, cand[np.argsort(cost)[:REFINE_TOP]]])
        refined, refined_cost = refine_candidates(problem, top)
        best = int(np.argmin(refined_cost))
        if refined_cost[best] < fitted_cost - min_gain:
            current[3 * up : 3 * up + 3] = refined[best, :3]
            current[3 * low : 3 * low + 3] = refined[best, 3:]
            moved.append(limb.name)
    return LimbSearch(current, tuple(moved))
