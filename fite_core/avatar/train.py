"""Stage two's training: several outfits of one subject at once, through the project's one loop.

Shared: the U-Nets, the corrector C and the decoder D (:class:`PointAvatar`); per outfit: its
template and its geometric features (per template point, :class:`GeometricFeatures`, for FITE;
codes on the body's vertices smoothed over the mesh, :mod:`fite_core.avatar.surface_features`,
for the ``pop`` baseline: ``AvatarNetConfig.geom_features``). Every batch holds every outfit, in
equal shares of its ``batch_size`` scans (raised to the number of outfits when smaller; each
outfit's scans shuffled per epoch as the reference shuffles them: :mod:`fite_core.avatar.batches`,
``outfit_sampling``), so BatchNorm's statistics and Adam's moments follow all outfits in the same
proportions at every step and every outfit's features get a gradient at every step (the
reference's one shuffled dataset of all scans is ``outfit_sampling="frames"``); each pose of the
batch carries its own outfit's template points, and one decoder pass normalises over all of them.
All randomness of a step (which scans, which template points, which GT points) comes from
generators seeded by ``(seed, step)`` and ``(seed, [outfit,] epoch)``, so a resumed run repeats
exactly what an uninterrupted one would do, with no extra state in the checkpoint.

Subsampling (the ``cpu`` preset): each pose of a step uses its own random subset of its
template's points (the same count for every pose: ``points_per_step``, or the smallest template
of the batch) and a random subset of its scan's GT points of about the same density, so both
Chamfer directions stay balanced; the whole template is used at animation. Position maps and transforms of the
training poses are computed once, before the first step (through a :class:`PosMapCache`).

The normal and residual terms follow :meth:`LossConfig.normal_weight_at` and
:meth:`LossConfig.residual_weight_at` with the step's fraction of the run in place of the epoch's.

The training settings are :class:`~fite_core.avatar.config.AvatarTrainConfig` (presets in
:data:`~fite_core.avatar.config.AVATAR_TRAIN_PRESETS`); the scans are
:class:`~fite_core.template.inputs.OutfitScans` (checked against the body as stage one checks them).

Dimension legend: K outfits, S scans of an outfit, B batch, N template points, M GT points,
V views, H/W map size, J joints, G C_geom.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from fite_core.avatar.animate import batch_inputs, outfit_tensors
from fite_core.avatar.artefact import Avatar, OutfitEntry
from fite_core.avatar.batches import BatchItem, batch_items, effective_batch
from fite_core.avatar.batchnorm import recalibrate_batchnorm
from fite_core.avatar.config import AVATAR_TRAIN_PRESETS, AvatarTrainConfig
from fite_core.avatar.diagnostics import mode_agreement
from fite_core.avatar.losses import avatar_loss
from fite_core.avatar.model import AvatarOutput, PointAvatar
from fite_core.avatar.posing import Skeleton
from fite_core.avatar.render import PosMapCache
from fite_core.avatar.surface_features import build_geometric_features
from fite_core.body.canonical import canonical_pose
from fite_core.body.loaders import load_body
from fite_core.body.model import BodyModel
from fite_core.errors import IncompatibleArtefactError, InvalidInputError
from fite_core.progress import NULL_PROGRESS, Progress
from fite_core.template.artefact import Template
from fite_core.template.inputs import OutfitScans
from fite_core.train import Callback, LossOutput, TrainLoopConfig, TrainResult, run_training

log = logging.getLogger(__name__)

TASK_NAME = "avatar"


def check_templates(outfits: list[OutfitScans], templates: list[Template], body: BodyModel) -> None:
    """One template per outfit, all made for ``body``, distinct outfit names."""
    if len(outfits) != len(templates):
        raise InvalidInputError(
            f"{len(outfits)} outfit folders but {len(templates)} templates", "one template per outfit folder, in order"
        )
    if not outfits:
        raise InvalidInputError("no outfits", "at least one outfit folder with its template")
    names = [o.name for o in outfits]
    if len(set(names)) != len(names):
        raise InvalidInputError(f"outfit names {names} repeat", "distinct outfit names")
    fp = body.fingerprint()
    for o, t in zip(outfits, templates, strict=True):
        t.check_body(fp, source=f"template of {o.name}")
        if t.point_weights.shape[1] != body.num_joints:
            raise IncompatibleArtefactError(
                f"template of {o.name} has {t.point_weights.shape[1]} weight columns", f"{body.num_joints} (the body's)"
            )


def _rows(x: torch.Tensor, sel: torch.Tensor | None, dim: int = 0) -> torch.Tensor:
    """``x``'s rows ``sel`` along ``dim`` (all of them for None)."""
    return x if sel is None else x.index_select(dim, sel)


