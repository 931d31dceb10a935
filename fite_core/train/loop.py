"""One training loop with callbacks: progress, checkpoints, cooperative cancellation, resume.

A stage describes itself as a :class:`TrainTask` (its modules, one optimizer, and a loss for a
step); :func:`run_training` does the rest: zero-grad, backward, gradient clipping, optimizer
step, progress reports, periodic atomic checkpoints, stop conditions, and a checkpoint on
cancellation so that nothing is lost and the run can be resumed.
"""

from __future__ import annotations

import logging
import math
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from fite_core.atomic import atomic_path
from fite_core.errors import CancelledError, IncompatibleArtefactError, InvalidInputError
from fite_core.progress import NULL_PROGRESS, Progress

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "fite-train-checkpoint/1"


@dataclass
class LossOutput:
    """The loss of one step: the total to back-propagate and named float terms to report."""

    total: torch.Tensor
    terms: dict[str, float] = field(default_factory=dict)


class TrainTask(Protocol):
    """What a stage provides to the loop."""

    name: str
    modules: dict[str, torch.nn.Module]
    optimizer: torch.optim.Optimizer

    def compute_loss(self, step: int) -> LossOutput:
        """Forward pass of training step ``step`` (0-based); the loop does backward and the update."""
        ...

    def extra_state(self) -> dict[str, Any]:
        """Anything else a resume needs (e.g. sample-set seeds, schedules), torch-saveable."""
        ...

    def load_extra_state(self, state: dict[str, Any]) -> None: ...


@dataclass(frozen=True)
class TrainLoopConfig:
    """Settings of the loop itself (the stage's own settings live in its config).

    Attributes:
        max_steps: total optimizer steps of the run (a resumed run continues up to this).
        grad_clip_norm: clip the global gradient norm to this (``None``: no clipping).
        checkpoint_every: write a checkpoint every this many steps (0: only at the end/cancel).
        report_every: report progress every this many steps.
    """

    max_steps: int
    grad_clip_norm: float | None = None
    checkpoint_every: int = 0
    report_every: int = 1

    def __post_init__(self) -> None:
        if self.max_steps < 0:
            raise InvalidInputError(f"max_steps is {self.max_steps}", "a number of steps >= 0")


@dataclass(frozen=True)
class StepInfo:
    """What callbacks see after each step."""

    step: int  # steps done so far (1-based after the first step)
    total: int
    loss: float
    terms: dict[str, float]
    seconds: float


class Callback(Protocol):
    def __call__(self, info: StepInfo) -> bool | None:
        """Called after each step; return ``True`` to stop training early."""
        ...


@dataclass
class PeriodicStop:
    """Stops training when ``check(step)`` returns True, asked every ``every`` steps."""

    every: int
    check: Callable[[int], bool]
    reason: str = "stop condition reached"

    def __call__(self, info: StepInfo) -> bool:
        return info.step % self.every == 0 and bool(self.check(info.step))


@dataclass(frozen=True)
class TrainResult:
    """Outcome of :func:`run_training`."""

    steps_done: int
    final_loss: float
    stopped_early: bool
    history: list[dict[str, float]]
    checkpoint: Path | None
    seconds: float


def _rng_state() -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def save_checkpoint(path: Path, task: TrainTask, step: int, history: list[dict[str, float]], meta: dict) -> Path:
    """Write a checkpoint of ``task`` after ``step`` steps, atomically."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "task": task.name,
        "step": step,
        "modules": {k: m.state_dict() for k, m in task.modules.items()},
        "optimizer": task.optimizer.state_dict(),
        "extra": task.extra_state(),
        "rng": _rng_state(),
        "history": history,
        "meta": meta,
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`run_training` (tensors and plain containers only)."""
    path = Path(path)
    if not path.is_file():
        raise InvalidInputError(f"checkpoint {str(path)!r} does not exist", "a checkpoint written by a training run")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises many kinds of errors on a corrupt file
        raise InvalidInputError(f"cannot read checkpoint ({err})", "a checkpoint file", source=str(path)) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise InvalidInputError("not a training checkpoint", CHECKPOINT_FORMAT, source=str(path))
    return payload


