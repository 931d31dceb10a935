"""Stage two's batches draw scans from every outfit (fite_core.avatar.batches)."""

from __future__ import annotations

from collections import Counter

import pytest

from fite_core.avatar.batches import (
    batch_items,
    effective_batch,
    epoch_items,
    items_per_epoch,
    outfit_scan,
    steps_per_epoch,
)
from fite_core.avatar.config import AvatarTrainConfig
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


def test_every_outfit_sampling_puts_every_outfit_in_every_batch_in_equal_shares():
    counts = [4, 4, 4]
    assert AvatarTrainConfig.preset("cpu").outfit_sampling == "every_outfit"  # the default
    for batch, shares in ((1, [1, 1, 1]), (2, [1, 1, 1]), (3, [1, 1, 1]), (6, [2, 2, 2])):
        for step in range(9):
            got = Counter(it.outfit for it in batch_items(counts, step, batch, seed=5, sampling="every_outfit"))
            assert [got[k] for k in range(3)] == shares, (batch, step)
    extra = [Counter(it.outfit for it in batch_items(counts, s, 4, seed=5, sampling="every_outfit")) for s in range(6)]
    assert all(sorted(c.values()) == [1, 1, 2] for c in extra)
    assert Counter(max(c, key=c.__getitem__) for c in extra) == {0: 2, 1: 2, 2: 2}  # the extra place goes round
    assert effective_batch(counts, 2, "every_outfit") == 3 and steps_per_epoch(counts, 2, "every_outfit") == 4


def test_every_outfit_sampling_shuffles_each_outfits_scans_per_epoch_and_repeats_itself():
    counts = [2, 5, 3]
    stream = [batch_items(counts, s, 6, seed=2, sampling="every_outfit") for s in range(10)]
    assert stream == [batch_items(counts, s, 6, seed=2, sampling="every_outfit") for s in range(10)]
    for k, n in enumerate(counts):
        scans = [it.scan for b in stream for it in b if it.outfit == k]  # 2 draws per step
        assert scans == [outfit_scan(n, k, d, seed=2) for d in range(20)]
        epochs = [scans[e * n : (e + 1) * n] for e in range(20 // n)]
        assert all(sorted(e) == list(range(n)) for e in epochs)  # each epoch a permutation of its scans
        assert len({tuple(e) for e in epochs}) > 1  # reshuffled
    assert len(batch_items([4], 0, 6, seed=0, sampling="every_outfit")) == 4  # capped at the epoch's size


def test_every_outfit_sampling_with_an_odd_batch_gives_every_scan_its_turn():
    counts = [3, 3]
    seen = Counter(
        (it.outfit, it.scan) for s in range(6) for it in batch_items(counts, s, 3, seed=0, sampling="every_outfit")
    )
    assert sum(seen.values()) == 18 and set(seen) == {(k, s) for k in range(2) for s in range(3)}
    assert set(seen.values()) == {3}  # 9 draws per outfit over 6 steps: every scan 3 times


@pytest.mark.parametrize(
    "counts, step, batch, sampling",
    [([], 0, 1, "frames"), ([2, 0], 0, 1, "frames"), ([2], -1, 1, "frames"), ([2], 0, 0, "frames"), ([2], 0, 1, "x")],
)
def test_bad_arguments_are_refused(counts, step, batch, sampling):
    with pytest.raises(InvalidInputError):
        batch_items(counts, step, batch, seed=0, sampling=sampling)
