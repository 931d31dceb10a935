"""Evaluate a trained avatar on held-out scans: the glue behind ``fite eval``.

:func:`load_test_set` reads the scans of one split of a ``fite synth`` outfit folder
(``OUTFIT/<split>/*.npz``, sorted by name): their poses / translations (the motion to animate) and
their closed meshes (the ground truth). :func:`evaluate_avatar` animates every requested method at
those poses and scores it with :func:`~fite_core.eval.evaluate.evaluate_predictions`:

- ``fite``: the avatar itself (:func:`~fite_core.avatar.animate.animate`);
- ``lbs``: the avatar's learned template posed by LBS only (:func:`~fite_core.eval.baselines.animate_lbs`);
- ``pop``: a separately trained POP-like avatar (``fite avatar train ... --baseline pop``,
  :mod:`fite_core.eval.baselines`);
- ``body``: the minimally-clothed body posed by LBS, with its own normals and no residuals: pop's
  starting point (the pop avatar's own body points when it is given, else as many points on the
  body as the fite template has).

Floors: ``lbs`` is fite's (its template before any stage-two training) and ``body`` is pop's. A
trained method scoring worse than its floor is flagged in the table (:data:`FLOORS`): that is a
bug to find, not a result to report.

Every input is checked (methods, outfit names in each avatar, bodies) before anything is animated.
The table states each method's training budget (:func:`~fite_core.eval.baselines.training_budget`).

Dimension legend: T test frames, V scan mesh vertices, F scan mesh faces.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from jaxtyping import Float, Int

from fite_core.avatar.animate import DEFAULT_BATCH, AnimationFrames, animate
from fite_core.avatar.artefact import Avatar
from fite_core.body.model import BodyModel
from fite_core.data.scan import load_scan
from fite_core.errors import InvalidInputError
from fite_core.eval.baselines import LBS, POP, animate_lbs, lbs_frames, pop_template, training_budget
from fite_core.eval.config import EvalConfig
from fite_core.eval.evaluate import GTFrame, PredFrame, evaluate_predictions
from fite_core.eval.table import EvalTable
from fite_core.progress import NULL_PROGRESS, Progress

logger = logging.getLogger(__name__)

FITE = "fite"
BODY = "body"
EVAL_METHODS: tuple[str, ...] = (FITE, LBS, POP, BODY)
DEFAULT_METHODS: tuple[str, ...] = (FITE, LBS)
FLOORS: dict[str, str] = {FITE: LBS, POP: BODY}  # trained method -> its untrained starting point
DEFAULT_SPLIT = "test"
SCAN_GLOB = "*.npz"


@dataclass(frozen=True, eq=False)
class OutfitTestSet:
    """The held-out scans of one outfit.

    Attributes:
        name: outfit name (the folder's name).
        poses, transl: each scan's body fit, in file order.
        meshes: each scan's closed mesh ``(vertices, faces)``, the ground truth.
        files: the scan files, in the same order.
    """

    name: str
    poses: Float[np.ndarray, "T 72"]
    transl: Float[np.ndarray, "T 3"]
    meshes: list[tuple[Float[np.ndarray, "V 3"], Int[np.ndarray, "F 3"]]]
    files: list[Path]

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])


def _check_max_frames(max_frames: object) -> None:
    if max_frames is not None and (isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1):
        raise InvalidInputError(f"max_frames = {max_frames!r}", "a positive integer, or None for every scan")


def load_test_set(
    directory: str | Path, split: str = DEFAULT_SPLIT, max_frames: int | None = None, name: str | None = None
) -> OutfitTestSet:
    """The scans ``DIRECTORY/<split>/*.npz`` (sorted; the first ``max_frames`` when given)."""
    _check_max_frames(max_frames)
    if not isinstance(split, str) or not split or Path(split).name != split or split in (".", ".."):
        raise InvalidInputError(f"split {split!r}", "the name of a split folder inside the outfit folder, e.g. test")
    d = Path(directory)
    files = sorted((d / split).glob(SCAN_GLOB)) if d.is_dir() else []
    if not files:
        raise InvalidInputError(
            f"{str(d)!r} has no {split!r} scans", f"an outfit folder with {split}/*.npz scans (from `fite synth`)"
        )
    files = files[:max_frames] if max_frames is not None else files
    scans = [load_scan(f) for f in files]
    return OutfitTestSet(
        name=name or d.name,
        poses=np.stack([scan.pose for scan in scans]),
        transl=np.stack([scan.transl for scan in scans]),
        meshes=[(scan.vertices, scan.faces) for scan in scans],
        files=files,
    )


def check_methods(methods: Sequence[str], pop_avatar: Avatar | None, body: BodyModel | None = None) -> tuple[str, ...]:
    """Known, distinct, non-empty; ``pop`` only with a pop-baseline avatar; ``body`` with it or a body."""
    methods = tuple(methods)
    if not methods:
        raise InvalidInputError("no methods", f"one or more of {', '.join(EVAL_METHODS)}")
    unknown = [m for m in methods if m not in EVAL_METHODS]
    if unknown:
        raise InvalidInputError(f"unknown methods {unknown}", f"one or more of {', '.join(EVAL_METHODS)}")
    if len(set(methods)) != len(methods):
        raise InvalidInputError(f"repeated methods in {list(methods)}", "each method once")
    if POP in methods and pop_avatar is None:
        raise InvalidInputError(
            "method 'pop' needs the pop-baseline avatar",
            "a pop-baseline avatar (`fite avatar train ... --baseline pop`; CLI: --pop-baseline), or leave out pop",
        )
    if BODY in methods and pop_avatar is None and body is None:
        raise InvalidInputError(
            "method 'body' needs the body model or the pop-baseline avatar",
            "the subject's body (or a pop-baseline avatar, whose body points it then poses), or leave out body",
        )
    return methods


def _check_outfits(
    avatar: Avatar, outfits: Sequence[OutfitTestSet], methods: tuple[str, ...], pop_avatar: Avatar | None
) -> None:
    if not outfits:
        raise InvalidInputError("no outfits to evaluate", "one or more outfit folders")
    names = [o.name for o in outfits]
    if len(set(names)) != len(names):
        raise InvalidInputError(f"outfit names {names} repeat", "distinct outfit folders")
    for o in outfits:
        avatar.outfit(o.name)  # raises, listing the avatar's outfits
    if (POP in methods or BODY in methods) and pop_avatar is not None:
        trained_as = pop_avatar.summary.get("baseline")
        if trained_as != POP:
            raise InvalidInputError(
                f"the pop-baseline avatar was not trained as the pop baseline (baseline: {trained_as!r})",
                "an avatar from `fite avatar train ... --baseline pop`",
                source="pop-baseline avatar",
            )
        if pop_avatar.body_fingerprint is not None:
            avatar.check_body(pop_avatar.body_fingerprint, source="pop-baseline avatar")
        for o in outfits:
            if o.name not in pop_avatar.outfits:
                raise InvalidInputError(
                    f"the pop-baseline avatar has no outfit {o.name!r}",
                    f"one of its outfits: {', '.join(pop_avatar.outfit_names)}",
                    source="pop-baseline avatar",
                )


def _as_frames(frames: AnimationFrames) -> list[PredFrame]:
    return [(frames.points[k], frames.normals[k]) for k in range(frames.num_frames)]


def evaluate_avatar(
    avatar: Avatar,
    outfits: Sequence[OutfitTestSet],
    methods: Sequence[str] = DEFAULT_METHODS,
    pop_avatar: Avatar | None = None,
    config: EvalConfig | str = "paper",
    batch_size: int = DEFAULT_BATCH,
    progress: Progress = NULL_PROGRESS,
    device: str = "cpu",
    body: BodyModel | None = None,
) -> EvalTable:
    """Animate each method at every test scan's pose and score it against the scans' meshes.

    Returns the table methods x outfits (see :mod:`fite_core.eval.table`). Raises
    :class:`InvalidInputError` for an unknown or repeated method, ``pop`` without ``pop_avatar``,
    an outfit an avatar does not have (the message lists its outfits), before animating anything.
    The table's budgets say how each method was trained; its floors (:data:`FLOORS`, the pairs
    that are both evaluated) flag a trained method worse than its starting point. ``body`` (the
    subject's body model) is needed by the ``body`` method when no ``pop_avatar`` is given.
    """
    methods = check_methods(methods, pop_avatar, body)
    if body is not None and avatar.body_fingerprint is not None:
        avatar.check_body(body.fingerprint(), source="body model")
    _check_outfits(avatar, outfits, methods, pop_avatar)
    networks = {FITE: avatar} | ({POP: pop_avatar} if pop_avatar is not None else {})
    pred: dict[str, dict[str, list[PredFrame]]] = {m: {} for m in methods}
    gt: dict[str, list[GTFrame]] = {}
    for o in outfits:
        gt[o.name] = list(o.meshes)
        for method in methods:
            progress.check_cancelled()
            logger.info("animating %s / %s: %d frames", method, o.name, o.num_frames)
            if method == LBS:
                frames = animate_lbs(avatar, o.name, o.poses, o.transl, batch_size=batch_size, progress=progress)
            elif method == BODY:
                frames = _body_frames(avatar, o, pop_avatar, body, batch_size, progress)
            else:
                frames = animate(networks[method], o.name, o.poses, o.transl, batch_size, progress, device=device)
            pred[method][o.name] = _as_frames(frames)
    table = evaluate_predictions(pred, gt, config, progress)
    untrained = {
        LBS: "no stage-two training: fite's templates posed by LBS",
        BODY: "no training: the minimal body posed by LBS, its own normals",
    }
    budgets = {m: training_budget(networks[m]) if m in networks else untrained[m] for m in methods}
    floors = {m: f for m, f in FLOORS.items() if m in methods and f in methods}
    return replace(table, budgets=budgets, floors=floors)


def _body_frames(
    avatar: Avatar,
    outfit: OutfitTestSet,
    pop_avatar: Avatar | None,
    body: BodyModel | None,
    batch_size: int,
    progress: Progress,
) -> AnimationFrames:
    """The ``body`` floor: pop's own body points when the pop avatar is given, else as many points on
    ``body`` as the fite template of the outfit has, posed by LBS with the body's normals."""
    if pop_avatar is not None:
        return animate_lbs(
            pop_avatar, outfit.name, outfit.poses, outfit.transl, batch_size=batch_size, progress=progress
        )
    if body is None:  # check_methods refused this already
        raise InvalidInputError("method 'body' needs the body model", "the subject's body")
    template = pop_template(body, avatar.outfit(outfit.name).num_points)
    return lbs_frames(template, avatar.skeleton, outfit.poses, outfit.transl, batch_size=batch_size, progress=progress)


def eval_output_paths(prefix: str | Path) -> tuple[Path, Path]:
    """``PREFIX.md`` and ``PREFIX.json``."""
    p = str(prefix)
    return Path(p + ".md"), Path(p + ".json")
