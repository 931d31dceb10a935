"""Prometheus metrics of the service (``GET /metrics``, the text exposition format).

Two sources:

- **Requests** (this API's processes): ``fite_http_request_duration_seconds``, a histogram labelled
  by ``method``, ``route`` (the route's *template*, e.g. ``/v1/jobs/{job_id}``, never the raw
  path, so the series stay few: an unmatched path is ``<unmatched>``) and ``status``. The time
  runs from the request's arrival to its last byte. Recorded by :class:`RequestMiddleware`, which
  also gives each request an id (the ``X-Request-ID`` header when the client sent a sane one, else
  a random one), returned in ``X-Request-ID`` and carried by the request's log lines.
- **Service state**, read when scraped, so that every API process answers the same whatever
  worker or machine did the work (the figures from the job rows at most once per
  ``FITE_METRICS_CACHE_S``, 15 s, per process: :class:`FiguresCache`; a flood of scrapes, which
  need no key, costs one read of every tenant's rows per interval): ``fite_queue_depth{queue}``
  (Redis ``LLEN`` of each Celery queue: tasks waiting, not those a worker holds),
  ``fite_jobs{kind,state}`` (job rows by state, zeros included),
  ``fite_job_duration_seconds{kind,state}`` (start to finish of terminal jobs) and
  ``fite_job_queue_wait_seconds{kind}`` (creation to start), both histograms built from the job
  rows, ``fite_dependency_up{dependency}`` (0 when the broker or database could not be read), and the job
  reaper's figures, counted in Redis by whichever process reaped (api/core/reaper.py):
  ``fite_jobs_reaped_total{kind,reason}`` (``lease``: sent again after its worker went silent, ``lost``:
  a queued job's task was gone, ``abandoned``: failed after its worker died the last allowed time) and
  ``fite_reaper_last_scan_timestamp_seconds`` (alert when it stops moving).

Several API processes (``fite serve`` runs two uvicorn workers): prometheus-client's multiprocess
mode. When ``PROMETHEUS_MULTIPROC_DIR`` is set (``fite serve`` sets it to ``DATA_DIR/metrics``,
emptied at each start: api/serve.py), every process writes its request histogram to memory-mapped files in that
folder and a scrape, answered by any one process, sums the files of all of them. Without it (one
process: tests, ``uvicorn`` by hand) the histogram lives in the process. The variable must be set
before the process imports prometheus_client, and the folder must be shared only by the processes
of one API instance.
"""

from __future__ import annotations

import logging
import math
import os
import re
import secrets
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from prometheus_client import CONTENT_TYPE_PLAIN_0_0_4, CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from sqlalchemy import case, func, select
from sqlalchemy.orm import Session
from starlette.datastructures import MutableHeaders
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api.core.db.models import Job, JobKind, JobState
from api.core.logcontext import request_id_var

if TYPE_CHECKING:
    from api.core.services import Services

log = logging.getLogger(__name__)

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"
REQUEST_BUCKETS = (0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
JOB_BUCKETS = (1.0, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0, 7200.0, 14400.0, 28800.0)
METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
UNMATCHED = "<unmatched>"
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,64}$")


def multiprocess_dir() -> Path | None:
    value = os.environ.get(MULTIPROC_ENV)
    return Path(value) if value else None


_mp_dir = multiprocess_dir()
if _mp_dir is not None:
    _mp_dir.mkdir(parents=True, exist_ok=True)

_PROCESS_REGISTRY = CollectorRegistry(auto_describe=True)
REQUEST_SECONDS = Histogram(
    "fite_http_request_duration_seconds",
    "Time from a request's arrival to its response's last byte, by method, route template and status.",
    ["method", "route", "status"],
    buckets=REQUEST_BUCKETS,
    registry=None if _mp_dir is not None else _PROCESS_REGISTRY,
)


# ---- requests ----------------------------------------------------------------------------------


def route_template(scope: Scope) -> str:
    """The template of the route that answered (or would answer) the request: ``/v1/jobs/{job_id}``."""
    route = scope.get("route")
    path = getattr(route, "path", None)
    if isinstance(path, str):
        return path
    app = scope.get("app")  # answered before routing (e.g. a 401 or 429 from a middleware): match it here
    for candidate in getattr(getattr(app, "router", None), "routes", ()):
        try:
            match, _ = candidate.matches(scope)
        except Exception:  # a route that cannot match this scope
            continue
        if match is Match.FULL and isinstance(getattr(candidate, "path", None), str):
            return candidate.path
    return UNMATCHED


def request_id_of(scope: Scope) -> str:
    for name, value in scope.get("headers", ()):
        if name == b"x-request-id":
            text = value.decode("latin-1").strip()
            if _REQUEST_ID.match(text):
                return text
            break
    return secrets.token_hex(8)