def _restore(task: TrainTask, payload: dict[str, Any], source: str) -> tuple[int, list[dict[str, float]]]:
    if payload["task"] != task.name:
        raise IncompatibleArtefactError(
            f"checkpoint is of task {payload['task']!r}", f"a checkpoint of {task.name!r}", source=source
        )
    missing = set(task.modules) - set(payload["modules"])
    if missing:
        raise IncompatibleArtefactError(f"checkpoint lacks modules {sorted(missing)}", "the same modules", source)
    for key, module in task.modules.items():
        module.load_state_dict(payload["modules"][key])
    task.optimizer.load_state_dict(payload["optimizer"])
    task.load_extra_state(payload["extra"])
    _set_rng_state(payload["rng"])
    return int(payload["step"]), list(payload["history"])


def run_training(
    task: TrainTask,
    config: TrainLoopConfig,
    progress: Progress = NULL_PROGRESS,
    callbacks: Sequence[Callback] = (),
    checkpoint_path: str | Path | None = None,
    resume_from: str | Path | None = None,
    meta: dict[str, Any] | None = None,
) -> TrainResult:
    """Train ``task`` for ``config.max_steps`` steps (or until a callback stops it).

    On cancellation (``progress.check_cancelled()`` between steps) a checkpoint is written
    when ``checkpoint_path`` is set, then :class:`CancelledError` propagates.
    """
    meta = dict(meta or {})
    meta.setdefault("loop_config", asdict(config))
    ckpt = Path(checkpoint_path) if checkpoint_path is not None else None
    step, history = 0, []
    if resume_from is not None:
        step, history = _restore(task, load_checkpoint(resume_from), str(resume_from))
        log.info("resumed %s at step %d from %s", task.name, step, resume_from)
    params = [p for m in task.modules.values() for p in m.parameters()]
    for m in task.modules.values():
        m.train()
    start = time.monotonic()
    loss_value = math.nan
    stopped_early = False
    stage = f"{task.name}.train"
    progress.update(stage, step, config.max_steps)
    try:
        while step < config.max_steps:
            progress.check_cancelled()
            t0 = time.monotonic()
            task.optimizer.zero_grad(set_to_none=True)
            out = task.compute_loss(step)
            if not torch.isfinite(out.total):
                raise FloatingPointError(f"{task.name}: loss is {out.total.item()} at step {step}")
            out.total.backward()
            if config.grad_clip_norm is not None:
                torch.nn.utils.clip_grad_norm_(params, config.grad_clip_norm)
            task.optimizer.step()
            step += 1
            loss_value = float(out.total.detach())
            history.append({"step": float(step), "loss": loss_value, **out.terms})
            info = StepInfo(step, config.max_steps, loss_value, out.terms, time.monotonic() - t0)
            if step % config.report_every == 0 or step == config.max_steps:
                progress.update(stage, step, config.max_steps, loss=loss_value, **out.terms)
            if ckpt is not None and config.checkpoint_every and step % config.checkpoint_every == 0:
                save_checkpoint(ckpt, task, step, history, meta)
            if any(bool(cb(info)) for cb in callbacks):
                stopped_early = True
                progress.update(stage, step, step, loss=loss_value, message="stopped early")
                break
    except CancelledError:
        if ckpt is not None:
            save_checkpoint(ckpt, task, step, history, meta)
            log.info("cancelled %s at step %d; checkpoint %s", task.name, step, ckpt)
        raise
    if ckpt is not None:
        save_checkpoint(ckpt, task, step, history, meta)
    return TrainResult(step, loss_value, stopped_early, history, ckpt, time.monotonic() - start)
