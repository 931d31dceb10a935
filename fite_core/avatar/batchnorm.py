"""BatchNorm's running statistics re-estimated on the training batches once training is done.

During training each BatchNorm layer keeps an exponential moving average (momentum 0.1) of its
batches' statistics, so at the end the running statistics are mostly those of the last ten or so
batches, drawn from whichever outfits and poses they happened to hold. At animation (eval mode)
those statistics replace the batch's own. :func:`recalibrate_batchnorm` replaces them by the plain
mean over the batches of one epoch (``momentum=None``: PyTorch's cumulative average), run in train
mode without gradients through exactly the batches training draws
(:meth:`~fite_core.avatar.train.AvatarTrainTask.step_batch`), the "precise BatchNorm" statistics.
Nothing but the running statistics changes; the layers' momenta are restored.

Dimension legend: none (the batches are the training task's).
"""

from __future__ import annotations

from torch import nn

from fite_core.avatar.batches import steps_per_epoch
from fite_core.avatar.diagnostics import TrainingTask

_BN = nn.modules.batchnorm._BatchNorm


def batchnorm_layers(module: nn.Module) -> list[_BN]:
    """Every BatchNorm layer (1d or 2d) of ``module`` that tracks running statistics."""
    return [m for m in module.modules() if isinstance(m, _BN) and m.track_running_stats]


def recalibrate_batchnorm(task: TrainingTask, batches: int | None = None) -> int:
    """Re-estimate the running statistics of ``task.model`` over ``batches`` training batches (default:
    one epoch); returns the number of batches used (0: the model has no BatchNorm layer)."""
    import torch

    layers = batchnorm_layers(task.model)
    if not layers:
        return 0
    cfg = task.config
    counts = [p.scans.num_scans for p in task.outfits]
    n = batches if batches is not None else steps_per_epoch(counts, cfg.batch_size, cfg.outfit_sampling)
    modules = list(task.modules.values())
    was = [m.training for m in modules]
    momenta = [layer.momentum for layer in layers]
    try:
        for layer in layers:
            layer.reset_running_stats()
            layer.momentum = None  # cumulative average
        for m in modules:
            m.train(True)
        with torch.no_grad():
            for step in range(n):
                task.forward(task.step_batch(step))
    finally:
        for layer, momentum in zip(layers, momenta, strict=True):
            layer.momentum = momentum
        for m, t in zip(modules, was, strict=True):
            m.train(t)
    return n


__all__ = ["batchnorm_layers", "recalibrate_batchnorm"]