class RequestMiddleware:
    """Pure ASGI middleware: request id (context variable + ``X-Request-ID``) and the latency histogram."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = request_id_of(scope)
        token = request_id_var.set(rid)
        status = 500  # what the client gets when the app fails before answering

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                MutableHeaders(scope=message)["X-Request-ID"] = rid
            await send(message)

        start = time.perf_counter()
        try:
            await self.app(scope, receive, send_with_id)
        finally:
            method = scope.get("method", "GET")
            REQUEST_SECONDS.labels(
                method if method in METHODS else "other", route_template(scope), str(status)
            ).observe(time.perf_counter() - start)
            request_id_var.reset(token)


# ---- service state -----------------------------------------------------------------------------


@dataclass(frozen=True)
class HistogramData:
    """One histogram series: cumulative counts per upper bound of :data:`JOB_BUCKETS`, count and sum."""

    buckets: tuple[int, ...]
    count: int
    total: float


Histograms = dict[tuple[str, ...], HistogramData]

TERMINAL_STATES = tuple(st.value for st in JobState if st.is_terminal())


def _aware(dt: datetime | None) -> datetime | None:
    return dt if dt is None or dt.tzinfo else dt.replace(tzinfo=UTC)


def _from_values(samples: dict[tuple[str, ...], list[float]]) -> Histograms:
    return {
        key: HistogramData(tuple(sum(1 for v in values if v <= b) for b in JOB_BUCKETS), len(values), sum(values))
        for key, values in samples.items()
    }


def job_histograms_reference(session: Session) -> tuple[Histograms, Histograms]:
    """(run time by kind and state of terminal jobs, queue wait by kind), from every job row in Python:
    the clear version of :func:`job_histograms` (a test compares the two)."""
    rows = session.execute(
        select(Job.kind, Job.state, Job.created_at, Job.started_at, Job.finished_at).where(Job.started_at.is_not(None))
    ).all()
    durations: dict[tuple[str, ...], list[float]] = {}
    waits: dict[tuple[str, ...], list[float]] = {}
    for kind, state, created, started, finished in rows:
        created, started, finished = _aware(created), _aware(started), _aware(finished)
        if created is not None and started is not None:
            waits.setdefault((kind,), []).append(max((started - created).total_seconds(), 0.0))
        if finished is not None and started is not None and state in TERMINAL_STATES:
            durations.setdefault((kind, state), []).append(max((finished - started).total_seconds(), 0.0))
    return _from_values(durations), _from_values(waits)


def _seconds(dialect: str, later: Any, earlier: Any) -> Any:
    """SQL for ``later - earlier`` in seconds, at least 0 (SQLite: to the millisecond, as julianday() keeps it)."""
    if dialect == "sqlite":
        diff = (func.julianday(later) - func.julianday(earlier)) * 86400.0
    else:
        diff = func.extract("epoch", later - earlier)
    return case((diff < 0, 0.0), else_=diff)


def _aggregate(session: Session, groups: list[Any], seconds: Any, where: Any) -> Histograms:
    # the seconds once per row (a materialized CTE: SQLite would re-parse both dates in every bucket's CASE)
    rows = select(*[g.label(f"g{i}") for i, g in enumerate(groups)], seconds.label("s")).where(where)
    cte = rows.cte("job_seconds").prefix_with("MATERIALIZED")
    keys = [cte.c[f"g{i}"] for i in range(len(groups))]
    columns = [func.count(), func.coalesce(func.sum(cte.c.s), 0.0)]
    columns += [func.sum(case((cte.c.s <= b, 1), else_=0)) for b in JOB_BUCKETS]
    out: Histograms = {}
    for row in session.execute(select(*keys, *columns).group_by(*keys)).all():
        key, (count, total, *buckets) = tuple(row[: len(groups)]), row[len(groups) :]
        out[key] = HistogramData(tuple(int(b or 0) for b in buckets), int(count), float(total))
    return out


def job_histograms(session: Session) -> tuple[Histograms, Histograms]:
    """:func:`job_histograms_reference` computed by the database (one grouped query per histogram)."""
    dialect = session.get_bind().dialect.name
    durations = _aggregate(
        session,
        [Job.kind, Job.state],
        _seconds(dialect, Job.finished_at, Job.started_at),
        Job.started_at.is_not(None) & Job.finished_at.is_not(None) & Job.state.in_(TERMINAL_STATES),
    )
    waits = _aggregate(
        session, [Job.kind], _seconds(dialect, Job.started_at, Job.created_at), Job.started_at.is_not(None)
    )
    return durations, waits


def _histogram(name: str, doc: str, labels: list[str], series: Histograms) -> Metric:
    family = HistogramMetricFamily(name, doc, labels=labels)
    for key, h in sorted(series.items()):
        buckets = [(repr(b), c) for b, c in zip(JOB_BUCKETS, h.buckets, strict=True)] + [("+Inf", h.count)]
        family.add_metric(list(key), buckets, h.total)
    return family


def clock() -> float:
    """Monotonic seconds: the age of the cached job figures (tests replace it)."""
    return time.monotonic()


@dataclass(frozen=True)
class JobFigures:
    """What the job rows say: jobs by (kind, state), and the two histograms."""

    counts: dict[tuple[str, str], int]
    durations: Histograms
    waits: Histograms


def read_job_figures(services: Services) -> JobFigures:
    """The job figures from the database: three grouped queries over every tenant's job rows."""
    with services.db.session() as s:
        counts = s.execute(select(Job.kind, Job.state, func.count()).group_by(Job.kind, Job.state)).all()
        durations, waits = job_histograms(s)
    return JobFigures({(kind, state): int(n) for kind, state, n in counts}, durations, waits)


