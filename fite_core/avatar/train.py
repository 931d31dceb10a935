"""Stage two's training: several outfits of one subject at once, through the project's one loop.

Shared: the U-Nets, the corrector C and the decoder D (:class:`PointAvatar`); per outfit: its
template and its geometric features (:class:`GeometricFeatures`). Step ``s`` trains outfit
``s mod K`` (round robin) on ``batch_size`` of its training scans. All randomness of a step
(which scans, which template points, which GT points) comes from a generator seeded by
``(seed, step)``, so a resumed run repeats exactly what an uninterrupted one would do, with no
extra state in the checkpoint.

Subsampling (the ``cpu`` preset): each step uses a random subset of the template points and, per
scan, a random subset of the GT points of about the same density, so both Chamfer directions
stay balanced; the whole template is used at animation. Position maps and transforms of the
training poses are computed once, before the first step (through a :class:`PosMapCache`).

The normal term follows :meth:`LossConfig.normal_weight_at` with the step's fraction of the run
in place of the epoch's.

Dimension legend: K outfits, S scans of an outfit, B batch, N template points, M GT points.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jaxtyping import Float

from fite_core.avatar.animate import batch_inputs, outfit_tensors
from fite_core.avatar.artefact import Avatar, OutfitEntry
from fite_core.avatar.config import AvatarNetConfig, CorrectorConfig, DecoderConfig, LossConfig, UNetConfig
from fite_core.avatar.decoder import GeometricFeatures
from fite_core.avatar.losses import avatar_loss
from fite_core.avatar.model import PointAvatar
from fite_core.avatar.posing import Skeleton
from fite_core.avatar.render import PosMapCache, RenderConfig
from fite_core.body.canonical import canonical_pose
from fite_core.body.loaders import load_body
from fite_core.body.model import BodyModel
from fite_core.data.scan import load_scan
from fite_core.errors import IncompatibleArtefactError, InvalidInputError
from fite_core.progress import NULL_PROGRESS, Progress
from fite_core.template.artefact import Template
from fite_core.train import LossOutput, TrainLoopConfig, TrainResult, run_training

log = logging.getLogger(__name__)

TASK_NAME = "avatar"
TRAIN_SPLIT = "train"
BODY_FILE = "body.npz"


@dataclass(frozen=True)
class AvatarTrainConfig:
    """Stage two's training settings.

    Attributes:
        net: the networks (a preset of :class:`AvatarNetConfig`).
        render: the position maps (its resolution must equal the U-Nets').
        loss: loss weights and normal schedule.
        lr_net: Adam learning rate of the U-Nets, C and D (the reference: 3e-4).
        lr_geom: Adam learning rate of the geometric features (the reference: 5e-4).
        batch_size: scans per step (the reference: 4).
        epochs: passes over every training scan when ``steps`` is None (the reference: 401).
        steps: total optimizer steps (None: from ``epochs``).
        points_per_step: template points used per step (None: all).
        gt_points_per_step: GT points per scan per step (None: all).
        num_threads: torch threads during training (None: leave torch's setting).
        seed: seed of the features' init and of every step's sampling.
        checkpoint_every: steps between checkpoints (0: at the end / on cancellation only).
        grad_clip_norm: global gradient-norm clip (None: none).
        device: torch device.
    """

    net: AvatarNetConfig = field(default_factory=lambda: AvatarNetConfig.preset("paper"))
    render: RenderConfig = field(default_factory=lambda: RenderConfig.preset("paper"))
    loss: LossConfig = field(default_factory=LossConfig)
    lr_net: float = 3e-4
    lr_geom: float = 5e-4
    batch_size: int = 4
    epochs: int = 401
    steps: int | None = None
    points_per_step: int | None = None
    gt_points_per_step: int | None = None
    num_threads: int | None = None
    seed: int = 0
    checkpoint_every: int = 0
    grad_clip_norm: float | None = None
    device: str = "cpu"

    def __post_init__(self) -> None:
        for name in ("lr_net", "lr_geom"):
            if not getattr(self, name) > 0:
                raise InvalidInputError(f"{name} = {getattr(self, name)!r}", "a positive learning rate")
        for name in ("batch_size", "epochs", "steps", "points_per_step", "gt_points_per_step", "num_threads"):
            value = getattr(self, name)
            low = 0 if name == "steps" else 1
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < low):
                what = "an integer >= 0" if name == "steps" else "a positive integer"
                raise InvalidInputError(f"{name} = {value!r}", what + ("" if name == "batch_size" else " or None"))
        if self.render.resolution != self.net.resolution:
            raise InvalidInputError(
                f"render resolution {self.render.resolution} != U-Net resolution {self.net.resolution}",
                "the same resolution for the position maps and the networks",
            )
        if self.render.num_views != self.net.num_views:
            raise InvalidInputError(f"{self.render.num_views} render views", f"{self.net.num_views} (one per U-Net)")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> AvatarTrainConfig:
        """``paper`` (reference sizes, 401 epochs), ``cpu`` or ``tiny`` (for smoke tests only;
        quality is poor), see :data:`AVATAR_TRAIN_PRESETS`; fields replaced by keyword
        (``preset("tiny", steps=12)``)."""
        if name not in AVATAR_TRAIN_PRESETS:
            raise InvalidInputError(f"unknown avatar training preset {name!r}", " | ".join(AVATAR_TRAIN_PRESETS))
        return replace(AVATAR_TRAIN_PRESETS[name], **overrides)

    def total_steps(self, scans_per_outfit: list[int]) -> int:
        """``steps``, or ``epochs`` x the steps of one pass over every outfit's scans."""
        if self.steps is not None:
            return self.steps
        return self.epochs * sum(math.ceil(s / self.batch_size) for s in scans_per_outfit)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["net"] = self.net.to_dict()
        d["render"] = self.render.to_dict()
        d["loss"] = self.loss.to_dict()
        return d


# cpu: the cpu networks at 128², 2000 template and 2000 GT points per scan per step; 1 thread
# (on the shared 2-core box one thread was as fast as two). Steps chosen so that three outfits
# train in well under 45 min: see bench/bench_avatar.py (seconds per step) and the report.
CPU_STEPS = 1500
CPU_POINTS_PER_STEP = 2000
CPU_GT_POINTS_PER_STEP = 2000

# tiny: for smoke tests only; quality is poor. 32² maps and small networks (below), 30 steps of
# 500 template and 500 GT points per scan, learning rates 1e-3 (at 3e-4 the loss does not move in
# 30 steps), 1 thread, a checkpoint every 5 steps (a run killed mid-way resumes from a step > 0).
# The reference rasteriser: no OpenGL, so it runs in any process (a forked Celery worker
# included, where OSMesa may be unusable) and at 32² it costs no more than OSMesa. Measured on a
# `fite synth --outfits skirt --frames 6` tiny template (3 scans, 2 cores): about 1 s of training.
TINY_RESOLUTION = 32
TINY_STEPS = 30
TINY_LR = 1e-3
TINY_BACKEND = "reference"
TINY_NET = AvatarNetConfig(
    unet=UNetConfig(resolution=TINY_RESOLUTION, widths=(4, 8, 16, 16), out_channels=8),
    decoder=DecoderConfig(trunk_widths=(64, 64), head_widths=(64,)),
    corrector=CorrectorConfig(hidden_widths=(16, 16)),
    geom_dim=16,
)

AVATAR_TRAIN_PRESETS: dict[str, AvatarTrainConfig] = {
    "paper": AvatarTrainConfig(),
    "cpu": AvatarTrainConfig(
        net=AvatarNetConfig.preset("cpu"),
        render=RenderConfig.preset("cpu"),
        steps=CPU_STEPS,
        points_per_step=CPU_POINTS_PER_STEP,
        gt_points_per_step=CPU_GT_POINTS_PER_STEP,
        num_threads=1,
        checkpoint_every=250,
    ),
    "tiny": AvatarTrainConfig(
        net=TINY_NET,
        render=RenderConfig(resolution=TINY_RESOLUTION, backend=TINY_BACKEND),
        lr_net=TINY_LR,
        lr_geom=TINY_LR,
        batch_size=2,
        steps=TINY_STEPS,
        points_per_step=500,
        gt_points_per_step=500,
        num_threads=1,
        checkpoint_every=5,
    ),
}


@dataclass(frozen=True, eq=False)
class OutfitScans:
    """Training scans of one outfit (GT in the scan frame, translation included).

    Attributes:
        name: outfit name.
        poses, transl: the body fit of each scan.
        points, normals: each scan's surface samples and normals (``scan_pc`` / ``scan_n``).
        body_path: the outfit's body model file, when the folder has one.
    """

    name: str
    poses: Float[np.ndarray, "S 72"]
    transl: Float[np.ndarray, "S 3"]
    points: list[np.ndarray]
    normals: list[np.ndarray]
    body_path: Path | None = None

    @property
    def num_scans(self) -> int:
        return int(self.poses.shape[0])


def load_outfit_scans(directory: str | Path, name: str | None = None) -> OutfitScans:
    """The training scans ``DIR/train/*.npz`` of an outfit folder written by ``fite synth``."""
    d = Path(directory)
    files = sorted((d / TRAIN_SPLIT).glob("*.npz"))
    if not d.is_dir() or not files:
        raise InvalidInputError(
            f"{str(d)!r} has no training scans", f"an outfit folder with {TRAIN_SPLIT}/*.npz scans (from `fite synth`)"
        )
    scans = [load_scan(f) for f in files]
    body = d / BODY_FILE
    return OutfitScans(
        name=name or d.name,
        poses=np.stack([s.pose for s in scans]),
        transl=np.stack([s.transl for s in scans]),
        points=[np.asarray(s.points, np.float32) for s in scans],
        normals=[np.asarray(s.normals, np.float32) for s in scans],
        body_path=body if body.is_file() else None,
    )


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
        self.geom = GeometricFeatures(
            {e.name: e.num_points for e in entries}, net_cfg.geom_dim, net_cfg.geom_init_std, dev
        )
        self.modules: dict[str, torch.nn.Module] = {"net": self.model, "geom": self.geom}
        self.optimizer = torch.optim.Adam(
            [
                {"params": list(self.model.parameters()), "lr": config.lr_net},
                {"params": list(self.geom.parameters()), "lr": config.lr_geom},
            ]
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

    def compute_loss(self, step: int) -> LossOutput:
        cfg = self.config
        prep = self.outfits[step % len(self.outfits)]
        rng = self._rng(step)
        s = prep.scans.num_scans
        frames = rng.choice(s, size=min(cfg.batch_size, s), replace=False)
        n = prep.entry.num_points
        idx = (
            np.sort(rng.choice(n, size=cfg.points_per_step, replace=False))
            if cfg.points_per_step and cfg.points_per_step < n
            else None
        )
        gt, gt_n = [], []
        m_min = min(prep.gt[f].shape[0] for f in frames)
        m = min(cfg.gt_points_per_step or m_min, m_min)
        for f in frames:
            sel = torch.as_tensor(rng.choice(prep.gt[f].shape[0], size=m, replace=False))
            gt.append(prep.gt[f][sel])
            gt_n.append(prep.gt_n[f][sel])
        t = prep.tensors
        geom = self.geom(prep.entry.name)
        pts, w, uv = t["points"], t["point_weights"], self.uv[prep.entry.name]
        if idx is not None:
            it = torch.as_tensor(idx, device=pts.device)
            pts, w, geom, uv = pts[it], w[it], geom[it], uv[:, it]
        fi = torch.as_tensor(frames, device=pts.device)
        x = prep.inputs
        out = self.model(x.posmaps[fi], pts, w, geom, x.transforms[fi], x.transl[fi], uv)
        weight = cfg.loss.normal_weight_at(step, max(self.total_steps, 1))
        terms = avatar_loss(out, geom, torch.stack(gt), torch.stack(gt_n), cfg.loss, weight)
        return LossOutput(total=terms.total, terms={k: v for k, v in terms.as_dict().items() if k != "total"})

    def extra_state(self) -> dict[str, Any]:
        return {"outfits": [p.entry.name for p in self.outfits]}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        names = [p.entry.name for p in self.outfits]
        if list(state.get("outfits", [])) != names:
            raise IncompatibleArtefactError(f"checkpoint has outfits {state.get('outfits')}", f"the outfits {names}")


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
) -> AvatarTrainResult:
    """Train stage two on ``outfits`` (one template each, same order) and build the avatar.

    ``body`` defaults to the first outfit folder's ``body.npz`` (or the built-in body).
    Raises :class:`InvalidInputError` / :class:`IncompatibleArtefactError` before any training
    on mismatched inputs. Nothing is written but the checkpoint; save the avatar with
    :meth:`Avatar.save`.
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
            checkpoint_path=checkpoint_path,
            resume_from=resume_from,
            meta={"config": config.to_dict()},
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
