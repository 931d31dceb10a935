"""Admission of posing requests (api/core/pose_slots.py) on a real Redis: room is live workers x slots,
beats and tickets expire, a pose worker's beat thread joins and leaves the set."""

from __future__ import annotations

import threading

import pytest
import redis

from api.core.pose_slots import INFLIGHT_KEY, WORKERS_KEY, PoseBeat, PoseSlots
from api.core.services import redis_client

NOW = 1_000_000.0


@pytest.fixture
def slots(redis_url: str):
    client = redis_client(redis_url, 2.0)
    yield PoseSlots(client, slots_per_worker=2, worker_ttl_s=15)
    client.close()


def test_room_is_live_workers_times_slots(slots: PoseSlots) -> None:
    refused = slots.acquire(10, now=NOW)
    assert (refused.admitted, refused.workers, refused.room) == (False, 0, 0)
    slots.beat("a", now=NOW)
    slots.beat("b", now=NOW - 5)
    got = [slots.acquire(10, now=NOW) for _ in range(5)]
    assert [a.admitted for a in got] == [True, True, True, True, False]
    assert (got[-1].workers, got[-1].inflight, got[-1].room) == (2, 4, 4)
    slots.release(got[0].ticket)
    assert slots.acquire(10, now=NOW).admitted
    assert slots.client.zcard(INFLIGHT_KEY) == 4


def test_beats_and_tickets_expire(slots: PoseSlots) -> None:
    slots.beat("a", now=NOW)
    first, second = slots.acquire(10, now=NOW), slots.acquire(30, now=NOW)
    assert first.admitted and second.admitted and not slots.acquire(10, now=NOW).admitted
    later = slots.acquire(10, now=NOW + 11)  # the first request's wait ended: an API process killed meanwhile
    assert later.admitted and later.inflight == 2
    assert slots.live_workers(now=NOW + 14) == 1
    gone = slots.acquire(10, now=NOW + 16)  # the worker's beat is older than the ttl
    assert (gone.admitted, gone.workers) == (False, 0)
    assert slots.client.zcard(WORKERS_KEY) == 0


def test_concurrent_requests_never_take_more_than_the_room(slots: PoseSlots) -> None:
    slots.beat("a", now=NOW)
    results: list[bool] = []
    barrier = threading.Barrier(8)

    def ask() -> None:
        barrier.wait()
        results.append(slots.acquire(10, now=NOW).admitted)

    threads = [threading.Thread(target=ask) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results) == [False] * 6 + [True] * 2


def test_a_pose_workers_beat_joins_and_leaves(slots: PoseSlots) -> None:
    beat = PoseBeat(lambda: slots, "pose1@host").start()
    try:
        for _ in range(100):  # the thread's first beat (no timing asserted: it is awaited)
            if slots.live_workers():
                break
            threading.Event().wait(0.05)
        assert slots.live_workers() == 1
    finally:
        beat.stop()
    assert slots.live_workers() == 0


def test_an_unreachable_redis_raises_on_acquire_and_is_logged_on_release(caplog) -> None:
    down = PoseSlots(redis_client("redis://127.0.0.1:1/0", 0.2), 2, 15)
    with pytest.raises(redis.RedisError):
        down.acquire(10)
    down.release("t")
    assert "could not release posing slot t" in caplog.text