class FiguresCache:
    """The last :class:`JobFigures` of this process, read again once they are ``ttl_s`` old.

    A scrape that finds them older reads them while holding the cache's lock, so concurrent scrapes
    wait for that one read instead of each running the queries (a flood of scrapes costs one read per
    ``ttl_s``). A failed read is not kept (the next scrape tries again). ``ttl_s`` 0: read every time.
    """

    def __init__(self, ttl_s: float) -> None:
        self.ttl_s = ttl_s
        self._lock = threading.Lock()
        self._value: JobFigures | None = None
        self._expires = -math.inf

    def get(self, read: Callable[[], JobFigures]) -> JobFigures:
        with self._lock:
            if self._value is not None and clock() < self._expires:
                return self._value
            value = read()
            self._value, self._expires = value, clock() + self.ttl_s
            return value


class ServiceCollector(Collector):
    """Queue depths from Redis, read at each scrape, and job figures from the database, read at most
    once per ``FITE_METRICS_CACHE_S`` (``figures``; none given: at each scrape)."""

    def __init__(self, services: Services, figures: FiguresCache | None = None) -> None:
        self.services = services
        self.figures = figures if figures is not None else FiguresCache(0.0)

    def collect(self) -> Iterable[Metric]:
        up = GaugeMetricFamily(
            "fite_dependency_up", "1 when the scrape could read the dependency, else 0.", labels=["dependency"]
        )
        yield from self._queues(up)
        yield from self._jobs(up)
        yield up

    def _queues(self, up: GaugeMetricFamily) -> Iterator[Metric]:
        try:
            depths = self.services.queue_depths()
        except Exception as err:  # redis raises ConnectionError, TimeoutError, OSError, ...
            log.warning("metrics: queue depths unreadable: %s", err)
            up.add_metric(["broker"], 0)
            return
        up.add_metric(["broker"], 1)
        gauge = GaugeMetricFamily(
            "fite_queue_depth", "Tasks waiting in each Celery queue (Redis LLEN).", labels=["queue"]
        )
        for queue, depth in sorted(depths.items()):
            gauge.add_metric([queue], depth)
        yield gauge
        yield from self._reaper()

    def _reaper(self) -> Iterator[Metric]:
        from api.core.reaper import REASONS, reaper_stats

        try:
            counts, last = reaper_stats(self.services.redis)
        except Exception as err:  # the broker went away between two reads
            log.warning("metrics: reaper figures unreadable: %s", err)
            return
        reaped = CounterMetricFamily(
            "fite_jobs_reaped", "Jobs the reaper acted on, by kind and reason.", labels=["kind", "reason"]
        )
        for key in sorted({(k.value, r) for k in JobKind for r in REASONS} | set(counts)):
            reaped.add_metric(list(key), counts.get(key, 0))
        yield reaped
        if last is not None:
            yield GaugeMetricFamily(
                "fite_reaper_last_scan_timestamp_seconds", "Unix time of the reaper's last finished scan.", value=last
            )

    def _jobs(self, up: GaugeMetricFamily) -> Iterator[Metric]:
        try:
            figures = self.figures.get(lambda: read_job_figures(self.services))
        except Exception as err:  # the database is down or unreachable
            log.warning("metrics: job rows unreadable: %s", err)
            up.add_metric(["database"], 0)
            return
        up.add_metric(["database"], 1)
        by_state: dict[tuple[str, str], int] = {(k.value, st.value): 0 for k in JobKind for st in JobState}
        for (kind, state), n in figures.counts.items():
            by_state[(kind, state)] = by_state.get((kind, state), 0) + n
        gauge = GaugeMetricFamily("fite_jobs", "Jobs by kind and state (job rows).", labels=["kind", "state"])
        for (kind, state), n in sorted(by_state.items()):
            gauge.add_metric([kind, state], n)
        yield gauge
        yield _histogram(
            "fite_job_duration_seconds",
            "Run time (start to finish) of terminal jobs, by kind and final state.",
            ["kind", "state"],
            figures.durations,
        )
        yield _histogram(
            "fite_job_queue_wait_seconds", "Time from a job's creation to its start, by kind.", ["kind"], figures.waits
        )


def render(services: Services, figures: FiguresCache | None = None) -> tuple[bytes, str]:
    """The exposition of one scrape: request histograms (of every API process) and the service state
    (the job figures from ``figures``, this process's cache, when given)."""
    registry = CollectorRegistry(auto_describe=False)
    if _mp_dir is not None:
        from prometheus_client import multiprocess

        multiprocess.MultiProcessCollector(registry, path=str(_mp_dir))
    else:
        registry.register(REQUEST_SECONDS)
    registry.register(ServiceCollector(services, figures))
    return generate_latest(registry), CONTENT_TYPE_PLAIN_0_0_4


def install(app: Any) -> None:
    """Add the request middleware to a FastAPI app (outermost, so that it times every answer)."""
    app.add_middleware(RequestMiddleware)
