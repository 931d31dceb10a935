"""The worker process: api's Celery app with the tasks registered.

Run: ``celery -A worker.main worker -Q train --pool solo`` (and another with ``-Q animate``).
Each task takes a job id, loads its inputs, and runs fite_core through :func:`worker.runner.run_job`.
"""

from __future__ import annotations

import logging
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

from celery.signals import worker_process_init, worker_ready, worker_shutdown  # noqa: E402

from api.core.db.models import JobKind  # noqa: E402
from api.core.logcontext import WORKER_FORMAT  # noqa: E402
from api.core.queue import POSE_TASK, make_celery  # noqa: E402
from api.core.reaper import Reaper, start_reaper  # noqa: E402
from api.core.services import Services  # noqa: E402
from api.core.settings import SettingsError, get_settings  # noqa: E402
from api.core.webhooks import warn_default_secret  # noqa: E402
from worker.runner import run_job  # noqa: E402
from worker.tasks.animation import AvatarCache, pose_points, run_animation  # noqa: E402
from worker.tasks.avatar import run_avatar, run_fit_scan  # noqa: E402
from worker.tasks.export import run_export  # noqa: E402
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
_pose_cache = AvatarCache(settings.pose_cache_size)

BODIES = {
    JobKind.TEMPLATE: run_template,
    JobKind.AVATAR: run_avatar,
    JobKind.FIT_SCAN: run_fit_scan,
    JobKind.ANIMATION: run_animation,
    JobKind.EXPORT: run_export,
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


@worker_ready.connect
def _ready(**_: object) -> None:
    global _reaper
    _set_threads()
    log.info("worker ready (data dir %s)", settings.data_dir)
    warn_default_secret(settings)  # the worker signs the webhooks
    _reaper = start_reaper(services(), "worker")  # recovery runs wherever the service runs (api/core/reaper.py)


@worker_shutdown.connect
def _shutdown(**_: object) -> None:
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
