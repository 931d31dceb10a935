"""Hardening tests: the shared service fixtures (tests/service_fixtures.py: a migrated database per
test, this suite's Redis db) and one live service for the whole session (tests/hardening/live.py),
shared by the modules of the xdist group ``live.LIVE_GROUP`` (one worker builds it, once)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from api.serve import embedded_redis
from tests.hardening.live import Live, seed, seed_doomed, start_live, stop_workers
from tests.service_fixtures import (  # noqa: F401
    _fresh_db,
    db_url,
    make_services,
    redis_url,
    synth_root,
)


@pytest.fixture(scope="session")
def trained_live(tmp_path_factory: pytest.TempPathFactory, synth_root: Path) -> Iterator[Live]:  # noqa: F811
    """The live service on PostgreSQL with resources of every kind (a trained baseline avatar and its
    animation included). Its training worker is stopped once they are made, so the training jobs
    created later stay queued; its animation worker runs under a one-second job time limit, so it
    sheds the animation jobs it is sent, and a pose worker answers posing requests. Its Redis is an embedded one of
    its own (as `fite serve` runs it), so that no other test's flush reaches it while it lives."""
    tmp = tmp_path_factory.mktemp("live")
    dbs = _fresh_db("postgresql", tmp)
    db_url = next(dbs)  # noqa: F811
    redis_server, redis_url = embedded_redis(tmp / "redis")  # noqa: F811
    try:
        live = start_live(tmp / "data", db_url, redis_url, workers=("train", "animate"))
    except BaseException:
        redis_server.shutdown()
        next(dbs, None)
        raise
    try:
        seed(live, synth_root, trained=True)
        stop_workers(live)
        live.stack.env_extra["FITE_TIME_LIMIT_ANIMATION_S"] = "1"
        live.stack.start_worker("animate")
        live.stack.start_worker("pose")
        seed_doomed(live, synth_root)
        yield live
    finally:
        live.stack.stop()
        redis_server.shutdown()
        next(dbs, None)
