"""The whole evaluation: every method's predicted frames against the ground truth -> :class:`EvalTable`.

Dimension legend: N points, V vertices, F faces.

``pred[method][outfit]`` is a list of ``(points N x 3, normals N x 3)`` per test frame;
``gt[outfit]`` a list of ``(vertices V x 3, faces F x 3)`` (closed scan meshes) with the same
frames in the same order. Every input is checked before anything is computed (empty point sets,
NaN/Inf, shapes, zero normals, frame counts, unknown outfits); a method may leave out an outfit
(its cell shows ``n/a``). Each frame is scored by :func:`fite_core.eval.metrics.frame_metrics`;
a cell is the mean over its frames.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

import numpy as np
from jaxtyping import Float, Int

from fite_core.data.validate import check_cloud
from fite_core.errors import InvalidInputError
from fite_core.eval.config import EvalConfig, resolve_config
from fite_core.eval.inputs import TriangleMesh, check_mesh, split_pair
from fite_core.eval.metrics import frame_metrics
from fite_core.eval.table import CellResult, EvalTable
from fite_core.progress import NULL_PROGRESS, Progress

logger = logging.getLogger(__name__)

PROGRESS_STAGE = "eval"

PredFrame = tuple[Float[np.ndarray, "N 3"], Float[np.ndarray, "N 3"]]
GTFrame = tuple[Float[np.ndarray, "V 3"], Int[np.ndarray, "F 3"]]
Predictions = Mapping[str, Mapping[str, Sequence[PredFrame]]]
GroundTruth = Mapping[str, Sequence[GTFrame]]


def _frames(value: object, what: str) -> Sequence[object]:
    if isinstance(value, np.ndarray | str | bytes) or not isinstance(value, Sequence):
        raise InvalidInputError(f"{what} is a {type(value).__name__}", "a list of frames", what)
    if len(value) == 0:
        raise InvalidInputError(f"{what} has no frames", "at least one frame", what)
    return value


def _check_gt(gt: object) -> dict[str, list[TriangleMesh]]:
    if not isinstance(gt, Mapping) or not gt:
        raise InvalidInputError("no ground truth", "gt[outfit] = list of (vertices, faces) per frame")
    meshes: dict[str, list[TriangleMesh]] = {}
    for outfit, frames in gt.items():
        what = f"gt[{outfit}]"
        meshes[outfit] = [
            check_mesh(*split_pair(item, ("vertices", "faces"), f"{what} frame {k}"), f"{what} frame {k}")
            for k, item in enumerate(_frames(frames, what))
        ]
    return meshes


def _check_predictions(pred: object, gt: Mapping[str, list[TriangleMesh]]) -> None:
    if not isinstance(pred, Mapping) or not pred:
        raise InvalidInputError("no predictions", "pred[method][outfit] = list of (points, normals) per frame")
    for method, outfits in pred.items():
        if not isinstance(outfits, Mapping) or not outfits:
            raise InvalidInputError(f"pred[{method}] has no outfits", "pred[method][outfit] = list of frames")
        for outfit, frames in outfits.items():
            what = f"pred[{method}][{outfit}]"
            if outfit not in gt:
                raise InvalidInputError(f"{what}: no ground truth for outfit {outfit!r}", f"one of {list(gt)}")
            frames = _frames(frames, what)
            if len(frames) != len(gt[outfit]):
                raise InvalidInputError(
                    f"{what} has {len(frames)} frames but gt[{outfit}] has {len(gt[outfit])}",
                    "one predicted frame per ground-truth frame, in the same order",
                )
            for k, item in enumerate(frames):
                check_cloud(*split_pair(item, ("points", "normals"), f"{what} frame {k}"), f"{what} frame {k}")


def evaluate_predictions(
    pred: Predictions,
    gt: GroundTruth,
    config: EvalConfig | str = "paper",
    progress: Progress = NULL_PROGRESS,
) -> EvalTable:
    """Score every method on every outfit (see the module docstring); ``config``: an EvalConfig or a preset."""
    cfg = resolve_config(config)
    meshes = _check_gt(gt)
    _check_predictions(pred, meshes)
    total = sum(len(frames) for outfits in pred.values() for frames in outfits.values())
    done = 0
    progress.update(PROGRESS_STAGE, 0, total)
    cells: dict[str, dict[str, CellResult]] = {}
    for method, outfits in pred.items():
        cells[method] = {}
        for outfit in meshes:
            if outfit not in outfits:
                continue
            scores = []
            for k, (points, normals) in enumerate(outfits[outfit]):
                progress.check_cancelled()
                mesh = meshes[outfit][k]
                source = f"pred[{method}][{outfit}] frame {k}"
                scores.append(frame_metrics(points, normals, mesh.vertices, mesh.faces, cfg, progress, source))
                done += 1
                progress.update(PROGRESS_STAGE, done, total, message=f"{method} / {outfit} frame {k}")
            cells[method][outfit] = CellResult.from_frames(scores)
            logger.info(
                "%s / %s: chamfer x1e5 %.4f, cosine %.4f over %d frames",
                method,
                outfit,
                cells[method][outfit].chamfer_scaled,
                cells[method][outfit].cosine,
                len(scores),
            )
    return EvalTable(methods=tuple(pred), outfits=tuple(meshes), cells=cells, config=cfg.to_dict())
