"""Stage one end to end: train the occupancy network on an outfit's scans, extract the template.

The skinning field is fixed, so the canonical correspondences of a posed sample set never change:
in ``cached`` mode they are searched once per sample set (a new set every
``correspondence.resample_every`` steps) and training runs on the cache; ``recompute`` searches
at every step, as the reference does. Both go through :func:`fite_core.train.run_training`.

The settings are :class:`~fite_core.template.config.StageOneConfig` (presets in
:data:`~fite_core.template.config.STAGE_ONE_PRESETS`).

Dimension legend: S scans, B batch (scans), N points per scan, I candidates, J joints.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from dataclasses import field as dataclass_field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jaxtyping import Bool, Float, Int

from fite_core.body.lbs import skin_points
from fite_core.body.model import BodyModel
from fite_core.errors import InvalidInputError
from fite_core.progress import NULL_PROGRESS, Progress
from fite_core.skinning.field import SkinningField
from fite_core.template.aggregation import evaluation_logits, masked_bce, training_occupancy
from fite_core.template.artefact import Template
from fite_core.template.config import StageOneConfig
from fite_core.template.correspondence import CorrespondenceSearch, pose_transforms
from fite_core.template.correspondence_modes import CorrespondenceProvider, make_correspondence_provider
from fite_core.template.extract import (
    Cube,
    ExtractedSurface,
    evaluate_grid,
    even_surface_points,
    mesh_level_set,
    query_weights,
    template_pose_index,
)
from fite_core.template.inputs import OutfitScans
from fite_core.template.network import OccupancyNetwork
from fite_core.template.sampling import TrainingSamples, inside_mask, sample_training_set
from fite_core.train import LossOutput, PeriodicStop, StepInfo, TrainLoopConfig, TrainResult, run_training

log = logging.getLogger(__name__)

TASK_NAME = "template"
FIDELITY_STREAM = 7  # seed stream of the template-fidelity points
FIDELITY_PADDING_M = 0.1  # the posed template is scored in each scan's box grown by this


def sample_iou(prob_inside: torch.Tensor, labels: torch.Tensor) -> float:
    """IoU of predicted-inside (prob > 0.5) and labelled-inside points."""
    pred = prob_inside > 0.5
    lab = labels > 0.5
    union = (pred | lab).sum()
    return float((pred & lab).sum() / union) if union > 0 else 1.0


class TemplateTask:
    """Stage one as a :class:`fite_core.train.TrainTask`."""

    name = TASK_NAME

    def __init__(
        self,
        outfit: OutfitScans,
        body: BodyModel,
        field: SkinningField,
        config: StageOneConfig,
        progress: Progress = NULL_PROGRESS,
    ) -> None:
        field.check_body(body)
        self.outfit = outfit
        self.body = body
        self.field = field
        self.config = config
        self.progress = progress
        mcfg = config.model
        self.device = torch.device(mcfg.device)
        torch.manual_seed(mcfg.seed)
        self.network = OccupancyNetwork(mcfg.network).to(self.device)
        self.modules = {"network": self.network}
        self.optimizer = torch.optim.Adam(self.network.parameters(), lr=config.train.lr)
        corner = torch.as_tensor(field.cube.corner, dtype=torch.float32)
        bounds = torch.stack([corner, corner + field.cube.side]).to(self.device)
        search = CorrespondenceSearch(field.query, mcfg.correspondence, bounds)
        # canonical -> each scan's pose, per joint: the search's and template_consistency's
        self.transforms = pose_transforms(body, outfit.poses, field.canonical_pose).to(self.device)
        self.provider: CorrespondenceProvider = make_correspondence_provider(search, self.transforms)
        self.poses = torch.as_tensor(outfit.poses, dtype=torch.float32, device=self.device)
        self.sample_set_index = -1
        self.samples: TrainingSamples | None = None
        self.search_seconds = 0.0
        self.last_iou = float("nan")
        self.best = BestWeights()
        self._volumes: ScanVolumes | None = None

    # ------------------------------------------------------------------ samples
    def _draw(self, set_index: int) -> None:
        rng = np.random.default_rng([self.config.model.seed, set_index])
        t0 = time.perf_counter()
        samples = sample_training_set(self.outfit.scans, self.config.model.sampling, rng, device=self.device)
        self.samples = self.provider.prepare(samples)
        self.search_seconds += time.perf_counter() - t0
        self.sample_set_index = set_index

    def _ensure_samples(self, step: int) -> TrainingSamples:
        set_index = step // self.config.model.correspondence.resample_every
        if set_index != self.sample_set_index or self.samples is None:
            self._draw(set_index)
        assert self.samples is not None
        return self.samples

    def _batch_rows(self, step: int) -> torch.Tensor:
        num = len(self.outfit)
        size = min(self.config.train.batch_scans, num)
        gen = torch.Generator().manual_seed(self.config.model.seed * 1_000_003 + step)
        return torch.randperm(num, generator=gen)[:size]

    # ------------------------------------------------------------------ TrainTask
    def compute_loss(self, step: int) -> LossOutput:
        samples = self._ensure_samples(step)
        batch = samples.select(self._batch_rows(step))
        t0 = time.perf_counter()
        corr = self.provider.get(batch)
        self.search_seconds += time.perf_counter() - t0
        pose = self.poses[batch.scan_index]
        occ = training_occupancy(self.network, corr.candidates, corr.valid, pose, self.config.model.aggregation)
        loss = masked_bce(occ.value, batch.labels, occ.has_candidate)
        covered = float(occ.has_candidate.float().mean())
        return LossOutput(loss, {"bce": float(loss.detach()), "covered": covered})

    @torch.no_grad()
    def current_sample_iou(self) -> float:
        """Posed-space IoU of the evaluation occupancy (max over candidates) on the current set."""
        samples = self.samples
        if samples is None:
            return 0.0
        self.network.eval()
        try:
            corr = self.provider.get(samples)
            logits = evaluation_logits(self.network, corr.candidates, corr.valid, self.poses[samples.scan_index])
            iou = sample_iou(torch.sigmoid(logits.value), samples.labels)
        finally:
            self.network.train()
        self.last_iou = iou
        return iou

    def extra_state(self) -> dict[str, Any]:
        return {"sample_set_index": self.sample_set_index, "best": asdict(self.best)}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        # The sample set is redrawn deterministically from its index on the next step.
        self.sample_set_index = -1
        self.samples = None
        if "best" in state:
            self.best = BestWeights(**state["best"])

    @property
    def volumes(self) -> ScanVolumes:
        """The evaluation set of :func:`template_consistency` (drawn on first use)."""
        if self._volumes is None:
            self._volumes = scan_volumes(self.outfit, self.config.train.fidelity_points, self.config.model.seed)
        return self._volumes

    def keep_if_best(self, step: int) -> float:
        """Score the current weights (:func:`template_fidelity`); keep a copy if they are the
        best so far, or within ``keep_best_tolerance`` of it (see :class:`BestWeights`)."""
        tcfg = self.config.train
        score = template_fidelity(self, tcfg.fidelity_resolution)
        self.network.train()
        best = self.best
        best.history.append((step, score))
        best.best = max(best.best, score)
        if score >= best.best - tcfg.keep_best_tolerance:
            best.score, best.step = score, step
            best.state = {k: v.detach().clone() for k, v in self.network.state_dict().items()}
        log.info("stage one %s: step %d, template fidelity %.4f", self.outfit.name, step, score)
        return score


@dataclass
class BestWeights:
    """The weights :meth:`TemplateTask.keep_if_best` chose so far (``state`` None: none yet).

    Attributes:
        best: the highest score of any check.
        score, step, state: the chosen check: the latest one scoring within the tolerance of the
            best at its time (a later check that is as good, within the score's noise, has trained
            longer).
        history: (step, score) of every check.
    """

    best: float = -1.0
    score: float = -1.0
    step: int = 0
    state: dict[str, torch.Tensor] | None = None
    history: list[tuple[int, float]] = dataclass_field(default_factory=list)


@dataclass(frozen=True)
class StageOneResult:
    """Outcome of :func:`train_template`.

    Attributes:
        fidelity: (step, score) of every :func:`template_fidelity` check (``keep_best``).
        template_step: the step whose weights the template was extracted from.
    """

    template: Template
    train: TrainResult
    sample_iou: float
    search_seconds: float
    fidelity: tuple[tuple[int, float], ...] = ()
    template_step: int = 0


def extract_surface(task: TemplateTask, resolution: int) -> ExtractedSurface:
    """The network's canonical surface conditioned on the template pose (paper Eq. 7), at ``resolution``."""
    cfg = task.config.extraction
    idx = template_pose_index(task.outfit.poses)
    pose = task.poses[idx : idx + 1]
    network = task.network.eval()
    code = network.embed_pose(pose)

    def logit_fn(points: torch.Tensor) -> torch.Tensor:
        return network.decode(points, code.expand(points.shape[0], -1))

    cube = Cube(centre=np.asarray(task.field.cube.centre), side=float(task.field.cube.side))
    grid = evaluate_grid(logit_fn, cube, resolution, cfg.chunk, task.device, task.progress)
    return mesh_level_set(grid, cube, cfg.level)


