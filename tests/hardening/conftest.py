"""Hardening tests: the shared service fixtures (a fresh database per test on SQLite and PostgreSQL,
this suite's Redis db) and one live service for the whole session (tests/hardening/live.py)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.hardening.live import Live, seed, seed_doomed, start_live, stop_workers
from tests.service_fixtures import (  # noqa: F401
    TEST_E2E_REDIS_URL,
    _fresh_db,
    db_url,
    flushed_redis,
    make_services,
    redis_url,
    synth_root,
)


@pytest.fixture(scope="session")
def trained_live(tmp_path_factory: pytest.TempPathFactory, synth_root: Path) -> Iterator[Live]:  # noqa: F811
    """The live service on PostgreSQL with resources of every kind (a trained baseline avatar and its
    animation included). Its training worker is stopped once they are made, so the training jobs
    created later stay queued; its animation worker runs under a one-second job time limit, so it
    answers posing requests and sheds the animation jobs it is sent."""
    tmp = tmp_path_factory.mktemp("live")
    dbs = _fresh_db("postgresql", tmp)
    redis = flushed_redis(TEST_E2E_REDIS_URL)
    db_url, redis_url = next(dbs), next(redis)  # noqa: F811
    live = start_live(tmp / "data", db_url, redis_url, workers=("train", "animate"))
    try:
        seed(live, synth_root, trained=True)
        stop_workers(live)
        live.stack.env_extra["FITE_TIME_LIMIT_ANIMATION_S"] = "1"
        live.stack.start_worker("animate")
        seed_doomed(live, synth_root)
        yield live
    finally:
        live.stack.stop()
        for gen in (dbs, redis):
            next(gen, None)
