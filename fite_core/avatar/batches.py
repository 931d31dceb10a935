"""Which scans make up each stage-two batch: every batch drawn from all outfits' scans.

The reference (and POP) train several outfits from one dataset, the concatenation of every
outfit's frames, shuffled each epoch: a batch mixes outfits, so the shared networks' BatchNorm
statistics and Adam moments see all outfits at every step, and every outfit's features get a
gradient in most steps. :func:`batch_items` is that sampler, made a pure function of
``(seed, step)`` so that a resumed run repeats exactly what an uninterrupted one does:

- ``"frames"`` (the reference's): the items are all ``(outfit, scan)`` pairs; epoch ``e`` is a
  permutation of them seeded by ``(seed, e)``; the epochs follow each other as one stream, and
  batch ``s`` is items ``[s B, (s + 1) B)`` of the stream (a batch that straddles two epochs
  takes the end of one and the start of the next). An outfit with more scans appears more often.
- ``"balanced"``: each epoch cycles over the outfits in a seeded order and, within an outfit,
  over its scans in a seeded order, one scan per outfit in turn, so every outfit appears in the
  stream equally often whatever its number of scans (an outfit with few scans repeats them).

Dimension legend: K outfits, S_k scans of outfit k, B batch, T items per epoch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from fite_core.errors import InvalidInputError

OutfitSampling = Literal["frames", "balanced"]
OUTFIT_SAMPLINGS: tuple[str, ...] = ("frames", "balanced")
_EPOCH_STREAM = 0x5EED_0E  # keeps the epoch permutations apart from the per-step sampling's stream


@dataclass(frozen=True)
class BatchItem:
    """One scan of a batch: outfit index ``outfit`` (0..K-1) and scan index ``scan`` in that outfit."""

    outfit: int
    scan: int


def _check_counts(counts: Sequence[int]) -> list[int]:
    out = [int(c) for c in counts]
    if not out or any(c < 1 for c in out):
        raise InvalidInputError(f"scans per outfit {out}", "at least one outfit, each with at least one scan")
    return out


def items_per_epoch(counts: Sequence[int], sampling: OutfitSampling = "frames") -> int:
    """T: items of one epoch (all scans; ``balanced``: K x the largest outfit's scans)."""
    c = _check_counts(counts)
    return sum(c) if sampling == "frames" else len(c) * max(c)


def epoch_items(counts: Sequence[int], epoch: int, seed: int, sampling: OutfitSampling = "frames") -> list[BatchItem]:
    """The T items of ``epoch`` in their shuffled order (see the module docstring)."""
    if sampling not in OUTFIT_SAMPLINGS:
        raise InvalidInputError(f"outfit sampling {sampling!r}", " | ".join(OUTFIT_SAMPLINGS))
    c = _check_counts(counts)
    rng = np.random.default_rng([seed, _EPOCH_STREAM, epoch])
    if sampling == "frames":
        pairs = [BatchItem(k, s) for k, n in enumerate(c) for s in range(n)]
        return [pairs[i] for i in rng.permutation(len(pairs))]
    longest = max(c)
    order = [rng.permutation(n) for n in c]
    items: list[BatchItem] = []
    for r in range(longest):
        for k in rng.permutation(len(c)):
            items.append(BatchItem(int(k), int(order[k][r % c[k]])))
    return items


def batch_items(
    counts: Sequence[int], step: int, batch_size: int, seed: int, sampling: OutfitSampling = "frames"
) -> list[BatchItem]:
    """The items of batch ``step``: ``min(batch_size, T)`` consecutive items of the epoch stream."""
    if step < 0 or batch_size < 1:
        raise InvalidInputError(f"step {step}, batch size {batch_size}", "step >= 0 and batch size >= 1")
    per_epoch = items_per_epoch(counts, sampling)
    size = min(batch_size, per_epoch)
    start = step * size
    out: list[BatchItem] = []
    epoch = start // per_epoch
    offset = start - epoch * per_epoch
    while len(out) < size:
        items = epoch_items(counts, epoch, seed, sampling)
        out.extend(items[offset : offset + size - len(out)])
        epoch, offset = epoch + 1, 0
    return out


def steps_per_epoch(counts: Sequence[int], batch_size: int, sampling: OutfitSampling = "frames") -> int:
    """Batches of one pass over the epoch's items (the last one may straddle into the next epoch)."""
    return -(-items_per_epoch(counts, sampling) // min(batch_size, items_per_epoch(counts, sampling)))


__all__ = [
    "OUTFIT_SAMPLINGS",
    "BatchItem",
    "OutfitSampling",
    "batch_items",
    "epoch_items",
    "items_per_epoch",
    "steps_per_epoch",
]
