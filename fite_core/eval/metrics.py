"""Per-frame metrics of the paper's protocol (paper 4.1) and a fast point-based variant.

Dimension legend: N points, V vertices, F faces, S surface samples.

Protocol (``EvalConfig.mode == "protocol"``, :func:`protocol_metrics`):

1. the predicted oriented point cloud is meshed by screened Poisson reconstruction
   (:mod:`fite_core.data.poisson`); the ground truth is a closed mesh already;
2. ``num_samples`` area-uniform samples with face normals are drawn on each mesh;
3. Chamfer-L2: each sample's exact distance to the *other mesh's surface*, divided by the
   ground truth's bounding-box diagonal, squared and averaged per direction; the result is the
   mean of the two directions (the halved sum). Tables show it x :data:`CHAMFER_TABLE_SCALE`;
4. cosine similarity: each sample's nearest *sample* on the other mesh (KD-tree), the dot product
   of their face normals averaged per direction (signed means ``c1``, ``c2``); the result is
   ``(|c1| + |c2|) / 2``, so a consistently flipped orientation still scores 1.

Point-based variant (``mode == "points"``, :func:`point_metrics`): no meshing; the predicted points
are used as they are, with ``num_samples`` GT surface samples. Pred -> GT: each predicted point's
exact distance to the GT surface, and the dot product of its normal with that of the nearest GT
sample. GT -> pred: each GT sample's distance to the nearest *predicted point* and the dot product
with that point's normal. Same normalisation and the same two formulas. How it differs:

- it skips Poisson (seconds per frame) and so neither smooths noise nor closes holes: stray
  points count fully, and a hole shows as larger GT -> pred distances;
- the predicted points weigh as they are spread (denser regions count more), not by area;
- GT -> pred distances go to the nearest point, not to the surface between the points. For
  points spread at random over the surface (area A, N points, spacing s = sqrt(A / N)) the mean
  squared nearest-point distance is s² / π, so even a perfect prediction scores a Chamfer of
  about s² / (2 π diagonal²): for 50k points on a person (A ≈ 2 m², diagonal ≈ 2.5 m) that is
  ≈ 0.1 x 10^-5, of the order of the paper's figures for tight clothing. Use this variant to
  compare methods evaluated the same way, not against the paper's numbers.

:func:`mesh_metrics_reference` and :func:`point_metrics_reference` compute the same with
brute-force distances (for tests).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np
from jaxtyping import Float

from fite_core.data.poisson import poisson_reconstruct
from fite_core.data.sampling import sample_surface
from fite_core.data.validate import OrientedCloud, check_cloud
from fite_core.eval.config import EvalConfig
from fite_core.eval.distance import (
    ClosestPoints,
    MeshDistance,
    nearest_neighbours,
    nearest_neighbours_reference,
    point_mesh_distance_reference,
)
from fite_core.eval.inputs import TriangleMesh, check_mesh
from fite_core.progress import NULL_PROGRESS, Progress

logger = logging.getLogger(__name__)

CHAMFER_TABLE_SCALE = 1e5  # paper Table 1 reports Chamfer-L2 x 10^5
GT_SEED_OFFSET = 1  # the ground truth's samples use seed + 1, the prediction's seed

SurfaceQuery = Callable[[Float[np.ndarray, "N 3"], TriangleMesh], ClosestPoints]
PointQuery = Callable[[Float[np.ndarray, "N 3"], Float[np.ndarray, "S 3"]], ClosestPoints]


@dataclass(frozen=True)
class DirectionalScore:
    """A metric in both directions and their combination."""

    pred_to_gt: float
    gt_to_pred: float
    value: float


@dataclass(frozen=True)
class FrameMetrics:
    """The figures of one frame.

    Attributes:
        chamfer: Chamfer-L2, normalised by the GT bounding-box diagonal, halved sum (not x 10^5).
        cosine: ``(|cosine_pred_to_gt| + |cosine_gt_to_pred|) / 2``.
        chamfer_pred_to_gt, chamfer_gt_to_pred: the normalised mean squared distance per direction.
        cosine_pred_to_gt, cosine_gt_to_pred: the signed mean dot product per direction.
        diagonal: the GT bounding-box diagonal (metres).
        mode: ``"protocol"`` or ``"points"``.
        pred_closed: whether the Poisson mesh of the prediction is closed (``None`` in ``points``).
        seconds: wall time of this frame.
    """

    chamfer: float
    cosine: float
    chamfer_pred_to_gt: float
    chamfer_gt_to_pred: float
    cosine_pred_to_gt: float
    cosine_gt_to_pred: float
    diagonal: float
    mode: str
    pred_closed: bool | None = None
    seconds: float = 0.0

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def bbox_diagonal(vertices: Float[np.ndarray, "V 3"]) -> float:
    """Length of the axis-aligned bounding box's diagonal."""
    return float(np.linalg.norm(vertices.max(0) - vertices.min(0)))


