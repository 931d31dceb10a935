"""Registration: pose, translation and the subject's shape fitted to bare scans.

Dimension legend: S shape coefficients.

Per scan, stages of Adam on the objective of :mod:`fite_core.register.objective`:

1. rigid: the root orientation and translation from each starting facing of
   :mod:`fite_core.register.initial`, the other joints held; the ``full_candidates`` best go on;
2. full: every joint, the translation and (for the calibration scan) the betas, learning rates
   decaying on a cosine to ``final_lr_fraction``; the fit with the lowest objective is kept;
3. limbs (``optim.limb_search``): each arm and leg searched over a fixed set of configurations
   (:mod:`fite_core.register.limbs`), the moved pose refined by a full stage of ``sequence_steps``
   steps and kept when its objective is lower: a limb the gradient left in a local minimum (folded
   into the torso, pointing the wrong way) is found again.

A sequence (:func:`register_scans`): every scan's rigid stage first; the calibration scan (the one
named, else the one the canonical start fits best: a canonical, A or T pose) is fitted first,
betas free; then the scans after it in order and those before it in reverse, betas held (their
rigid stage run again in the fitted shape: a subject much shorter or taller than the mean shape
otherwise starts with its feet off the scan's), each also started from its neighbour's fit
(moved onto the scan; ``sequence_steps`` steps, with the
temporal term), the better of its fits kept.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float

from fite_core.body.model import BodyModel
from fite_core.data.fit import Fit
from fite_core.errors import InvalidInputError
from fite_core.progress import NULL_PROGRESS, Progress
from fite_core.register.config import LossWeights, RegisterConfig
from fite_core.register.initial import Start, moved_start, starts
from fite_core.register.inputs import RegisterScan
from fite_core.register.limbs import search_limbs
from fite_core.register.objective import Objective, ScanProblem, Terms, scan_problem
from fite_core.register.posing import BodySubset, body_subset, spread_subset
from fite_core.register.result import RegistrationResult, ScanRegistration, residuals

log = logging.getLogger(__name__)

START_FRESH = "fresh"
START_PREVIOUS = "previous"


@dataclass(frozen=True)
class StageResult:
    """Parameters after a stage and its last terms."""

    pose: Float[np.ndarray, " 72"]
    transl: Float[np.ndarray, " 3"]
    betas: Float[np.ndarray, " S"] | None
    terms: Terms
    steps: int


@contextlib.contextmanager
def torch_threads(count: int | None) -> Iterator[None]:
    """torch's intra-op threads set to ``count`` inside the block (unchanged for ``None``)."""
    if count is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _cosine(step: int, total: int, final: float) -> float:
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * step / max(total, 1)))


def robust_scale(step: int, total: int, weights: LossWeights, rigid: bool) -> float:
    """The scan-to-body scale at ``step``: the wide start in the rigid stage; in the full stage shrinking
    geometrically from the start to the end over ``anneal_fraction`` of the steps."""
    start, end = weights.robust_scale_start_m, weights.robust_scale_m
    if rigid:
        return start
    t = min(step / max(weights.anneal_fraction * total, 1.0), 1.0)
    return start * (end / start) ** t


def outside_scale(step: int, total: int, weights: LossWeights, rigid: bool) -> float:
    """The factor on the outside term at ``step``: 1 in the rigid stage; in the full stage growing
    geometrically from ``outside_start`` to 1 over ``anneal_fraction`` of the steps, so that the
    scan-to-body terms first bring the limbs into the scan's limbs and the one-sided term then keeps
    the body inside (a full weight from the start pushes a limb into whatever lies nearest)."""
    if rigid:
        return 1.0
    t = min(step / max(weights.anneal_fraction * total, 1.0), 1.0)
    return weights.outside_start * (1.0 / weights.outside_start) ** t


def body_to_scan_weight(step: int, total: int, weights: LossWeights, rigid: bool) -> float:
    """The body-to-scan weight at ``step``: full in the rigid stage; in the full stage fading linearly
    to zero over ``anneal_fraction`` of the steps."""
    if rigid:
        return weights.body_to_scan
    t = min(step / max(weights.anneal_fraction * total, 1.0), 1.0)
    return weights.body_to_scan * (1.0 - t)


