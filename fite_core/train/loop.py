"""One training loop with callbacks: progress, checkpoints, cooperative cancellation, resume.

A stage describes itself as a :class:`TrainTask` (its modules, one optimizer, and a loss for a
step); :func:`run_training` does the rest: zero-grad, backward, gradient clipping, optimizer
step, progress reports, periodic atomic checkpoints, stop conditions, and a checkpoint on
cancellation so that nothing is lost and the run can be resumed.
"""

from __future__ import annotations

import logging
import math
import pickle
import random
import re
import time
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from fite_core.atomic import save_torch_atomic
from fite_core.errors import CancelledError, IncompatibleArtefactError, InvalidInputError
from fite_core.progress import NULL_PROGRESS, Progress

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "fite-train-checkpoint/2"
"""Version 2: RNG states as tensors, numbers and lists; read with ``torch.load(weights_only=True)``."""
_OLD_FORMAT = "fite-train-checkpoint/1"  # numpy RNG state pickled: unreadable with weights_only=True
_CHECKPOINT_KEYS = ("task", "step", "modules", "optimizer", "extra", "rng", "history", "meta")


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
        """Anything else a resume needs (e.g. sample-set seeds, schedules): tensors, numbers,
        strings, None and lists/tuples/dicts of them only (checkpoints load with weights_only=True)."""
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
        """Called after each step; return ``True`` to stop training early.

        A callback may also have an ``on_start(step: int) -> None`` method: it is called once, with
        the state the run starts from (step 0, or the step it resumed from), before the first step."""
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
    """The torch, numpy and Python RNG states as tensors, numbers and lists (weights_only-loadable)."""
    kind, keys, pos, has_gauss, cached_gaussian = np.random.get_state(legacy=True)
    version, internal, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": str(kind),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached_gaussian),
        },
        "python": {"version": int(version), "internal": [int(x) for x in internal], "gauss_next": gauss_next},
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    npy = state["numpy"]
    keys = npy["keys"].numpy().astype(np.uint32)
    np.random.set_state((npy["kind"], keys, npy["pos"], npy["has_gauss"], npy["cached_gaussian"]))
    py = state["python"]
    random.setstate((py["version"], tuple(py["internal"]), py["gauss_next"]))


_PLAIN_TYPES = (bool, int, float, complex, str, bytes, type(None), torch.Size, torch.dtype, torch.device)


def check_plain(value: Any, where: str = "checkpoint") -> None:
    """Raise :class:`TypeError` naming the first value in ``value`` that ``torch.load(weights_only=True)``
    could not read back: anything but tensors, numbers, strings, bytes, None and lists, tuples,
    sets and dicts of those (exact types: a numpy scalar, which subclasses ``float``, is refused)."""
    if isinstance(value, torch.Tensor):
        return
    kind = type(value)
    if kind in _PLAIN_TYPES:
        return
    if kind in (list, tuple, set, frozenset):
        for i, item in enumerate(value):
            check_plain(item, f"{where}[{i}]")
        return
    if kind in (dict, OrderedDict):
        for key, item in value.items():
            check_plain(key, f"{where} key {key!r}")
            check_plain(item, f"{where}[{key!r}]")
        return
    raise TypeError(
        f"{where} is a {kind.__module__}.{kind.__qualname__}; a checkpoint holds only tensors, numbers, "
        "strings, None and lists/tuples/dicts of them (it is loaded with weights_only=True)"
    )


def save_checkpoint(path: Path, task: TrainTask, step: int, history: list[dict[str, float]], meta: dict) -> Path:
    """Write a checkpoint of ``task`` after ``step`` steps, atomically.

    Everything in it is a tensor or plain data (checked first: :func:`check_plain` raises
    :class:`TypeError` on anything else, e.g. a numpy array in ``task.extra_state()``), so that
    :func:`load_checkpoint` reads it with ``weights_only=True``.
    """
    payload = {
        "format": CHECKPOINT_FORMAT,
        "task": task.name,
        "step": int(step),
        "modules": {k: m.state_dict() for k, m in task.modules.items()},
        "optimizer": task.optimizer.state_dict(),
        "extra": task.extra_state(),
        "rng": _rng_state(),
        "history": history,
        "meta": meta,
    }
    check_plain(payload)
    return save_torch_atomic(path, payload)


def _pickle_bytes(path: Path) -> bytes:
    """The raw (never executed) pickle of a torch zip checkpoint, or b"" if there is none."""
    try:
        with zipfile.ZipFile(path) as archive:
            name = next((n for n in archive.namelist() if n.endswith("/data.pkl") or n == "data.pkl"), None)
            return archive.read(name) if name is not None else b""
    except (OSError, zipfile.BadZipFile):
        return b""


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`run_training`, with ``torch.load(weights_only=True)``:
    tensors and plain containers only, never pickled code.

    Raises:
        InvalidInputError: missing, not a checkpoint, written by an older version (format
            ``fite-train-checkpoint/1``: retrain), or holding anything but tensors and plain data.
    """
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise InvalidInputError(f"checkpoint {source!r} does not exist", "a checkpoint written by a training run")
    if not zipfile.is_zipfile(path):
        raise InvalidInputError("not a training checkpoint (not a torch zip archive)", CHECKPOINT_FORMAT, source)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        if _OLD_FORMAT.encode() in _pickle_bytes(path):
            raise _old_format_error(source) from None
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(err))
        what = f" ({found.group(1)})" if found else ""
        raise InvalidInputError(
            f"the checkpoint holds pickled objects other than tensors and plain data{what}; it is not loaded",
            f"a {CHECKPOINT_FORMAT} file written by a training run (tensors, numbers, strings, lists, dicts)",
            source,
        ) from None
    except Exception as err:  # torch raises many kinds of errors on a corrupt file
        raise InvalidInputError(f"cannot read checkpoint ({err})", "a checkpoint file", source=source) from None
    if isinstance(payload, dict) and payload.get("format") == _OLD_FORMAT:
        raise _old_format_error(source)
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise InvalidInputError("not a training checkpoint", CHECKPOINT_FORMAT, source=source)
    missing = [k for k in _CHECKPOINT_KEYS if k not in payload]
    if missing or isinstance(payload["step"], bool) or not isinstance(payload["step"], int) or payload["step"] < 0:
        problem = f"checkpoint lacks {missing}" if missing else f"checkpoint step is {payload['step']!r}"
        raise InvalidInputError(problem, f"a complete {CHECKPOINT_FORMAT} file", source=source)
    return payload


def _old_format_error(source: str) -> InvalidInputError:
    return InvalidInputError(
        f"checkpoint written by an older version; retrain (its format {_OLD_FORMAT} cannot be resumed)",
        f"a {CHECKPOINT_FORMAT} checkpoint (start the training again without resuming)",
        source,
    )


def checkpoint_step(path: str | Path) -> int:
    """The number of steps done when the checkpoint at ``path`` was written (a resumed run
    continues after it); :class:`InvalidInputError` as :func:`load_checkpoint`."""
    return int(load_checkpoint(path)["step"])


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
    for cb in callbacks:
        on_start = getattr(cb, "on_start", None)
        if callable(on_start):
            on_start(step)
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


def count_parameters(module: torch.nn.Module) -> int:
    """Number of trainable scalars of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
