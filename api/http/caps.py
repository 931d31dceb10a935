"""Per-tenant caps, so that one tenant cannot exhaust the service: jobs waiting, animate-queue jobs,
stored bytes.

- **Jobs** (checked by :func:`check_job_caps` in :func:`api.http.jobs.create_job`, through which every
  job-creating route goes): a tenant may have at most ``FITE_TENANT_MAX_QUEUED_JOBS`` jobs ``queued``
  (of every kind; training jobs over the tenant's training limit wait ``queued`` and count) and at most
  ``FITE_TENANT_MAX_ANIMATE_JOBS`` animate-queue jobs (animations, exports) ``queued`` or ``running``.
  One more answers 429 problem+json with the numbers and Retry-After, and nothing is stored or sent.
  The count runs with the tenant's row write-locked (:func:`api.core.auth.touch_tenant`, the lock the
  training limit's claims use) until the job's row commits, so two creations at the cap cannot both pass.
- **Stored bytes** (``FITE_TENANT_MAX_STORAGE_MB``, 0: no cap, the default): an upload (scans, pose
  sequences) whose normalised files would take what the tenant's rows reference over the cap answers
  413 before anything is put in the store. What counts: the sizes of the tenant's scans and artefacts
  (the stored blob of each; a blob shared by content with another tenant counts for each tenant whose
  rows reference it). Job outputs (artefacts, animation frames) are never refused mid-job: they count
  towards the next upload's check. Pose sequences and animation frames have no size column yet and are
  not in the count (a pose upload is checked with its own size). The storage check takes no lock:
  concurrent uploads of one tenant can pass the cap by at most their own sizes.
"""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from api.core.auth import touch_tenant
from api.core.db.models import Artefact, Job, JobKind, JobState, Outfit, Scan, Subject, Tenant
from api.core.queue import ANIMATE_QUEUE
from api.core.settings import MB, Settings
from api.http.errors import ApiError

RETRY_AFTER_S = 30  # a queued or animate job of a tenant usually ends (or starts) within this
ANIMATE_KINDS = tuple(k.value for k in JobKind if k.queue == ANIMATE_QUEUE)


def job_counts(session: Session, tenant_id: str) -> tuple[int, int]:
    """The tenant's jobs ``queued`` (every kind) and its animate-queue jobs ``queued`` or ``running``."""
    queued = session.scalar(select(func.count()).where(Job.tenant_id == tenant_id, Job.state == JobState.QUEUED.value))
    animate = session.scalar(
        select(func.count()).where(
            Job.tenant_id == tenant_id,
            Job.kind.in_(ANIMATE_KINDS),
            Job.state.in_([JobState.QUEUED.value, JobState.RUNNING.value]),
        )
    )
    return int(queued or 0), int(animate or 0)


OWN_CAP = "tenant"  # the ``setting`` member of a refusal by the tenant's own cap (fite tenants set-caps)


def _cap(own: float | None, default: float, setting: str) -> tuple[float, str]:
    """(the cap, what sets it): the tenant's own value, else the settings' ``setting``."""
    return (own, OWN_CAP) if own is not None else (default, setting)


def _named(source: str, setting: str, option: str) -> str:
    return f"the tenant's own cap: fite tenants set-caps {option}" if source == OWN_CAP else setting


def check_job_caps(session: Session, tenant: Tenant, kind: JobKind, settings: Settings, *, lock: bool = True) -> None:
    """429 when one more job of ``kind`` would take the tenant over a job cap. With ``lock`` the tenant's
    row stays write-locked until the session's transaction ends (commit the job's row in it)."""
    if lock:
        touch_tenant(session, tenant.id)
    queued, animate = job_counts(session, tenant.id)
    retry = {"Retry-After": str(RETRY_AFTER_S)}
    cap_q, source = _cap(tenant.max_queued_jobs, settings.tenant_max_queued_jobs, "FITE_TENANT_MAX_QUEUED_JOBS")
    if queued >= cap_q:
        cap = int(cap_q)
        raise ApiError(
            429,
            f"tenant {tenant.name} has {queued} jobs queued, the cap is {cap} "
            f"({_named(source, 'FITE_TENANT_MAX_QUEUED_JOBS', '--max-queued-jobs')})",
            f"a new job once fewer than {cap} of the tenant's jobs are queued (or one is cancelled); retry after "
            f"{RETRY_AFTER_S} s",
            extra={"queued": queued, "cap": cap, "setting": source},
            headers=retry,
        )
    cap_a, source = _cap(tenant.max_animate_jobs, settings.tenant_max_animate_jobs, "FITE_TENANT_MAX_ANIMATE_JOBS")
    if kind.queue == ANIMATE_QUEUE and animate >= cap_a:
        cap = int(cap_a)
        raise ApiError(
            429,
            f"tenant {tenant.name} has {animate} animate-queue jobs (animations, exports) queued or running, the cap "
            f"is {cap} ({_named(source, 'FITE_TENANT_MAX_ANIMATE_JOBS', '--max-animate-jobs')})",
            f"a new animation or export once fewer than {cap} of the tenant's are queued or running; retry after "
            f"{RETRY_AFTER_S} s",
            extra={"animate_jobs": animate, "cap": cap, "setting": source},
            headers=retry,
        )


def storage_used(session: Session, tenant_id: str) -> int:
    """Bytes the tenant's rows reference: its scans' and artefacts' sizes (a blob shared by content with
    another tenant counts for each)."""
    scans = session.scalar(
        select(func.coalesce(func.sum(Scan.size), 0))
        .join(Outfit, Scan.outfit_id == Outfit.id)
        .join(Subject, Outfit.subject_id == Subject.id)
        .where(Subject.tenant_id == tenant_id)
    )
    artefacts = session.scalar(select(func.coalesce(func.sum(Artefact.size), 0)).where(Artefact.tenant_id == tenant_id))
    return int(scans or 0) + int(artefacts or 0)


def check_storage(session: Session, tenant: Tenant, adding: int, settings: Settings) -> None:
    """413 when storing ``adding`` more bytes would take the tenant over FITE_TENANT_MAX_STORAGE_MB."""
    cap_mb, source = _cap(tenant.max_storage_mb, settings.tenant_max_storage_mb, "FITE_TENANT_MAX_STORAGE_MB")
    if not cap_mb:
        return
    cap = int(cap_mb * MB)
    used = storage_used(session, tenant.id)
    if used + adding > cap:
        raise ApiError(
            413,
            f"tenant {tenant.name} stores {used} bytes; this upload's {adding} bytes would take it over the cap of "
            f"{cap} bytes ("
            + (
                f"FITE_TENANT_MAX_STORAGE_MB={cap_mb:g}"
                if source != OWN_CAP
                else f"its own {cap_mb:g} MiB: fite tenants set-caps --max-storage-mb"
            )
            + ")",
            f"an upload of at most {max(0, cap - used)} bytes, or delete scans, avatars or animations first",
            extra={
                "used_bytes": used,
                "upload_bytes": adding,
                "cap_bytes": cap,
                "setting": source,
            },
        )


__all__ = ["ANIMATE_KINDS", "OWN_CAP", "RETRY_AFTER_S", "check_job_caps", "check_storage", "job_counts", "storage_used"]
