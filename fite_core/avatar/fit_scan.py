"""Novel scan fitting (paper 4.4): a new outfit entry from one scan, networks frozen.

The U-Nets, C and D stay fixed (eval mode, no gradients); only a new set of geometric features
on the template of an existing outfit is optimised, through the project's training loop, to the
scan's points and normals with the stage-two losses. The result is a new outfit entry of the
avatar, animated exactly like a trained outfit.

The features start from the source outfit's (``init="outfit"``, the default: a short fit then
only has to explain the difference) or from N(0, geom_init_std²) (``init="random"``, the
paper's auto-decoding of a fresh code).

An avatar trained with body-surface features (``net.geom_features = "body_surface"``, the ``pop``
baseline) keeps only their per-point rows (its vertex codes and smoothing layers are not part of the
avatar), so a fit optimises per-point rows for it too, as for FITE: POP's own fit optimises its
feature map instead.

Dimension legend: N template points, M scan points, G C_geom.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import nn

from fite_core.avatar.animate import batch_inputs, outfit_tensors
from fite_core.avatar.artefact import Avatar
from fite_core.avatar.config import LossConfig
from fite_core.avatar.losses import avatar_loss
from fite_core.data.scan import Scan
from fite_core.errors import InvalidInputError
from fite_core.progress import NULL_PROGRESS, Progress
from fite_core.train import LossOutput, TrainLoopConfig, run_training

log = logging.getLogger(__name__)

TASK_NAME = "avatar.fit_scan"
INIT_MODES = ("outfit", "random")


@dataclass(frozen=True)
class FitScanConfig:
    """Settings of a novel-scan fit.

    Attributes:
        steps: optimizer steps.
        lr: Adam learning rate of the features (the reference's feature rate, 5e-4).
        init: ``"outfit"`` (start from the source outfit's features) or ``"random"``.
        points_per_step: template points per step (None: all).
        gt_points_per_step: scan points per step (None: all).
        loss: loss weights (the normal term at full weight throughout).
        num_threads: torch threads (None: leave torch's setting).
        seed: seed of the init and of each step's sampling.
    """

    steps: int = 300
    lr: float = 5e-4
    init: str = "outfit"
    points_per_step: int | None = 2000
    gt_points_per_step: int | None = 2000
    loss: LossConfig = field(default_factory=LossConfig)
    num_threads: int | None = 1
    seed: int = 0

    def __post_init__(self) -> None:
        if self.init not in INIT_MODES:
            raise InvalidInputError(f"init = {self.init!r}", " | ".join(INIT_MODES))
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 0:
            raise InvalidInputError(f"steps = {self.steps!r}", "an integer >= 0")
        if not self.lr > 0:
            raise InvalidInputError(f"lr = {self.lr!r}", "a positive learning rate")


class _Features(nn.Module):
    def __init__(self, init: torch.Tensor) -> None:
        super().__init__()
        self.geom = nn.Parameter(init.clone())


@dataclass(frozen=True)
class FitScanResult:
    """The avatar with the new outfit, and the fit's losses on the whole scan before / after."""

    avatar: Avatar
    name: str
    initial_loss: float
    final_loss: float
    history: list[dict[str, float]]


class FitScanTask:
    """TrainTask: only ``modules["geom"]`` is trained; the networks are frozen and stay in eval mode."""

    name = TASK_NAME

    def __init__(self, avatar: Avatar, outfit: str, scan: Scan, config: FitScanConfig, device: str = "cpu") -> None:
        self.config = config
        self.entry = avatar.outfit(outfit)
        self.model = avatar.build_model(device)
        x = batch_inputs(
            self.entry, avatar.skeleton, avatar.render_config, scan.pose[None], scan.transl[None], device=device
        )
        self.inputs = x
        self.tensors = outfit_tensors(self.entry, device)
        self.uv = self.model.project_template(self.tensors["points"])
        self.gt = torch.as_tensor(np.asarray(scan.points, np.float32), device=device)
        self.gt_n = torch.as_tensor(np.asarray(scan.normals, np.float32), device=device)
        if config.init == "outfit":
            init = self.tensors["geom"]
        else:
            g = torch.Generator().manual_seed(config.seed)
            init = torch.randn(self.entry.num_points, avatar.net_config.geom_dim, generator=g) * (
                avatar.net_config.geom_init_std
            )
        self.features = _Features(init.to(device))
        self.modules: dict[str, nn.Module] = {"geom": self.features}
        self.optimizer = torch.optim.Adam(self.features.parameters(), lr=config.lr)

    def loss(self, idx: torch.Tensor | None, gt_idx: torch.Tensor | None) -> Any:
        t, geom, uv = self.tensors, self.features.geom, self.uv
        pts, w = t["points"], t["point_weights"]
        if idx is not None:
            pts, w, geom, uv = pts[idx], w[idx], geom[idx], uv[:, idx]
        gt, gt_n = (self.gt, self.gt_n) if gt_idx is None else (self.gt[gt_idx], self.gt_n[gt_idx])
        x = self.inputs
        out = self.model(x.posmaps, pts, w, geom, x.transforms, x.transl, uv)
        return avatar_loss(out, geom, gt[None], gt_n[None], self.config.loss, self.config.loss.normal)

    def compute_loss(self, step: int) -> LossOutput:
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, step])
        n, m = self.entry.num_points, self.gt.shape[0]
        idx = gt_idx = None
        if cfg.points_per_step and cfg.points_per_step < n:
            idx = torch.as_tensor(np.sort(rng.choice(n, cfg.points_per_step, replace=False)))
        if cfg.gt_points_per_step and cfg.gt_points_per_step < m:
            gt_idx = torch.as_tensor(rng.choice(m, cfg.gt_points_per_step, replace=False))
        terms = self.loss(idx, gt_idx)
        return LossOutput(total=terms.total, terms={k: v for k, v in terms.as_dict().items() if k != "total"})

    def full_loss(self) -> float:
        """The loss with every template point and every scan point."""
        with torch.no_grad():
            return float(self.loss(None, None).total)

    def extra_state(self) -> dict[str, Any]:
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        return None


def fit_scan(
    avatar: Avatar,
    scan: Scan,
    outfit: str,
    name: str,
    config: FitScanConfig | None = None,
    progress: Progress = NULL_PROGRESS,
    device: str = "cpu",
) -> FitScanResult:
    """Fit new geometric features on ``outfit``'s template to ``scan``; the avatar gains outfit ``name``.

    Raises:
        InvalidInputError: ``outfit`` unknown (the message lists the outfits) or ``name`` taken.
    """
    config = config or FitScanConfig()
    avatar.outfit(outfit)
    if name in avatar.outfits:
        raise InvalidInputError(
            f"the avatar already has an outfit {name!r}", f"a new name (it has: {', '.join(avatar.outfit_names)})"
        )
    before = torch.get_num_threads()
    if config.num_threads is not None:
        torch.set_num_threads(config.num_threads)
    try:
        task = FitScanTask(avatar, outfit, scan, config, device)
        initial = task.full_loss()
        result = run_training(task, TrainLoopConfig(max_steps=config.steps), progress)
        final = task.full_loss()
    finally:
        torch.set_num_threads(before)
    geom = task.features.geom.detach().cpu().numpy()
    summary = {
        "fitted_scan": {
            "source_outfit": outfit,
            "steps": result.steps_done,
            "initial_loss": initial,
            "final_loss": final,
            "config": {k: v for k, v in asdict(replace(config, loss=LossConfig())).items() if k != "loss"},
        }
    }
    entry = task.entry.with_geom(name, geom, summary)
    new = avatar.with_outfit(entry, avatar.skinning_fingerprint.get(outfit))
    log.info("fitted scan as outfit %s on %s: loss %.4g -> %.4g", name, outfit, initial, final)
    return FitScanResult(avatar=new, name=name, initial_loss=initial, final_loss=final, history=result.history)
