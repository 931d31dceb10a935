"""The worker process: api's Celery app with the tasks registered.

Run: ``celery -A worker.main worker -Q train --pool solo`` (and others with ``-Q animate`` and ``-Q pose``).
A worker that serves the ``pose`` queue beats in Redis while it runs, so that the API admits
posing requests only while such a worker has room (api/core/pose_slots.py).
Each task takes a job id, loads its inputs, and runs fite_core through :func:`worker.runner.run_job`.
"""

from __future__ import annotations

import logging
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

from celery.signals import worker_process_init, worker_ready, worker_shutdown  # noqa: E402

from api.core.db.models import JobKind  # noqa: E402  # noqa: E402
from api.core.logcontext import WORKER_FORMAT  # noqa: E402  # noqa: E402
from api.core.pose_slots import PoseBeat  # noqa: E402
from api.core.queue import POSE_QUEUE, POSE_TASK, make_celery  # noqa: E402  # noqa: E402
from api.core.reaper import Reaper, start_reaper  # noqa: E402  # noqa: E402
from api.core.services import Services  # noqa: E402  # noqa: E402
from api.core.settings import SettingsError, get_settings  # noqa: E402  # noqa: E402
from api.core.webhooks import warn_default_secret  # noqa: E402  # noqa: E402
from worker.runner import run_job  # noqa: E402
from worker.tasks.animation import AvatarCache, pose_points, run_animation  # noqa: E402
from worker.tasks.avatar import run_avatar, run_fit_scan  # noqa: E402
from worker.tasks.export import run_export  # noqa: E402
from worker.tasks.register import run_register  # noqa: E402
from worker.tasks.template import run_template  # noqa: E402

log = logging.getLogger(__name__)

try:
    settings = get_settings()
    app = make_celery(settings)
    app.conf.worker_log_format = WORKER_FORMAT  # every line names its job ([job -] outside jobs)
except SettingsError as _err:
    raise SystemExit(f"fite worker: {_err}") from None
_services: Services | None = None
_reaper: Reaper | None = None
_pose_beat: PoseBeat | None = None
_pose_cache = AvatarCache(settings.pose_cache_size)

BODIES = {
    JobKind.TEMPLATE: run_template,
    JobKind.AVATAR: run_avatar,
    JobKind.FIT_SCAN: run_fit_scan,
    JobKind.ANIMATION: run_animation,
    JobKind.EXPORT: run_export,
    JobKind.REGISTER: run_register,
}


def services() -> Services:
    global _services
    if _services is None:
        _services = Services.from_settings(settings)
    return _services


def _set_threads() -> None:
    if settings.torch_threads:
        import torch

        torch.set_num_threads(settings.torch_threads)


worker_process_init.connect(lambda **_: _set_threads(), weak=False)


def consumed_queues(consumer: object) -> set[str]:
    """The queues a starting worker takes tasks from (its ``-Q``)."""
    celery_app = getattr(consumer, "app", app)
    return set(celery_app.amqp.queues.consume_from)


@worker_ready.connect
def _ready(sender: object = None, **_: object) -> None:
    global _reaper, _pose_beat
    _set_threads()
    queues = consumed_queues(sender)
    log.info("worker ready on %s (data dir %s)", ", ".join(sorted(queues)), settings.data_dir)
    warn_default_secret(settings)  # the worker signs the webhooks
    _reaper = start_reaper(services(), "worker")  # recovery runs wherever the service runs (api/core/reaper.py)
    if POSE_QUEUE in queues:
        name = str(getattr(sender, "hostname", None) or f"pose-{os.getpid()}")
        _pose_beat = PoseBeat(lambda: services().pose_slots, name).start()


@worker_shutdown.connect
def _shutdown(**_: object) -> None:
    if _pose_beat is not None:
        _pose_beat.stop()
    if _reaper is not None:
        _reaper.stop()


def _register(kind: JobKind) -> None:
    body = BODIES[kind]

    @app.task(name=kind.task_name, acks_late=True, reject_on_worker_lost=True, ignore_result=True)
    def _task(job_id: str) -> None:
        run_job(services(), job_id, body)


for _kind in BODIES:
    _register(_kind)


@app.task(name=POSE_TASK, acks_late=False)
def pose_task(key: str, sha: str, outfit: str, poses: list, transl: list | None, encoding: str) -> dict:
    return pose_points(
        _pose_cache, services().store, key, sha, outfit, poses, transl, encoding, settings.animate_torch_threads
    )
