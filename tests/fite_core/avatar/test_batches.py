"""Stage two's batches draw scans from every outfit (fite_core.avatar.batches)."""

from __future__ import annotations

from collections import Counter

import pytest

from fite_core.avatar.batches import batch_items, epoch_items, items_per_epoch, steps_per_epoch
from fite_core.errors import InvalidInputError


def test_an_epoch_is_a_permutation_of_every_outfits_scans():
    counts = [3, 5, 2]
    items = epoch_items(counts, epoch=0, seed=7)
    assert sorted((i.outfit, i.scan) for i in items) == [(k, s) for k, n in enumerate(counts) for s in range(n)]
    assert epoch_items(counts, epoch=1, seed=7) != items  # reshuffled each epoch
    assert epoch_items(counts, epoch=0, seed=7) == items  # a pure function of (seed, epoch)


def test_batches_walk_the_epoch_stream_and_mix_outfits():
    counts = [4, 4, 4]
    per_epoch = items_per_epoch(counts)
    assert per_epoch == 12 and steps_per_epoch(counts, 4) == 3
    stream = [it for step in range(6) for it in batch_items(counts, step, 4, seed=1)]
    assert stream[:12] == epoch_items(counts, 0, 1) and stream[12:] == epoch_items(counts, 1, 1)
    mixed = [len({it.outfit for it in batch_items(counts, s, 4, seed=1)}) for s in range(30)]
    assert max(mixed) > 1 and sum(m > 1 for m in mixed) > 20  # most batches hold several outfits


def test_a_batch_straddling_two_epochs_takes_the_end_of_one_and_the_start_of_the_next():
    counts = [2, 3]  # 5 items per epoch, batch 2: step 2 takes item 4 of epoch 0 and item 0 of epoch 1
    b = batch_items(counts, 2, 2, seed=3)
    assert b == [epoch_items(counts, 0, 3)[4], epoch_items(counts, 1, 3)[0]]
    assert batch_items(counts, 0, 10, seed=3) == epoch_items(counts, 0, 3)  # batch capped at the epoch's size


def test_balanced_sampling_gives_every_outfit_the_same_share():
    counts = [2, 10]
    items = epoch_items(counts, 0, seed=0, sampling="balanced")
    share = Counter(i.outfit for i in items)
    assert share[0] == share[1] == 10
    assert {i.scan for i in items if i.outfit == 0} == {0, 1}
    assert {i.scan for i in items if i.outfit == 1} == set(range(10))
    frames = Counter(i.outfit for i in epoch_items(counts, 0, seed=0))
    assert frames[1] == 5 * frames[0]  # the reference's sampling follows the scan counts


@pytest.mark.parametrize(
    "counts, step, batch, sampling",
    [([], 0, 1, "frames"), ([2, 0], 0, 1, "frames"), ([2], -1, 1, "frames"), ([2], 0, 0, "frames"), ([2], 0, 1, "x")],
)
def test_bad_arguments_are_refused(counts, step, batch, sampling):
    with pytest.raises(InvalidInputError):
        batch_items(counts, step, batch, seed=0, sampling=sampling)
