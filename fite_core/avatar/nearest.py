"""Nearest neighbours on the CPU without CUDA extensions, and a differentiable gather.

Indices are found without gradients; the gradient of a loss flows through the *gathered
coordinates* (:func:`gather_points`), not through the indices (as in every Chamfer loss).

Methods (:data:`METHODS`):

- ``"cdist"``: chunked ``torch.cdist`` + ``argmin`` over the reference set, ``chunk_size`` query
  points at a time (memory ``chunk_size x K`` floats). Exact up to float rounding of the
  matrix-product form of the distance; runs on any device (the only method on a GPU).
- ``"kdtree"``: ``scipy.spatial.cKDTree`` built on the reference set, queried with all CPU
  workers. O((M + K) log K) instead of O(M K): much faster for large sets on the CPU
  (50k x 50k: tens of ms instead of seconds).
- ``"auto"``: ``kdtree`` for CPU tensors with ``M x K >= KDTREE_MIN_PAIRS``, ``cdist`` otherwise
  (small sets, or tensors on an accelerator).
- :func:`nearest_indices_reference`: an explicit double loop, for tests only.

Ties (several reference points at the same distance) may be broken differently by the methods;
any of the tied indices is a correct answer.

Dimension legend: B batch, M query points, K reference points, C coordinates.
"""

from __future__ import annotations

import numpy as np
import torch
from jaxtyping import Float, Int
from scipy.spatial import cKDTree
from torch import Tensor

from fite_core.errors import InvalidInputError, ShapeError

METHODS = ("auto", "cdist", "kdtree")
KDTREE_MIN_PAIRS = 1 << 22  # ~4M query x reference pairs: below it cdist is as fast and has no set-up cost
DEFAULT_CHUNK = 4096
ALL_WORKERS = -1


def _check_sets(query: Tensor, ref: Tensor) -> None:
    if query.ndim != 3 or ref.ndim != 3 or query.shape[0] != ref.shape[0] or query.shape[2] != ref.shape[2]:
        raise ShapeError(
            f"query {tuple(query.shape)}, reference {tuple(ref.shape)}",
            accepted="B x M x C and B x K x C (same B and C)",
        )
    if ref.shape[1] < 1:
        raise ShapeError(f"reference set has shape {tuple(ref.shape)}", accepted="at least one reference point")


def resolve_method(method: str, query: Tensor, ref: Tensor) -> str:
    """The concrete method ``"auto"`` stands for with these sets (see the module docstring)."""
    if method not in METHODS:
        raise InvalidInputError(f"nearest-neighbour method {method!r}", " | ".join(METHODS))
    if method != "auto":
        return method
    pairs = query.shape[-2] * ref.shape[-2]
    return "kdtree" if query.device.type == "cpu" and pairs >= KDTREE_MIN_PAIRS else "cdist"


@torch.no_grad()
def _cdist_indices(query: Tensor, ref: Tensor, chunk_size: int) -> Tensor:
    out = torch.empty(query.shape[:2], dtype=torch.long, device=query.device)
    for start in range(0, query.shape[1], chunk_size):
        d = torch.cdist(query[:, start : start + chunk_size], ref)
        out[:, start : start + chunk_size] = d.argmin(-1)
    return out


@torch.no_grad()
def _kdtree_indices(query: Tensor, ref: Tensor) -> Tensor:
    out = []
    for q, r in zip(query, ref, strict=True):
        tree = cKDTree(r.detach().cpu().double().numpy())
        _, idx = tree.query(q.detach().cpu().double().numpy(), k=1, workers=ALL_WORKERS)
        out.append(torch.from_numpy(np.asarray(idx, dtype=np.int64)))
    return torch.stack(out).to(query.device)


def nearest_indices(
    query: Float[Tensor, "B M C"], ref: Float[Tensor, "B K C"], method: str = "auto", chunk_size: int = DEFAULT_CHUNK
) -> Int[Tensor, "B M"]:
    """Index into ``ref`` of the nearest reference point of every query point (no gradient)."""
    _check_sets(query, ref)
    if chunk_size < 1:
        raise InvalidInputError(f"chunk_size = {chunk_size}", "a positive number of query points")
    if query.shape[1] == 0:
        return torch.empty(query.shape[:2], dtype=torch.long, device=query.device)
    if resolve_method(method, query, ref) == "kdtree":
        return _kdtree_indices(query, ref)
    return _cdist_indices(query.detach(), ref.detach(), chunk_size)


def nearest_indices_reference(query: Float[Tensor, "B M C"], ref: Float[Tensor, "B K C"]) -> Int[Tensor, "B M"]:
    """Slow explicit double loop (first index among ties), for tests."""
    _check_sets(query, ref)
    q, r = query.detach().double().cpu(), ref.detach().double().cpu()
    out = torch.empty(query.shape[:2], dtype=torch.long)
    for b in range(q.shape[0]):
        for i in range(q.shape[1]):
            best, best_d = 0, float("inf")
            for k in range(r.shape[1]):
                d = float(((q[b, i] - r[b, k]) ** 2).sum())
                if d < best_d:
                    best, best_d = k, d
            out[b, i] = best
    return out.to(query.device)


def gather_points(points: Float[Tensor, "B K C"], indices: Int[Tensor, "B M"]) -> Float[Tensor, "B M C"]:
    """``points[b, indices[b, m]]``; differentiable in ``points``."""
    if indices.ndim != 2 or points.ndim != 3 or indices.shape[0] != points.shape[0]:
        raise ShapeError(
            f"points {tuple(points.shape)}, indices {tuple(indices.shape)}", accepted="B x K x C and B x M"
        )
    return torch.gather(points, 1, indices[..., None].expand(-1, -1, points.shape[2]))