@dataclass(frozen=True)
class ScanVolumes:
    """Fixed uniform points in each training scan's box (translation removed, padded by
    ``FIDELITY_PADDING_M``) and whether each lies inside that scan: the evaluation set of
    :func:`template_consistency`, drawn once so that successive checks compare alike."""

    points: tuple[Float[np.ndarray, "Q 3"], ...]
    inside: tuple[Bool[np.ndarray, " Q"], ...]


def scan_volumes(outfit: OutfitScans, num_points: int, seed: int = 0) -> ScanVolumes:
    """The :class:`ScanVolumes` of an outfit's scans (``num_points`` per scan)."""
    rng = np.random.default_rng([seed, FIDELITY_STREAM])
    points, inside = [], []
    for scan in outfit.scans:
        verts = scan.vertices - scan.transl
        lo, hi = verts.min(0) - FIDELITY_PADDING_M, verts.max(0) + FIDELITY_PADDING_M
        q = rng.uniform(lo, hi, size=(num_points, 3))
        points.append(q)
        inside.append(inside_mask(verts, scan.faces, q))
    return ScanVolumes(tuple(points), tuple(inside))


def template_consistency(
    task: TemplateTask, vertices: Float[np.ndarray, "M 3"], faces: Int[np.ndarray, "K 3"]
) -> Float[np.ndarray, " S"]:
    """Per training scan: the volumetric IoU, in posed space, of the canonical mesh posed by LBS
    (the field's weights) to that scan's pose and the scan itself, on :attr:`TemplateTask.volumes`.

    Stage two starts from exactly this: one template posed by LBS to every pose. A template that
    lost a part the scans have (the lower dress at a bent-knee template pose, say) scores low on
    the poses that show that part, even where the template pose's own scan cannot tell.
    """
    volumes = task.volumes
    weights = torch.as_tensor(
        query_weights(task.field.query, vertices, task.config.extraction.chunk, task.device), dtype=torch.float32
    )
    transforms = task.transforms.cpu()
    canonical = torch.as_tensor(vertices, dtype=torch.float32)[None]
    out = np.empty(len(task.outfit))
    for s in range(len(task.outfit)):
        posed = skin_points(canonical, weights, transforms[s : s + 1])[0].numpy()
        pred = inside_mask(posed, faces, volumes.points[s])
        union = (pred | volumes.inside[s]).sum()
        out[s] = float((pred & volumes.inside[s]).sum() / union) if union else 1.0
    return out