@dataclass(frozen=True)
class StepBatch:
    """One step's inputs: per pose of the batch, its outfit's template points (a random subset), their
    weights, features and view coordinates, the pose's maps and transforms, and its scan's GT points."""

    items: list[BatchItem]
    posmaps: Float[Tensor, "B V 3 H W"]
    points: Float[Tensor, "B N 3"]
    weights: Float[Tensor, "B N J"]
    geom: Float[Tensor, "B N G"]
    transforms: Float[Tensor, "B J 4 4"]
    transl: Float[Tensor, "B 3"]
    uv: Float[Tensor, "B V N 2"]
    gt_points: Float[Tensor, "B M 3"]
    gt_normals: Float[Tensor, "B M 3"]


class _Prepared:
    """One outfit's constant training tensors."""

    def __init__(self, scans: OutfitScans, entry: OutfitEntry, inputs: Any, device: str) -> None:
        self.scans = scans
        self.entry = entry
        self.inputs = inputs  # BatchInputs of all scans
        self.tensors = outfit_tensors(entry, device)
        self.gt = [torch.as_tensor(p, device=device) for p in scans.points]
        self.gt_n = [torch.as_tensor(n, device=device) for n in scans.normals]


class AvatarTrainTask:
    """The :class:`~fite_core.train.TrainTask` of stage two (see the module docstring)."""

    name = TASK_NAME

    def __init__(
        self,
        outfits: list[OutfitScans],
        entries: list[OutfitEntry],
        skeleton: Skeleton,
        config: AvatarTrainConfig,
        progress: Progress = NULL_PROGRESS,
        cache: PosMapCache | None = None,
    ) -> None:
        self.config = config
        self.skeleton = skeleton
        dev = config.device
        net_cfg = replace(config.net, device=dev)
        torch.manual_seed(config.seed)
        self.model = PointAvatar(net_cfg)
        geom = build_geometric_features(entries, net_cfg, config.lr_geom, config.lr_net, dev)
        self.geom = geom.module  # per_point or body_surface (net.geom_features): forward(outfit) -> N x G
        self.modules: dict[str, torch.nn.Module] = {"net": self.model, "geom": self.geom}
        self.optimizer = torch.optim.Adam(
            [{"params": list(self.model.parameters()), "lr": config.lr_net}, *geom.param_groups]
        )
        cache = cache if cache is not None else PosMapCache()
        self.outfits: list[_Prepared] = []
        for k, (o, e) in enumerate(zip(outfits, entries, strict=True)):
            progress.update("avatar.posmaps", k, len(outfits))
            inputs = batch_inputs(e, skeleton, config.render, o.poses, o.transl, cache, dev)
            self.outfits.append(_Prepared(o, e, inputs, dev))
        progress.update("avatar.posmaps", len(outfits), len(outfits))
        self.uv = {p.entry.name: self.model.project_template(p.tensors["points"]) for p in self.outfits}
        self.total_steps = config.total_steps([o.num_scans for o in outfits])

    def _rng(self, step: int) -> np.random.Generator:
        return np.random.default_rng([self.config.seed, step])

    def batch(self, step: int) -> list[BatchItem]:
        """The (outfit, scan) pairs of step ``step``'s batch, drawn from all outfits."""
        cfg = self.config
        counts = [p.scans.num_scans for p in self.outfits]
        return batch_items(counts, step, cfg.batch_size, cfg.seed, cfg.outfit_sampling)  # type: ignore[arg-type]

    def step_batch(self, step: int) -> StepBatch:
        """Everything step ``step`` feeds the model and the loss (see the module docstring)."""
        cfg = self.config
        items = self.batch(step)
        rng = self._rng(step)
        preps = [self.outfits[it.outfit] for it in items]
        n = min(p.entry.num_points for p in preps)
        if cfg.points_per_step:
            n = min(n, cfg.points_per_step)
        m = min(p.gt[it.scan].shape[0] for p, it in zip(preps, items, strict=True))
        if cfg.gt_points_per_step:
            m = min(m, cfg.gt_points_per_step)
        pts, w, geom, uv, posmaps, transforms, transl, gt, gt_n = ([] for _ in range(9))
        features = {p.entry.name: self.geom(p.entry.name) for p in preps}  # once per outfit of the batch
        for prep, it in zip(preps, items, strict=True):
            t = prep.tensors
            rows = features[prep.entry.name]
            sel = (
                torch.as_tensor(np.sort(rng.choice(prep.entry.num_points, size=n, replace=False)), device=rows.device)
                if n < prep.entry.num_points
                else None
            )
            pts.append(_rows(t["points"], sel))
            w.append(_rows(t["point_weights"], sel))
            geom.append(_rows(rows, sel))
            uv.append(_rows(self.uv[prep.entry.name], sel, dim=1))
            x = prep.inputs
            posmaps.append(x.posmaps[it.scan])
            transforms.append(x.transforms[it.scan])
            transl.append(x.transl[it.scan])
            g = torch.as_tensor(rng.choice(prep.gt[it.scan].shape[0], size=m, replace=False))
            gt.append(prep.gt[it.scan][g])
            gt_n.append(prep.gt_n[it.scan][g])
        return StepBatch(
            items=items,
            posmaps=torch.stack(posmaps),
            points=torch.stack(pts),
            weights=torch.stack(w),
            geom=torch.stack(geom),
            transforms=torch.stack(transforms),
            transl=torch.stack(transl),
            uv=torch.stack(uv),
            gt_points=torch.stack(gt),
            gt_normals=torch.stack(gt_n),
        )

    def forward(self, b: StepBatch) -> AvatarOutput:
        """The model on a step's batch (in the modules' current train/eval mode)."""
        return self.model(b.posmaps, b.points, b.weights, b.geom, b.transforms, b.transl, b.uv)

    def compute_loss(self, step: int) -> LossOutput:
        cfg = self.config
        b = self.step_batch(step)
        out = self.forward(b)
        total = max(self.total_steps, 1)
        w_normal = cfg.loss.normal_weight_at(step, total)
        w_residual = cfg.loss.residual_weight_at(step, total)
        terms = avatar_loss(out, b.geom, b.gt_points, b.gt_normals, cfg.loss, w_normal, residual_weight=w_residual)
        return LossOutput(total=terms.total, terms={k: v for k, v in terms.as_dict().items() if k != "total"})

    def extra_state(self) -> dict[str, Any]:
        return {"outfits": [p.entry.name for p in self.outfits]}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        names = [p.entry.name for p in self.outfits]
        if list(state.get("outfits", [])) != names:
            raise IncompatibleArtefactError(f"checkpoint has outfits {state.get('outfits')}", f"the outfits {names}")