def chamfer_l2(
    sq_pred_to_gt: Float[np.ndarray, " N"], sq_gt_to_pred: Float[np.ndarray, " S"], diagonal: float
) -> DirectionalScore:
    """Per direction mean((d / diagonal)²); value = the mean of the two directions."""
    a = float(np.mean(sq_pred_to_gt)) / diagonal**2
    b = float(np.mean(sq_gt_to_pred)) / diagonal**2
    return DirectionalScore(pred_to_gt=a, gt_to_pred=b, value=0.5 * (a + b))


def cosine_similarity(
    dots_pred_to_gt: Float[np.ndarray, " N"], dots_gt_to_pred: Float[np.ndarray, " S"]
) -> DirectionalScore:
    """Per direction the signed mean dot product c; value = (|c1| + |c2|) / 2."""
    a = float(np.mean(dots_pred_to_gt))
    b = float(np.mean(dots_gt_to_pred))
    return DirectionalScore(pred_to_gt=a, gt_to_pred=b, value=0.5 * (abs(a) + abs(b)))


def _dots(n1: Float[np.ndarray, "N 3"], n2: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, " N"]:
    return np.einsum("nc,nc->n", n1, n2)


def _figures(
    chamfer: DirectionalScore, cosine: DirectionalScore, diagonal: float, mode: str, closed: bool | None
) -> FrameMetrics:
    return FrameMetrics(
        chamfer=chamfer.value,
        cosine=cosine.value,
        chamfer_pred_to_gt=chamfer.pred_to_gt,
        chamfer_gt_to_pred=chamfer.gt_to_pred,
        cosine_pred_to_gt=cosine.pred_to_gt,
        cosine_gt_to_pred=cosine.gt_to_pred,
        diagonal=diagonal,
        mode=mode,
        pred_closed=closed,
    )


def _mesh_metrics(
    pred: TriangleMesh,
    gt: TriangleMesh,
    config: EvalConfig,
    surface: SurfaceQuery,
    nearest: PointQuery,
    closed: bool | None,
) -> FrameMetrics:
    sp = sample_surface(pred.vertices, pred.faces, config.num_samples, seed=config.seed)
    sg = sample_surface(gt.vertices, gt.faces, config.num_samples, seed=config.seed + GT_SEED_OFFSET)
    chamfer = chamfer_l2(
        surface(sp.points, gt).sq_distances, surface(sg.points, pred).sq_distances, bbox_diagonal(gt.vertices)
    )
    nn_pg = nearest(sp.points, sg.points).index
    nn_gp = nearest(sg.points, sp.points).index
    cosine = cosine_similarity(_dots(sp.normals, sg.normals[nn_pg]), _dots(sg.normals, sp.normals[nn_gp]))
    return _figures(chamfer, cosine, bbox_diagonal(gt.vertices), "protocol", closed)