def template_fidelity(task: TemplateTask, resolution: int) -> float:
    """How well the template the network would give now explains all training scans, without
    ground truth: the mean of :func:`template_consistency` of the canonical surface at the
    template pose (:func:`extract_surface`, a coarse grid). 0 when the network has no surface in
    the cube yet."""
    try:
        surface = extract_surface(task, resolution)
    except InvalidInputError:
        return 0.0
    mesh = surface.mesh
    return float(template_consistency(task, np.asarray(mesh.vertices), np.asarray(mesh.faces)).mean())


def extract_from_task(task: TemplateTask, body: BodyModel, field: SkinningField) -> Template:
    """Extract the template of the trained network (paper Eq. 7) with the field's weights."""
    cfg = task.config.extraction
    idx = template_pose_index(task.outfit.poses)
    surface = extract_surface(task, cfg.resolution)
    mesh = surface.mesh
    points, normals = even_surface_points(mesh, cfg.num_points, seed=task.config.model.seed)
    with torch.no_grad():
        body_canonical = body.pose(field.canonical_pose, use_pose_blendshapes=False).vertices[0].numpy()
    meta = {
        "outfit": task.outfit.name,
        "body_fingerprint": body.fingerprint(),
        "skinning_fingerprint": field.fingerprint(),
        "config": task.config.to_dict(),
        "template_scan": str(task.outfit.paths[idx]),
        "dropped_components": surface.dropped_components,
        "watertight": bool(mesh.is_watertight),
    }
    return Template(
        vertices=np.asarray(mesh.vertices),
        faces=np.asarray(mesh.faces),
        vertex_weights=query_weights(field.query, np.asarray(mesh.vertices), cfg.chunk, task.device),
        points=points,
        normals=normals,
        point_weights=query_weights(field.query, points, cfg.chunk, task.device),
        body_vertices=body_canonical,
        template_pose=task.outfit.poses[idx],
        meta=meta,
    )