def run_stage(
    objective: Objective,
    pose: Float[np.ndarray, " 72"],
    transl: Float[np.ndarray, " 3"],
    betas: Float[np.ndarray, " S"] | None,
    steps: int,
    lrs: tuple[float, float, float],
    rigid: bool,
    final_lr: float,
    previous: Float[np.ndarray, " 72"] | None = None,
    progress: Progress = NULL_PROGRESS,
    stage: str = "register",
    every: int = 1,
) -> StageResult:
    """Adam on the objective for ``steps`` steps; ``rigid``: only the root orientation and translation
    move; ``betas`` (when given) move with learning rate ``lrs[2]``; the correspondences are found
    again every ``every`` steps and at the last."""
    device = objective.problem.points.device
    pose_t = torch.tensor(pose[None], dtype=torch.float32, device=device)
    root = pose_t[:, :3].clone().requires_grad_(True)
    joints = pose_t[:, 3:].clone().requires_grad_(not rigid)
    transl_t = torch.tensor(transl[None], dtype=torch.float32, device=device, requires_grad=True)
    groups: list[dict] = [{"params": [root, transl_t], "lr": lrs[1] if not rigid else lrs[0]}]
    if not rigid:
        groups = [{"params": [root, joints], "lr": lrs[0]}, {"params": [transl_t], "lr": lrs[1]}]
    betas_t = None
    if betas is not None:
        betas_t = torch.tensor(betas, dtype=torch.float32, device=device, requires_grad=not rigid)
        if not rigid:
            groups.append({"params": [betas_t], "lr": lrs[2]})
    prev_t = None if previous is None else torch.tensor(previous[None], dtype=torch.float32, device=device)
    opt = torch.optim.Adam(groups)
    base = [g["lr"] for g in opt.param_groups]
    terms = None
    for step in range(steps):
        progress.check_cancelled()
        scale = _cosine(step, steps, final_lr)
        for g, lr in zip(opt.param_groups, base, strict=True):
            g["lr"] = lr * scale
        opt.zero_grad(set_to_none=True)
        sigma = robust_scale(step, steps, objective.weights, rigid)
        pull = body_to_scan_weight(step, steps, objective.weights, rigid)
        inside = outside_scale(step, steps, objective.weights, rigid)
        refresh = step % every == 0 or step == steps - 1
        total, terms = objective(torch.cat([root, joints], 1), transl_t, betas_t, prev_t, sigma, pull, inside, refresh)
        total.backward()
        opt.step()
        progress.update(stage, step + 1, steps, loss=terms.total)
    with torch.no_grad():
        _, terms = objective(torch.cat([root, joints], 1), transl_t, betas_t, prev_t)
    return StageResult(
        pose=torch.cat([root, joints], 1)[0].detach().cpu().double().numpy(),
        transl=transl_t[0].detach().cpu().double().numpy(),
        betas=None if betas_t is None else betas_t.detach().cpu().double().numpy(),
        terms=terms,
        steps=steps,
    )


def best_rigid(
    body: BodyModel,
    sub: BodySubset,
    scan: RegisterScan,
    objective: Objective,
    config: RegisterConfig,
    betas: Float[np.ndarray, " S"] | None,
    progress: Progress = NULL_PROGRESS,
) -> list[StageResult]:
    """The rigid stage from every starting facing, best (lowest objective) first."""
    opt = config.optim
    betas_t = None if betas is None else torch.as_tensor(betas, dtype=torch.float32)
    tried: list[StageResult] = []
    for i, start in enumerate(starts(body, sub, scan.points, objective.problem.shape, opt.yaw_candidates, betas_t)):
        res = run_stage(
            objective, start.pose, start.transl, betas, opt.rigid_steps, (opt.lr_rigid, opt.lr_rigid, 0.0),
            True, opt.final_lr_fraction, progress=progress, stage=f"register.{objective.problem.name}.rigid{i}",
            every=opt.correspondence_every,
        )  # fmt: skip
        tried.append(res)
    return sorted(tried, key=lambda r: r.terms.total)


def full_stage(
    objective: Objective,
    start: StageResult | Start,
    betas: Float[np.ndarray, " S"] | None,
    steps: int,
    config: RegisterConfig,
    fit_betas: bool,
    previous: Float[np.ndarray, " 72"] | None = None,
    progress: Progress = NULL_PROGRESS,
) -> StageResult:
    """Every joint, the translation and (``fit_betas``) the betas from ``start``."""
    opt = config.optim
    res = run_stage(
        objective, start.pose, start.transl, betas if fit_betas else None, steps,
        (opt.lr_pose, opt.lr_transl, opt.lr_betas), False, opt.final_lr_fraction, previous,
        progress, f"register.{objective.problem.name}.fit", opt.correspondence_every,
    )  # fmt: skip
    if not fit_betas:
        res = StageResult(res.pose, res.transl, betas, res.terms, res.steps)
    return res


def limb_refined(
    objective: Objective,
    fitted: StageResult,
    betas: Float[np.ndarray, " S"] | None,
    config: RegisterConfig,
    fit_betas: bool,
    progress: Progress = NULL_PROGRESS,
) -> StageResult:
    """``fitted`` with its limbs searched (:func:`fite_core.register.limbs.search_limbs`) and refined;
    the refined fit when its objective is lower, else ``fitted``."""
    shape = fitted.betas if fit_betas else betas
    found = search_limbs(
        objective.sub, objective.problem.grid, objective.problem.points, fitted.pose, fitted.transl,
        _tensor(shape), 1.0, objective.weights.cloth_offset_m,
    )  # fmt: skip
    if not found.moved:
        return fitted
    begin = StageResult(found.pose, fitted.transl, shape, fitted.terms, 0)
    res = full_stage(objective, begin, shape, config.optim.sequence_steps, config, fit_betas, None, progress)
    name = objective.problem.name
    log.info("%s: limbs %s searched, loss %.4g -> %.4g", name, found.moved, fitted.terms.total, res.terms.total)
    if res.terms.total >= fitted.terms.total:
        return fitted
    return StageResult(res.pose, res.transl, res.betas, res.terms, fitted.steps + res.steps)


