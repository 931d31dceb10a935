"""Does the trained avatar behave at animation as it did in training? BatchNorm's two modes, measured.

The decoder normalises with BatchNorm: in training by each batch's own statistics, at animation
(eval mode) by the running statistics gathered while training. When batches mix outfits as the
reference's do (:mod:`fite_core.avatar.batches`), the running statistics are those of the same
mixture, and both modes should give the same points. :func:`mode_agreement` measures it: the
training batches of one epoch (exactly as training drew them: the same scans, template points
and GT points), the symmetric point Chamfer of the predictions against the scans' points in
train mode and in eval mode. The running statistics are restored afterwards, so measuring does
not change the avatar. ``train_avatar`` records it in the avatar's summary (``batchnorm``).

Dimension legend: B batch, N template points, M GT points.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from jaxtyping import Float
from torch import Tensor, nn

from fite_core.avatar.batches import steps_per_epoch
from fite_core.avatar.nearest import gather_points, nearest_indices

DEFAULT_TOLERANCE = 0.05  # the two modes within 5% of each other


@dataclass(frozen=True)
class ModeAgreement:
    """Mean symmetric point Chamfer (metres²) of the training batches in each BatchNorm mode."""

    train_mode: float
    eval_mode: float
    batches: int

    @property
    def ratio(self) -> float:
        """eval / train (1: the same)."""
        return self.eval_mode / self.train_mode if self.train_mode > 0 else math.nan

    def agrees(self, tolerance: float = DEFAULT_TOLERANCE) -> bool:
        return abs(self.ratio - 1.0) <= tolerance

    def to_dict(self) -> dict[str, float | int]:
        return {
            "train_mode": self.train_mode,
            "eval_mode": self.eval_mode,
            "ratio": self.ratio,
            "batches": self.batches,
        }


def symmetric_chamfer(pred: Float[Tensor, "B N 3"], gt: Float[Tensor, "B M 3"]) -> float:
    """Mean over the batch of (mean squared distance pred -> GT + GT -> pred) / 2."""
    to_gt = ((pred - gather_points(gt, nearest_indices(pred, gt))) ** 2).sum(-1).mean()
    to_pred = ((gt - gather_points(pred, nearest_indices(gt, pred))) ** 2).sum(-1).mean()
    return float((to_gt + to_pred) / 2)


def _norm_buffers(module: nn.Module) -> dict[str, Tensor]:
    return {k: v.clone() for k, v in module.state_dict().items() if "running_" in k or "num_batches_tracked" in k}


class _StepBatch(Protocol):
    gt_points: Tensor


class _Output(Protocol):
    points: Tensor


class TrainingTask(Protocol):
    """What :func:`mode_agreement` needs of the training task (:class:`~fite_core.avatar.train.AvatarTrainTask`)."""

    config: Any
    outfits: Sequence[Any]
    modules: Mapping[str, nn.Module]
    model: nn.Module

    def step_batch(self, step: int) -> _StepBatch: ...

    def forward(self, b: Any) -> _Output: ...


def mode_agreement(task: TrainingTask, batches: int | None = None) -> ModeAgreement:
    """Train-mode vs eval-mode Chamfer on the first ``batches`` training batches (default: one epoch)."""
    cfg = task.config
    counts = [p.scans.num_scans for p in task.outfits]
    n = batches if batches is not None else steps_per_epoch(counts, cfg.batch_size, cfg.outfit_sampling)  # type: ignore[arg-type]
    modules = list(task.modules.values())
    was = [m.training for m in modules]
    saved = _norm_buffers(task.model)
    sums = {"train": 0.0, "eval": 0.0}
    try:
        with torch.no_grad():
            for step in range(n):
                b = task.step_batch(step)
                for mode in ("train", "eval"):
                    for m in modules:
                        m.train(mode == "train")
                    sums[mode] += symmetric_chamfer(task.forward(b).points, b.gt_points)
    finally:
        task.model.load_state_dict(saved, strict=False)
        for m, t in zip(modules, was, strict=True):
            m.train(t)
    return ModeAgreement(train_mode=sums["train"] / max(n, 1), eval_mode=sums["eval"] / max(n, 1), batches=n)


__all__ = ["ModeAgreement", "TrainingTask", "mode_agreement", "symmetric_chamfer"]
