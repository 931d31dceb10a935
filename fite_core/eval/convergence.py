"""Convergence of stage two, shown: held-out Chamfer every N steps while training.

:class:`ConvergenceMonitor` is a callback of the training loop (:mod:`fite_core.train`): bound to
an :class:`~fite_core.avatar.train.AvatarTrainTask` (:meth:`ConvergenceMonitor.bind`), it scores
a fixed subset of held-out scans (the first ``frames`` of each outfit's test set) before the first
step and every ``every`` steps after, with the networks and features of that moment (eval mode,
no gradients, nothing of the training's state touched: the loop's random streams are not drawn
from) and the ``points`` evaluation preset (no meshing: cheap). The result is a
:class:`ConvergenceCurve` (JSON; :func:`plot_curves` draws several, e.g. fite and pop, into one
PNG with matplotlib).

:meth:`ConvergenceCurve.converged` is the verdict the README states: the mean held-out Chamfer
over the last ``window`` fraction of the run changed by less than ``tolerance`` (relative). A
resumed run's curve starts at the step it resumed from.

Dimension legend: T held-out frames of an outfit.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from fite_core.atomic import atomic_open
from fite_core.avatar.animate import animate_entry
from fite_core.avatar.render import PosMapCache
from fite_core.errors import InvalidInputError
from fite_core.eval.config import EvalConfig
from fite_core.eval.evaluate import GTFrame, PredFrame, evaluate_predictions
from fite_core.eval.metrics import CHAMFER_TABLE_SCALE
from fite_core.train import StepInfo

if TYPE_CHECKING:
    from fite_core.avatar.train import AvatarTrainTask
    from fite_core.eval.run import OutfitTestSet

CURVE_FORMAT = "fite-convergence/1"
DEFAULT_EVERY = 100
DEFAULT_FRAMES = 4
DEFAULT_WINDOW = 0.2  # the last 20% of the run
DEFAULT_TOLERANCE = 0.05  # changed by less than 5% there: converged
JSON_INDENT = 2


@dataclass(frozen=True)
class CurvePoint:
    """Held-out Chamfer (x 1e5) per outfit after ``step`` steps, and their mean."""

    step: int
    chamfer: dict[str, float]

    @property
    def mean(self) -> float:
        return math.fsum(self.chamfer.values()) / len(self.chamfer)


@dataclass(frozen=True)
class ConvergenceVerdict:
    """Whether the curve has flattened: ``change`` is the relative change of the mean Chamfer between
    the start and the end of the last ``window`` of the run (negative: still falling)."""

    converged: bool
    change: float
    window_start: int
    window_end: int

    def describe(self) -> str:
        state = "converged" if self.converged else "not converged"
        return f"{state}: {self.change:+.1%} over steps {self.window_start}-{self.window_end}"


@dataclass
class ConvergenceCurve:
    """The curve of one method (``fite``, ``pop``, ...): points in step order and how they were taken."""

    method: str
    points: list[CurvePoint] = field(default_factory=list)
    every: int = DEFAULT_EVERY
    frames: int = DEFAULT_FRAMES
    total_steps: int = 0

    def converged(self, window: float = DEFAULT_WINDOW, tolerance: float = DEFAULT_TOLERANCE) -> ConvergenceVerdict:
        """See the module docstring; needs at least two points in the window (else not converged)."""
        if not 0 < window <= 1:
            raise InvalidInputError(f"window = {window}", "a fraction of the run in (0, 1]")
        if not self.points:
            raise InvalidInputError(f"the {self.method} curve has no points", "a curve recorded during training")
        last = self.points[-1].step
        start = last - window * max(self.total_steps, last)
        inside = [p for p in self.points if p.step >= start]
        if len(inside) < 2:
            return ConvergenceVerdict(False, float("nan"), inside[0].step, last)
        first, end = inside[0].mean, inside[-1].mean
        change = (end - first) / first if first > 0 else 0.0
        return ConvergenceVerdict(abs(change) < tolerance, change, inside[0].step, last)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": CURVE_FORMAT,
            "method": self.method,
            "every": self.every,
            "frames": self.frames,
            "total_steps": self.total_steps,
            "points": [{"step": p.step, "chamfer_x1e5": p.chamfer, "mean_x1e5": p.mean} for p in self.points],
        }

    @classmethod
    def from_dict(cls, d: object, source: str = "curve") -> ConvergenceCurve:
        if not isinstance(d, dict) or d.get("format") != CURVE_FORMAT:
            raise InvalidInputError(f"{source} is not a convergence curve", f"a JSON file of format {CURVE_FORMAT}")
        try:
            points = [
                CurvePoint(int(p["step"]), {str(k): float(v) for k, v in p["chamfer_x1e5"].items()})
                for p in d["points"]
            ]
            return cls(str(d["method"]), points, int(d["every"]), int(d["frames"]), int(d["total_steps"]))
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise InvalidInputError(f"{source}: {err!r}", "a curve written by `fite avatar train --curve`") from None

    def write_json(self, path: str | os.PathLike[str]) -> Path:
        with atomic_open(path, "w") as fh:
            fh.write(json.dumps(self.to_dict(), indent=JSON_INDENT, allow_nan=False) + "\n")
        return Path(path)


def load_curve(path: str | os.PathLike[str]) -> ConvergenceCurve:
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as err:
        raise InvalidInputError(f"cannot read {str(p)!r}: {err}", "a `fite avatar train --curve` JSON") from None
    return ConvergenceCurve.from_dict(data, str(p))


class ConvergenceMonitor:
    """The training-loop callback that records a :class:`ConvergenceCurve` (see the module docstring)."""

    def __init__(
        self,
        tests: Sequence[OutfitTestSet],
        method: str = "fite",
        every: int = DEFAULT_EVERY,
        frames: int = DEFAULT_FRAMES,
        config: EvalConfig | str = "points",
    ) -> None:
        for name, value in (("every", every), ("frames", frames)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InvalidInputError(f"curve {name} = {value!r}", "a positive integer")
        if not tests:
            raise InvalidInputError("no held-out scans to score", "the outfits' test scans (OUTFIT/test/*.npz)")
        self.tests = list(tests)
        self.config = EvalConfig.preset(config) if isinstance(config, str) else config
        self.curve = ConvergenceCurve(method, every=every, frames=frames)
        self._task: AvatarTrainTask | None = None
        self._cache = PosMapCache()

    def bind(self, task: AvatarTrainTask) -> ConvergenceMonitor:
        """Attach to the task about to train (outfits checked) and score its starting point."""
        names = [p.entry.name for p in task.outfits]
        missing = [t.name for t in self.tests if t.name not in names]
        if missing:
            raise InvalidInputError(f"held-out scans of outfits {missing} not trained", f"outfits of {names}")
        self._task = task
        self.curve.total_steps = task.total_steps
        return self

    def on_start(self, step: int) -> None:
        """Score the state the run starts from (step 0, or the step it resumed from)."""
        self._record(step)

    def _record(self, step: int) -> None:
        if not self.curve.points or self.curve.points[-1].step != step:
            self.curve.points.append(self.score(step))

    def score(self, step: int) -> CurvePoint:
        task = self._task
        if task is None:
            raise InvalidInputError("the convergence monitor is not bound", "ConvergenceMonitor.bind(task) first")
        prepared = {p.entry.name: p for p in task.outfits}
        pred: dict[str, dict[str, list[PredFrame]]] = {"now": {}}
        gt: dict[str, list[GTFrame]] = {}
        for t in self.tests:
            k = min(self.curve.frames, t.num_frames)
            entry = prepared[t.name].entry
            with torch.no_grad():
                geom = task.geom(t.name).detach().cpu().numpy().astype(np.float32)
            frames = animate_entry(
                task.model,
                replace(entry, geom=geom),
                task.skeleton,
                task.config.render,
                t.poses[:k],
                t.transl[:k],
                cache=self._cache,
            )
            pred["now"][t.name] = [(frames.points[i], frames.normals[i]) for i in range(k)]
            gt[t.name] = list(t.meshes[:k])
        table = evaluate_predictions(pred, gt, self.config)
        chamfer = {}
        for t in self.tests:
            cell = table.cell("now", t.name)
            chamfer[t.name] = cell.chamfer * CHAMFER_TABLE_SCALE if cell is not None else float("nan")
        return CurvePoint(step, chamfer)

    def __call__(self, info: StepInfo) -> bool:
        if info.step % self.curve.every == 0 or info.step == info.total:
            self._record(info.step)
        return False


def plot_curves(curves: Sequence[ConvergenceCurve], path: str | os.PathLike[str], title: str = "") -> Path:
    """One PNG: held-out Chamfer (x 1e5, log scale) against the step, a colour per outfit, a line
    style per method (matplotlib, off-screen)."""
    if not curves or any(not c.points for c in curves):
        raise InvalidInputError("no curve points to plot", "curves recorded by `fite avatar train --curve`")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = ["-", "--", ":", "-."]
    outfits = sorted({o for c in curves for p in c.points for o in p.chamfer})
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=120)
    try:
        for ci, c in enumerate(curves):
            for oi, o in enumerate(outfits):
                pts = [(p.step, p.chamfer[o]) for p in c.points if o in p.chamfer]
                if pts:
                    xs, ys = zip(*pts, strict=True)
                    ax.plot(xs, ys, styles[ci % len(styles)], color=colours[oi % len(colours)], label=f"{c.method} {o}")
        ax.set_yscale("log")
        ax.set_xlabel("training step")
        ax.set_ylabel("held-out Chamfer-L2 x 1e5 (points)")
        ax.set_title(title or "stage two: held-out Chamfer while training")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize="small", ncol=2)
        fig.tight_layout()
        out = Path(path)
        with atomic_open(out, "wb") as fh:
            fig.savefig(fh, format="png")
    finally:
        plt.close(fig)
    return out


__all__ = [
    "ConvergenceCurve",
    "ConvergenceMonitor",
    "ConvergenceVerdict",
    "CurvePoint",
    "load_curve",
    "plot_curves",
]
