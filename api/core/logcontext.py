"""Who a log line is about: the job a worker runs and the request the API answers.

Two context variables, set by :func:`worker.runner.run_job` (``job_id``) and by the API's request
middleware (``request_id``, :mod:`api.http.metrics`), and a log-record factory (:func:`install`) that
copies them onto every :class:`logging.LogRecord` as ``record.job_id`` and ``record.request_id``
(``-`` when unset), whichever logger or thread-free code path emitted the line, so any format
string may name them. Context variables follow asyncio tasks and are copied into the threads
Starlette runs sync routes in; a thread started by hand (the job reporter's) starts empty.
"""

from __future__ import annotations

import contextvars
import logging
from collections.abc import Iterator
from contextlib import contextmanager

job_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar("fite_job_id", default=None)
request_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar("fite_request_id", default=None)

WORKER_FORMAT = "[%(asctime)s: %(levelname)s/%(processName)s] [job %(job_id)s] %(name)s: %(message)s"
API_FORMAT = "%(asctime)s %(levelname)s [req %(request_id)s] %(name)s: %(message)s"

_installed = False


def install() -> None:
    """Wrap the log-record factory once per process so every record carries ``job_id`` and ``request_id``."""
    global _installed
    if _installed:
        return
    previous = logging.getLogRecordFactory()

    def factory(*args: object, **kwargs: object) -> logging.LogRecord:
        record = previous(*args, **kwargs)
        record.job_id = job_id_var.get() or "-"
        record.request_id = request_id_var.get() or "-"
        return record

    logging.setLogRecordFactory(factory)
    _installed = True


class ContextFilter(logging.Filter):
    """Fills ``job_id`` and ``request_id`` on records made before :func:`install` (or by hand)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if not hasattr(record, "job_id"):
            record.job_id = job_id_var.get() or "-"
        if not hasattr(record, "request_id"):
            record.request_id = request_id_var.get() or "-"
        return True


@contextmanager
def job_context(job_id: str) -> Iterator[None]:
    """Log lines emitted inside the block (in this thread / task) carry ``job_id``."""
    install()
    token = job_id_var.set(job_id)
    try:
        yield
    finally:
        job_id_var.reset(token)


def configure_api_logging(level: int = logging.INFO) -> None:
    """A stderr handler for the ``api`` loggers whose lines name the request (uvicorn configures only its own)."""
    install()
    logger = logging.getLogger("api")
    if not any(getattr(h, "_fite", False) for h in logger.handlers):
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter(API_FORMAT))
        handler._fite = True  # type: ignore[attr-defined]
        logger.addHandler(handler)
        logger.setLevel(level)
        logger.propagate = False


install()