class TaskMonitor(Protocol):
    """A loop callback that needs the training task (its networks and features) to do its work."""

    def bind(self, task: AvatarTrainTask) -> Callback: ...


@dataclass(frozen=True)
class AvatarTrainResult:
    """The trained avatar and the loop's result."""

    avatar: Avatar
    train: TrainResult


def _num_threads(n: int | None) -> Any:
    class _Threads:
        def __enter__(self) -> None:
            self.before = torch.get_num_threads()
            if n is not None:
                torch.set_num_threads(n)

        def __exit__(self, *exc: object) -> None:
            torch.set_num_threads(self.before)

    return _Threads()


def entries_from_templates(outfits: list[OutfitScans], templates: list[Template], geom_dim: int) -> list[OutfitEntry]:
    """Outfit entries (features zero until trained) named after the outfits."""
    return [
        OutfitEntry.from_template(o.name, t, np.zeros((t.points.shape[0], geom_dim), np.float32))
        for o, t in zip(outfits, templates, strict=True)
    ]


def train_avatar(
    outfits: list[OutfitScans],
    templates: list[Template],
    config: AvatarTrainConfig,
    body: BodyModel | None = None,
    progress: Progress = NULL_PROGRESS,
    checkpoint_path: str | Path | None = None,
    resume_from: str | Path | None = None,
    summary: dict[str, Any] | None = None,
    monitors: Sequence[TaskMonitor] = (),
) -> AvatarTrainResult:
    """Train stage two on ``outfits`` (one template each, same order) and build the avatar.

    ``body`` defaults to the first outfit folder's ``body.npz`` (or the built-in body).
    Raises :class:`InvalidInputError` / :class:`IncompatibleArtefactError` before any training
    on mismatched inputs. Nothing is written but the checkpoint; save the avatar with
    :meth:`Avatar.save`. ``monitors`` are bound to the training task (``monitor.bind(task)``) and
    run as callbacks of the loop (e.g. :class:`~fite_core.eval.convergence.ConvergenceMonitor`).
    """
    if body is None:
        body = load_body(outfits[0].body_path) if outfits and outfits[0].body_path else load_body("default")
    check_templates(outfits, templates, body)
    skeleton = Skeleton.from_body(body, canonical_pose())
    entries = entries_from_templates(outfits, templates, config.net.geom_dim)
    with _num_threads(config.num_threads):
        task = AvatarTrainTask(outfits, entries, skeleton, config, progress)
        loop = TrainLoopConfig(
            max_steps=task.total_steps, grad_clip_norm=config.grad_clip_norm, checkpoint_every=config.checkpoint_every
        )
        result = run_training(
            task,
            loop,
            progress,
            callbacks=[m.bind(task) for m in monitors],
            checkpoint_path=checkpoint_path,
            resume_from=resume_from,
            meta={"config": config.to_dict()},
        )
        if config.recalibrate_batchnorm:
            recalibrate_batchnorm(task)
        agreement = mode_agreement(task)
    log.info(
        "stage two: BatchNorm train/eval-mode Chamfer on the training batches %.4g / %.4g (x%.3f)",
        agreement.train_mode,
        agreement.eval_mode,
        agreement.ratio,
    )
    trained = {
        e.name: replace(e, geom=task.geom(e.name).detach().cpu().numpy().astype(np.float32), _mesh=[]) for e in entries
    }
    last = result.history[-1] if result.history else {}
    info = {
        "steps": result.steps_done,
        "final_loss": result.final_loss,
        "final_terms": last,
        "seconds": result.seconds,
        "config": config.to_dict(),
        "outfits": {o.name: o.num_scans for o in outfits},
        "batch": effective_batch([o.num_scans for o in outfits], config.batch_size, config.outfit_sampling),  # type: ignore[arg-type]
        "batchnorm": agreement.to_dict(),
    } | (summary or {})
    avatar = Avatar(
        net_config=config.net,
        render_config=config.render,
        state={k: v.detach().cpu().clone() for k, v in task.model.state_dict().items()},
        skeleton=skeleton,
        outfits=trained,
        body_fingerprint=body.fingerprint(),
        skinning_fingerprint={
            t_e.name: t.meta.get("skinning_fingerprint") for t_e, t in zip(entries, templates, strict=True)
        },
        summary=info,
    )
    log.info("stage two: %d steps, final loss %.4g", result.steps_done, result.final_loss)
    return AvatarTrainResult(avatar=avatar, train=result)


__all__ = ["AVATAR_TRAIN_PRESETS", "AvatarTrainConfig", "AvatarTrainResult", "AvatarTrainTask", "train_avatar"]