def _point_metrics(
    pred: OrientedCloud, gt: TriangleMesh, config: EvalConfig, surface: SurfaceQuery, nearest: PointQuery
) -> FrameMetrics:
    sg = sample_surface(gt.vertices, gt.faces, config.num_samples, seed=config.seed + GT_SEED_OFFSET)
    to_pred = nearest(sg.points, pred.points)
    chamfer = chamfer_l2(surface(pred.points, gt).sq_distances, to_pred.sq_distances, bbox_diagonal(gt.vertices))
    nn_pg = nearest(pred.points, sg.points).index
    cosine = cosine_similarity(_dots(pred.normals, sg.normals[nn_pg]), _dots(sg.normals, pred.normals[to_pred.index]))
    return _figures(chamfer, cosine, bbox_diagonal(gt.vertices), "points", None)


def _fast_queries(config: EvalConfig, progress: Progress) -> tuple[SurfaceQuery, PointQuery]:
    def surface(points: np.ndarray, mesh: TriangleMesh) -> ClosestPoints:
        return MeshDistance(mesh.vertices, mesh.faces).query(points, config.chunk_size, progress)

    def nearest(query: np.ndarray, ref: np.ndarray) -> ClosestPoints:
        progress.check_cancelled()
        return nearest_neighbours(query, ref, config.workers)

    return surface, nearest


def _reference_surface(points: np.ndarray, mesh: TriangleMesh) -> ClosestPoints:
    return point_mesh_distance_reference(points, mesh.vertices, mesh.faces)


def mesh_metrics(
    pred: TriangleMesh, gt: TriangleMesh, config: EvalConfig, progress: Progress = NULL_PROGRESS
) -> FrameMetrics:
    """Protocol steps 2-4 on two meshes (the prediction already meshed)."""
    return _mesh_metrics(pred, gt, config, *_fast_queries(config, progress), closed=None)


def mesh_metrics_reference(pred: TriangleMesh, gt: TriangleMesh, config: EvalConfig) -> FrameMetrics:
    """:func:`mesh_metrics` with brute-force distances and neighbours (slow, for tests)."""
    return _mesh_metrics(pred, gt, config, _reference_surface, nearest_neighbours_reference, closed=None)


def point_metrics(
    pred: OrientedCloud, gt: TriangleMesh, config: EvalConfig, progress: Progress = NULL_PROGRESS
) -> FrameMetrics:
    """The point-based variant (see the module docstring)."""
    return _point_metrics(pred, gt, config, *_fast_queries(config, progress))


def point_metrics_reference(pred: OrientedCloud, gt: TriangleMesh, config: EvalConfig) -> FrameMetrics:
    """:func:`point_metrics` with brute-force distances and neighbours (slow, for tests)."""
    return _point_metrics(pred, gt, config, _reference_surface, nearest_neighbours_reference)


def protocol_metrics(
    pred: OrientedCloud,
    gt: TriangleMesh,
    config: EvalConfig,
    progress: Progress = NULL_PROGRESS,
    source: str | None = None,
) -> FrameMetrics:
    """The paper's protocol: Poisson mesh of the prediction, then :func:`mesh_metrics`."""
    mesh = poisson_reconstruct(pred.points, pred.normals, config.poisson, source=source)
    progress.check_cancelled()
    pred_mesh = TriangleMesh(vertices=mesh.vertices, faces=mesh.faces)
    return _mesh_metrics(pred_mesh, gt, config, *_fast_queries(config, progress), closed=mesh.is_closed)


def frame_metrics(
    points: object,
    normals: object,
    gt_vertices: object,
    gt_faces: object,
    config: EvalConfig,
    progress: Progress = NULL_PROGRESS,
    source: str | None = None,
) -> FrameMetrics:
    """Check one frame's inputs and score it in ``config.mode``."""
    pred = check_cloud(points, normals, source)
    gt = check_mesh(gt_vertices, gt_faces, source)
    start = time.perf_counter()
    if config.mode == "protocol":
        result = protocol_metrics(pred, gt, config, progress, source)
    else:
        result = point_metrics(pred, gt, config, progress)
    seconds = time.perf_counter() - start
    logger.debug("%s: chamfer %.4g, cosine %.4f in %.2f s", source or "frame", result.chamfer, result.cosine, seconds)
    return replace(result, seconds=seconds)