def _num_betas(body: BodyModel, config: RegisterConfig) -> int:
    if not config.fit_betas or body.shape_dirs is None:
        return 0
    available = int(body.shape_dirs.shape[2])
    return available if config.num_betas is None else min(config.num_betas, available)


def _order(count: int, first: int) -> list[tuple[int, int | None]]:
    """(scan, neighbour it starts from) in fitting order: ``first``, then after it, then before it."""
    out: list[tuple[int, int | None]] = [(first, None)]
    out += [(i, i - 1) for i in range(first + 1, count)]
    out += [(i, i + 1) for i in range(first - 1, -1, -1)]
    return out


def register_scans(
    scans: Sequence[RegisterScan],
    body: BodyModel,
    config: RegisterConfig,
    calibration: str | None = None,
    progress: Progress = NULL_PROGRESS,
) -> RegistrationResult:
    """Register the scans of one subject, in sequence order (see the module docstring).

    Args:
        scans: the subject's scans, in the order of the sequence.
        body: the body model (its shape space, when it has one, gives the betas).
        config: the settings.
        calibration: the name of the calibration scan (``None``: chosen, see the module docstring).
        progress: progress and cancellation (stages ``register.<scan>.rigid<k>`` and ``register.<scan>.fit``).
    """
    if not scans:
        raise InvalidInputError("no scans to register", "one or more scans of one subject")
    names = [s.name for s in scans]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise InvalidInputError(f"scan names {dupes} given twice", "scans with distinct file names (stems)")
    if calibration is not None and calibration not in names:
        raise InvalidInputError(f"calibration scan {calibration!r} is not among the scans", ", ".join(names[:20]))
    opt = config.optim
    device = opt.device
    with torch_threads(opt.num_threads):
        nb = _num_betas(body, config)
        sub = body_subset(body, spread_subset(body.vertices, body.faces, opt.body_points, opt.seed), nb, device)
        betas = np.zeros(nb) if nb else None
        problems: list[ScanProblem] = []
        objectives: list[Objective] = []
        rigid: list[list[StageResult]] = []
        seconds = [0.0] * len(scans)
        for i, scan in enumerate(scans):
            t0 = time.perf_counter()
            problems.append(scan_problem(scan, config, device))
            objectives.append(Objective(sub, problems[-1], config.loss))
            rigid.append(best_rigid(body, sub, scan, objectives[-1], config, betas, progress))
            seconds[i] += time.perf_counter() - t0
        first = (
            names.index(calibration) if calibration is not None else int(np.argmin([r[0].terms.total for r in rigid]))
        )
        fits: dict[int, StageResult] = {}
        starts_of: dict[int, str] = {}
        for i, neighbour in _order(len(scans), first):
            t0 = time.perf_counter()
            free_betas = neighbour is None and nb > 0
            if neighbour is not None and nb > 0:
                # the starts were placed with the mean shape: place them again in the subject's
                rigid[i] = best_rigid(body, sub, scans[i], objectives[i], config, betas, progress)
            tried: list[tuple[StageResult, str]] = []
            for start in rigid[i][: opt.full_candidates]:
                res = full_stage(objectives[i], start, betas, opt.pose_steps, config, free_betas, None, progress)
                tried.append((res, START_FRESH))
            if neighbour is not None:
                prev = fits[neighbour]
                moved = moved_start(sub, problems[i].shape, prev.pose, _tensor(betas))
                begin = StageResult(prev.pose, moved, betas, prev.terms, 0)
                res = full_stage(objectives[i], begin, betas, opt.sequence_steps, config, False, prev.pose, progress)
                tried.append((res, START_PREVIOUS))
            res, started = min(tried, key=lambda item: item[0].terms.total)
            if opt.limb_search:
                res = limb_refined(objectives[i], res, betas, config, free_betas, progress)
            if free_betas:
                betas = res.betas
            fits[i] = res
            starts_of[i] = started
            seconds[i] += time.perf_counter() - t0
            log.info("registered %s (%s): loss %.4g", names[i], started, res.terms.total)
        out = []
        for i, scan in enumerate(scans):
            res = fits[i]
            fit = Fit(pose=res.pose, transl=res.transl)
            rigid_runs = 2 if i != first and nb > 0 else 1
            steps_done = opt.rigid_steps * opt.yaw_candidates * rigid_runs + res.steps  # the kept fit's full stage
            resid = residuals(body, scan, problems[i], fit, betas, res.terms, steps_done, seconds[i], starts_of[i])
            out.append(ScanRegistration(scan.name, fit, resid))
    return RegistrationResult(
        scans=tuple(out), betas=betas, calibration=names[first], body_name=body.name, config=config
    )


def _tensor(a: np.ndarray | None) -> torch.Tensor | None:
    return None if a is None else torch.as_tensor(a, dtype=torch.float32)
