"""Training samples of stage one: posed points around each scan and their inside/outside labels.

Per scan (all in the posed space with the scan translation removed):
    * ``surface_points`` near-surface points: surface samples (the scan's ``scan_pc`` or its mesh
      vertices) drawn without replacement (with replacement if there are too few), plus
      N(0, σ²) noise on every coordinate;
    * ``uniform_points`` points uniform in the box ``[-h, h]³``.
Label: 1 inside the watertight scan mesh, 0 outside, by the generalised winding number
(libigl's fast winding number; the exact one is the reference) against ``inside_threshold``.

Dimension legend: B batch (scans), N points per scan, V vertices, F faces, Q query points.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import igl
import numpy as np
import torch
from jaxtyping import Bool, Float, Int
from torch import Tensor

from fite_core.data.scan import Scan
from fite_core.errors import InvalidInputError, ShapeError
from fite_core.template.config import SURFACE_FROM_POINTS, SamplingConfig
from fite_core.template.correspondence import Correspondences

DEFAULT_INSIDE_THRESHOLD = 0.5


@dataclass(frozen=True)
class TrainingSamples:
    """Posed training points of a set of scans (or a batch of them).

    Attributes:
        points: posed points, scan translation removed, metres.
        labels: 1.0 inside the scan, 0.0 outside.
        scan_index: index of each row's scan in the caller's scan list.
        correspondences: canonical candidates of ``points`` (``cached`` mode), or ``None``.
    """

    points: Float[Tensor, "B N 3"]
    labels: Float[Tensor, "B N"]
    scan_index: Int[Tensor, " B"]
    correspondences: Correspondences | None = None

    @property
    def batch_size(self) -> int:
        return int(self.points.shape[0])

    def select(self, rows: Sequence[int] | Int[Tensor, " K"]) -> TrainingSamples:
        """A batch of rows (scans) of this set, with their cached correspondences if any."""
        index = torch.as_tensor(rows, dtype=torch.long, device=self.points.device)
        corr = None if self.correspondences is None else self.correspondences.select(index)
        return TrainingSamples(self.points[index], self.labels[index], self.scan_index[index], corr)

    def with_correspondences(self, correspondences: Correspondences) -> TrainingSamples:
        if correspondences.candidates.shape[:2] != self.points.shape[:2]:
            raise ShapeError(
                f"correspondences of shape {tuple(correspondences.candidates.shape)} for points "
                f"{tuple(self.points.shape)}",
                accepted="candidates B x N x I x 3 for the same B x N points",
            )
        return replace(self, correspondences=correspondences)

    def to(self, device: str | torch.device) -> TrainingSamples:
        corr = None if self.correspondences is None else self.correspondences.to(device)
        return TrainingSamples(self.points.to(device), self.labels.to(device), self.scan_index.to(device), corr)


def _mesh_arrays(
    vertices: np.ndarray, faces: np.ndarray, queries: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contiguous float64 / int64 copies as libigl wants them, shapes checked."""
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    q = np.ascontiguousarray(queries, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ShapeError(
            f"mesh of vertices {v.shape} and faces {f.shape}", accepted="V x 3 vertices and F x 3 triangles"
        )
    if q.ndim != 2 or q.shape[1] != 3:
        raise ShapeError(f"query points have shape {q.shape}", accepted="Q x 3 points")
    return v, f, q


def winding_numbers(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], queries: Float[np.ndarray, "Q 3"]
) -> Float[np.ndarray, " Q"]:
    """Generalised winding numbers of a triangle mesh at the queries (libigl's fast approximation)."""
    return np.asarray(igl.fast_winding_number(*_mesh_arrays(vertices, faces, queries)))


def winding_numbers_reference(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], queries: Float[np.ndarray, "Q 3"]
) -> Float[np.ndarray, " Q"]:
    """Exact generalised winding numbers (solid angles summed over all faces; slower)."""
    return np.asarray(igl.winding_number(*_mesh_arrays(vertices, faces, queries)))


def inside_mask(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    queries: Float[np.ndarray, "Q 3"],
    threshold: float = DEFAULT_INSIDE_THRESHOLD,
) -> Bool[np.ndarray, " Q"]:
    """Whether each query lies inside the closed mesh (winding number above ``threshold``)."""
    return winding_numbers(vertices, faces, queries) > threshold


def sample_scan_points(scan: Scan, config: SamplingConfig, rng: np.random.Generator) -> Float[np.ndarray, "N 3"]:
    """Near-surface then uniform points of one scan, translation removed."""
    source = scan.points if config.surface_source == SURFACE_FROM_POINTS else scan.vertices
    if config.surface_points > 0 and source.shape[0] == 0:
        raise InvalidInputError(f"the scan has no {config.surface_source} to sample", "a scan with surface samples")
    parts = []
    if config.surface_points > 0:
        replace_draw = source.shape[0] < config.surface_points
        pick = rng.choice(source.shape[0], size=config.surface_points, replace=replace_draw)
        noise = rng.normal(0.0, config.noise_sigma, size=(config.surface_points, 3))
        parts.append(source[pick] - scan.transl + noise)
    if config.uniform_points > 0:
        h = config.box_half_extent
        parts.append(rng.uniform(-h, h, size=(config.uniform_points, 3)))
    return np.concatenate(parts, 0)


def sample_training_set(
    scans: Sequence[Scan],
    config: SamplingConfig | None = None,
    rng: np.random.Generator | None = None,
    scan_indices: Sequence[int] | None = None,
    device: str | torch.device = "cpu",
) -> TrainingSamples:
    """Points and labels of each scan (row k of the result belongs to ``scans[k]``).

    Args:
        scans: the posed scans (closed meshes).
        config: counts, noise, box, label threshold.
        rng: the random generator (seeded by the caller; default: a fresh one of seed 0).
        scan_indices: the index to record for each scan (default ``0 .. len(scans) - 1``).
        device: torch device of the result.
    """
    cfg = config or SamplingConfig()
    gen = rng if rng is not None else np.random.default_rng(0)
    if not scans:
        raise InvalidInputError("no scans to sample", "at least one scan")
    indices = list(range(len(scans))) if scan_indices is None else list(scan_indices)
    if len(indices) != len(scans):
        raise InvalidInputError(f"{len(indices)} scan indices for {len(scans)} scans", "one index per scan")
    points, labels = [], []
    for scan in scans:
        pts = sample_scan_points(scan, cfg, gen)
        inside = inside_mask(scan.vertices - scan.transl, scan.faces, pts, cfg.inside_threshold)
        points.append(pts)
        labels.append(inside)
    return TrainingSamples(
        points=torch.as_tensor(np.stack(points), dtype=torch.float32, device=device),
        labels=torch.as_tensor(np.stack(labels), dtype=torch.float32, device=device),
        scan_index=torch.as_tensor(indices, dtype=torch.long, device=device),
    )
