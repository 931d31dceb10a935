"""The Celery app shared by the API (which sends tasks by name) and the workers (which run them).

Three queues: ``train`` (stage one, stage two, fit-scan), ``animate`` (animation jobs) and ``pose``
(posing on demand: short tasks with a deadline, served by workers of their own), so an animation
never waits behind a training run and a posing request never waits behind an animation. The API
admits posing requests only while the pose workers have room (api/core/pose_slots.py). Tasks are acknowledged late and
rejected when their worker dies, so Redis delivers them again (after the visibility timeout)
and the job resumes from its last checkpoint. The API's broker timeouts are short: with Redis
down, job creation answers 503 in about a second instead of blocking.
"""

from __future__ import annotations

from functools import lru_cache

from celery import Celery
from kombu import Queue

from api.core.settings import Settings, get_settings

TRAIN_QUEUE = "train"
ANIMATE_QUEUE = "animate"
POSE_QUEUE = "pose"
QUEUES = (TRAIN_QUEUE, ANIMATE_QUEUE, POSE_QUEUE)
POSE_TASK = "fite.pose"


def make_celery(settings: Settings) -> Celery:
    url = settings.require_redis()
    app = Celery("fite", broker=url, backend=url, set_as_current=False)
    timeout = settings.broker_timeout_s
    transport = {
        "visibility_timeout": settings.redelivery_after_s,
        "socket_connect_timeout": timeout,
        "socket_timeout": max(timeout, 5.0),
        "max_retries": 0,
    }
    app.conf.update(
        task_queues=[Queue(name) for name in QUEUES],
        task_default_queue=TRAIN_QUEUE,
        # no task_routes: every send names its queue (JobKind.queue for the jobs; posing: POSE_QUEUE)
        task_serializer="json",
        result_serializer="json",
        accept_content=["json"],
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_track_started=False,  # the job row, not Celery's state, says what runs
        worker_prefetch_multiplier=1,
        broker_transport_options=transport,
        result_backend_transport_options=transport,
        redis_socket_connect_timeout=timeout,
        redis_socket_timeout=max(timeout, 5.0),
        redis_retry_on_timeout=False,
        broker_connection_retry_on_startup=True,
        broker_connection_timeout=timeout,
        task_publish_retry=False,
        result_expires=3600,
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
    )
    return app


@lru_cache(maxsize=1)
def get_celery() -> Celery:
    return make_celery(get_settings())