@dataclass
class KeepBest:
    """Loop callback: :meth:`TemplateTask.keep_if_best` every ``every`` steps and at the last step,
    so that the final checkpoint holds every check. Never stops training."""

    task: TemplateTask
    every: int

    def __call__(self, info: StepInfo) -> bool:
        if info.step % self.every == 0 or info.step == info.total:
            self.task.keep_if_best(info.step)
        return False


def train_template(
    outfit: OutfitScans,
    body: BodyModel,
    field: SkinningField,
    config: StageOneConfig,
    progress: Progress = NULL_PROGRESS,
    checkpoint_path: str | Path | None = None,
    resume_from: str | Path | None = None,
) -> StageOneResult:
    """Train stage one on ``outfit`` and extract its template."""
    with torch_threads(config.train.num_threads):
        return _train_template(outfit, body, field, config, progress, checkpoint_path, resume_from)


@contextmanager
def torch_threads(num_threads: int | None) -> Iterator[None]:
    """Run the block with ``num_threads`` torch threads (``None``: unchanged), then restore."""
    before = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _train_template(
    outfit: OutfitScans,
    body: BodyModel,
    field: SkinningField,
    config: StageOneConfig,
    progress: Progress,
    checkpoint_path: str | Path | None,
    resume_from: str | Path | None,
) -> StageOneResult:
    task = TemplateTask(outfit, body, field, config, progress)
    tcfg = config.train
    callbacks = []
    if tcfg.keep_best:  # before the stop: the step that stops is scored too
        callbacks.append(KeepBest(task, tcfg.check_every))
    if tcfg.stop_sample_iou is not None:
        target = tcfg.stop_sample_iou
        callbacks.append(PeriodicStop(tcfg.check_every, lambda step: task.current_sample_iou() >= target))
    loop = TrainLoopConfig(
        max_steps=tcfg.steps,
        grad_clip_norm=tcfg.grad_clip_norm,
        checkpoint_every=tcfg.checkpoint_every,
        report_every=1,
    )
    result = run_training(
        task,
        loop,
        progress,
        callbacks,
        checkpoint_path=checkpoint_path,
        resume_from=resume_from,
        meta={"config": config.to_dict(), "outfit": outfit.name},
    )
    iou = task.current_sample_iou()
    progress.check_cancelled()
    template_step = result.steps_done
    if tcfg.keep_best:
        if not task.best.history or task.best.history[-1][0] != result.steps_done:
            task.keep_if_best(result.steps_done)
        if task.best.state is not None:
            task.network.load_state_dict(task.best.state)
            template_step = task.best.step
    template = extract_from_task(task, body, field)
    template.meta["template_step"] = template_step
    template.meta["train_steps"] = result.steps_done  # stage one's budget, stated in evaluation tables
    if task.best.history:
        template.meta["template_fidelity"] = round(task.best.score, 4)
    log.info(
        "stage one %s: %d steps, sample IoU %.3f, template of step %d",
        outfit.name,
        result.steps_done,
        iou,
        template_step,
    )
    return StageOneResult(
        template=template,
        train=result,
        sample_iou=iou,
        search_seconds=task.search_seconds,
        fidelity=tuple(task.best.history),
        template_step=template_step,
    )
