"""Which scans make up each stage-two batch: every batch drawn from all outfits' scans.

The reference (and POP) train several outfits from one dataset, the concatenation of every
outfit's frames, shuffled each epoch: a batch mixes outfits, so the shared networks' BatchNorm
statistics and Adam moments see all outfits at every step, and every outfit's features get a
gradient in most steps. :func:`batch_items` is that sampler (and two others), made a pure function
of ``(seed, step)`` so that a resumed run repeats exactly what an uninterrupted one does:

- ``"every_outfit"`` (the default): every batch holds every outfit, in equal shares: with K
  outfits and batch B (raised to K when smaller), each outfit gets ``B // K`` scans and the
  ``B % K`` extra places go round the outfits in a seeded order, step after step. Within an
  outfit the scans follow the reference's shuffling: the outfit's own stream of epochs, each a
  permutation of its scans seeded by ``(seed, outfit, epoch)``. So every outfit's features get a
  gradient at every step and every BatchNorm batch (and every Adam step of the shared networks)
  sees all outfits in the same proportions. Why: with ``"frames"`` an outfit is missing from many
  batches (batch 2, three outfits: about 2 steps in 5), and the ``pop`` baseline, whose outfits
  share their points and position maps, leaked: on the tiny preset its tight outfit's held-out
  Chamfer beside a skirt and a dress was +24% of tight trained alone; with every outfit in every
  batch +15% at one scan per outfit and step, +6% at two (tests/fite_core/avatar/test_outfit_leakage.py).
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

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from fite_core.errors import InvalidInputError

OutfitSampling = Literal["every_outfit", "frames", "balanced"]
OUTFIT_SAMPLINGS: tuple[str, ...] = ("every_outfit", "frames", "balanced")
DEFAULT_OUTFIT_SAMPLING: OutfitSampling = "every_outfit"
_EPOCH_STREAM = 0x5EED_0E  # keeps the epoch permutations apart from the per-step sampling's stream
_ORDER_STREAM = 0x0DE5  # the outfits' order for the extra places of ``every_outfit``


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


def _check_sampling(sampling: str) -> None:
    if sampling not in OUTFIT_SAMPLINGS:
        raise InvalidInputError(f"outfit sampling {sampling!r}", " | ".join(OUTFIT_SAMPLINGS))


def items_per_epoch(counts: Sequence[int], sampling: OutfitSampling = "frames") -> int:
    """T: items of one epoch (all scans; ``balanced`` and ``every_outfit``: K x the largest outfit's scans)."""
    c = _check_counts(counts)
    return sum(c) if sampling == "frames" else len(c) * max(c)


def effective_batch(counts: Sequence[int], batch_size: int, sampling: OutfitSampling = "frames") -> int:
    """The scans a batch really holds: ``batch_size`` capped at the epoch's T (``every_outfit``: first
    raised to K, so that every outfit is in it)."""
    _check_sampling(sampling)
    if batch_size < 1:
        raise InvalidInputError(f"batch size {batch_size}", "batch size >= 1")
    c = _check_counts(counts)
    want = max(batch_size, len(c)) if sampling == "every_outfit" else batch_size
    return min(want, items_per_epoch(c, sampling))


def epoch_items(counts: Sequence[int], epoch: int, seed: int, sampling: OutfitSampling = "frames") -> list[BatchItem]:
    """The T items of ``epoch`` in their shuffled order (see the module docstring)."""
    _check_sampling(sampling)
    c = _check_counts(counts)
    if sampling == "every_outfit":
        raise InvalidInputError("epoch_items of 'every_outfit'", "'frames' or 'balanced' (every_outfit draws by batch)")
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
    size = effective_batch(counts, batch_size, sampling)
    if sampling == "every_outfit":
        return _every_outfit_batch(_check_counts(counts), step, size, seed)
    per_epoch = items_per_epoch(counts, sampling)
    start = step * size
    out: list[BatchItem] = []
    epoch = start // per_epoch
    offset = start - epoch * per_epoch
    while len(out) < size:
        items = epoch_items(counts, epoch, seed, sampling)
        out.extend(items[offset : offset + size - len(out)])
        epoch, offset = epoch + 1, 0
    return out


def outfit_scan(count: int, outfit: int, draw: int, seed: int) -> int:
    """The scan of an outfit's ``draw``-th draw under ``every_outfit``: its epochs one after the other,
    epoch ``e`` a permutation of its ``count`` scans seeded by ``(seed, outfit, e)``."""
    epoch, offset = divmod(draw, count)
    rng = np.random.default_rng([seed, _EPOCH_STREAM, outfit, epoch])
    return int(rng.permutation(count)[offset])


def _extras_before(step: int, extra: int, position: int, k: int) -> int:
    """Extra places an outfit at ``position`` of the order got in steps ``0 .. step - 1``: the places
    ``j < step x extra`` with ``j mod K == position``."""
    return max(0, -(-(step * extra - position) // k))


def _every_outfit_batch(counts: list[int], step: int, size: int, seed: int) -> list[BatchItem]:
    k = len(counts)
    share, extra = divmod(size, k)
    order = [int(o) for o in np.random.default_rng([seed, _ORDER_STREAM]).permutation(k)]
    position = {o: p for p, o in enumerate(order)}
    extras_now = Counter(order[j % k] for j in range(step * extra, (step + 1) * extra))
    items: list[BatchItem] = []
    for outfit, count in enumerate(counts):
        first = step * share + _extras_before(step, extra, position[outfit], k)
        for draw in range(first, first + share + extras_now[outfit]):
            items.append(BatchItem(outfit, outfit_scan(count, outfit, draw, seed)))
    return items


def steps_per_epoch(counts: Sequence[int], batch_size: int, sampling: OutfitSampling = "frames") -> int:
    """Batches of one pass over the epoch's items (the last one may straddle into the next epoch)."""
    return -(-items_per_epoch(counts, sampling) // effective_batch(counts, batch_size, sampling))


__all__ = [
    "DEFAULT_OUTFIT_SAMPLING",
    "OUTFIT_SAMPLINGS",
    "BatchItem",
    "OutfitSampling",
    "batch_items",
    "effective_batch",
    "epoch_items",
    "items_per_epoch",
    "outfit_scan",
    "steps_per_epoch",
]
