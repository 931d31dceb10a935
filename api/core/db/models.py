"""The service's tables. The job row is the source of truth of a job: it is committed before its
task is enqueued, and the worker writes its progress, state and outcome back to it.

Ids are short random strings with a prefix per kind (``sub_``, ``out_``, ``scn_``, ``job_``, ...).
"""

from __future__ import annotations

import enum
import secrets
from datetime import UTC, datetime
from typing import Any, ClassVar

from sqlalchemy import JSON, BigInteger, Boolean, DateTime, Float, ForeignKey, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from api.core.queue import ANIMATE_QUEUE, TRAIN_QUEUE


def utcnow() -> datetime:
    return datetime.now(UTC)


def new_id(prefix: str) -> str:
    return f"{prefix}_{secrets.token_hex(8)}"


class Base(DeclarativeBase):
    type_annotation_map = {datetime: DateTime(timezone=True), dict[str, Any]: JSON, list[Any]: JSON}


class JobState(enum.StrEnum):
    """Where a job is. ``succeeded``, ``failed`` and ``cancelled`` are terminal."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    def is_terminal(self) -> bool:
        return self in (JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED)


class ScanFit(enum.StrEnum):
    """Where a scan's fit (pose and translation) came from."""

    UPLOADED = "uploaded"  # sent with the scan
    REGISTERED = "registered"  # found by a registration job (residuals on the row)
    NONE = "none"  # none yet: a bare scan, stored until a registration job fits it


class JobKind(enum.StrEnum):
    """What a job computes; each kind is one Celery task and runs on one queue."""

    TEMPLATE = "template"  # stage one of an outfit (the subject's skinning field first when missing)
    AVATAR = "avatar"  # stage two over outfits of a subject
    FIT_SCAN = "fit_scan"  # a new scan becomes a new outfit of an avatar
    ANIMATION = "animation"  # an outfit of an avatar in a pose sequence
    EXPORT = "export"  # an animation as a mesh file (glb, PLY mesh zip, Poisson PLY zip)
    REGISTER = "register"  # fits (and the shape) of a subject's scans uploaded without fits

    @property
    def queue(self) -> str:
        return ANIMATE_QUEUE if self in (JobKind.ANIMATION, JobKind.EXPORT) else TRAIN_QUEUE

    @property
    def task_name(self) -> str:
        return f"fite.{self.value}"


LOCAL_TENANT = "local"  # the tenant of open mode and of the rows made before tenants existed (migration 0002)


class Tenant(Base):
    """Who owns resources: every subject (and what hangs off it), job and artefact belongs to one.

    ``webhook_secret`` signs this tenant's webhooks (``None``: the settings' FITE_WEBHOOK_SECRET, as
    for the ``local`` tenant of open mode); ``max_training_jobs`` overrides the default limit of
    concurrently running train-queue jobs (FITE_TENANT_MAX_TRAINING_JOBS); ``max_queued_jobs``,
    ``max_animate_jobs`` and ``max_storage_mb`` override the caps of api/http/caps.py
    (FITE_TENANT_MAX_QUEUED_JOBS, _ANIMATE_JOBS, _STORAGE_MB; ``None``: the settings').
    """

    __tablename__ = "tenants"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: new_id("ten"))
    name: Mapped[str] = mapped_column(String(100), unique=True)
    max_training_jobs: Mapped[int | None] = mapped_column(Integer, nullable=True)
    max_queued_jobs: Mapped[int | None] = mapped_column(Integer, nullable=True)
    max_animate_jobs: Mapped[int | None] = mapped_column(Integer, nullable=True)
    max_storage_mb: Mapped[float | None] = mapped_column(Float, nullable=True)
    webhook_secret: Mapped[str | None] = mapped_column(String(200), nullable=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class ApiKey(Base):
    """An API key of a tenant. Only the SHA-256 of the key is stored (keys are 32 random bytes, so a
    plain hash is enough); ``id`` is the key's public part, used to find it and to list or revoke it."""

    __tablename__ = "api_keys"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(100), default="")
    key_sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(nullable=True)


class AuthState(Base):
    """One row (``id`` :attr:`ROW_ID`): ``generation``, which the database's triggers (migration 0003)
    move whenever an API key is updated or deleted, a tenant deleted or its row changed; the per-process
    key cache (api/core/authcache.py) trusts an entry only while it stays put."""

    __tablename__ = "auth_state"
    ROW_ID: ClassVar[int] = 1

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    generation: Mapped[int] = mapped_column(BigInteger, default=0)


class Subject(Base):
    __tablename__ = "subjects"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: new_id("sub"))
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(200))
    body: Mapped[str] = mapped_column(String(100))
    betas: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    body_fingerprint: Mapped[str] = mapped_column(String(32))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    outfits: Mapped[list[Outfit]] = relationship(back_populates="subject", cascade="all, delete-orphan")


class Outfit(Base):
    __tablename__ = "outfits"
    __table_args__ = (UniqueConstraint("subject_id", "name", name="uq_outfit_name"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: new_id("out"))
    subject_id: Mapped[str] = mapped_column(ForeignKey("subjects.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(100))
    template_id: Mapped[str | None] = mapped_column(ForeignKey("artefacts.id", ondelete="SET NULL"), nullable=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    subject: Mapped[Subject] = relationship(back_populates="outfits")
    scans: Mapped[list[Scan]] = relationship(back_populates="outfit", cascade="all, delete-orphan")


class Scan(Base):
    """An uploaded scan, stored normalised (a FITE scan npz) and content-addressed.

    ``validated_sha256`` and ``validated_body``: the digest of the stored file as the upload validated it
    (fite_core's scan checks) and the fingerprint of the body its fit was checked against; a job reads
    such a file after checking only its digest. Rows from before migration 0003 have neither: the
    worker validates their file once and records both.

    ``fit`` (:class:`ScanFit`): a scan uploaded without a fit (``none``) is stored as a bare scan npz
    (fite_core.data.bare_scan: points and normals, the closed mesh when it has one) until a registration
    job replaces its file by the FITE scan npz with the fit it found (``registered``, the figures in
    ``fit_residuals``); ``validated_sha256`` is then the new file's.
    """

    __tablename__ = "scans"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: new_id("scn"))
    outfit_id: Mapped[str] = mapped_column(ForeignKey("outfits.id", ondelete="CASCADE"), index=True)
    split: Mapped[str] = mapped_column(String(8), default="train")
    key: Mapped[str] = mapped_column(String(300))  # content-addressed FITE scan npz in the store
    sha256: Mapped[str] = mapped_column(String(64))
    size: Mapped[int] = mapped_column(BigInteger)
    filename: Mapped[str] = mapped_column(String(300))
    summary: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    validated_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    validated_body: Mapped[str | None] = mapped_column(String(64), nullable=True)
    fit: Mapped[str] = mapped_column(String(16), default=ScanFit.UPLOADED.value, server_default=ScanFit.UPLOADED.value)
    fit_residuals: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    outfit: Mapped[Outfit] = relationship(back_populates="scans")


class Blob(Base):
    """A content-addressed file in the store (a scan, an uploaded pose sequence) and how many rows (scans,
    animations; of any tenant) refer to it.

    Counted in the transaction that inserts or deletes those rows (api/core/blobs.py): an upload takes
    its reference before it writes the file, and a file goes only after a delete committed its count
    to 0, so a file another tenant is uploading is never deleted under it.
    """

    __tablename__ = "blobs"

    key: Mapped[str] = mapped_column(String(300), primary_key=True)
    refs: Mapped[int] = mapped_column(Integer, default=0)


class Artefact(Base):
    """A file the service made (or derived from an upload), kept in the artefact store.

    ``cache_key`` identifies derived artefacts that are computed once per tenant (a skinning field
    per shaped body and resolution); rows are never shared across tenants (the stored blob may be).
    """

    __tablename__ = "artefacts"
    __table_args__ = (UniqueConstraint("tenant_id", "cache_key", name="uq_artefacts_tenant_cache_key"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: new_id("art"))
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(32))  # body | skinning | template | avatar
    owner_kind: Mapped[str] = mapped_column(String(16))  # subject | outfit | avatar
    owner_id: Mapped[str] = mapped_column(String(32), index=True)
    key: Mapped[str] = mapped_column(String(300))
    filename: Mapped[str] = mapped_column(String(200))
    media_type: Mapped[str] = mapped_column(String(100), default="application/octet-stream")
    size: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    cache_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    job_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    meta: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Avatar(Base):
    __tablename__ = "avatars"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: new_id("ava"))
    subject_id: Mapped[str] = mapped_column(ForeignKey("subjects.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(200))
    outfit_ids: Mapped[list[Any]] = mapped_column(JSON, default=list)
    baseline: Mapped[str | None] = mapped_column(String(16), nullable=True)
    artefact_id: Mapped[str | None] = mapped_column(ForeignKey("artefacts.id", ondelete="SET NULL"), nullable=True)
    outfit_names: Mapped[list[Any]] = mapped_column(JSON, default=list)  # outfits the artefact holds
    job_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Animation(Base):
    __tablename__ = "animations"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: new_id("ani"))
    avatar_id: Mapped[str] = mapped_column(ForeignKey("avatars.id", ondelete="CASCADE"), index=True)
    outfit: Mapped[str] = mapped_column(String(100))
    method: Mapped[str] = mapped_column(String(16), default="fite")
    motion: Mapped[str] = mapped_column(String(300))  # 'dance' or the uploaded file's name
    poses_key: Mapped[str | None] = mapped_column(String(300), nullable=True)  # uploaded sequence in the store
    frames: Mapped[int | None] = mapped_column(Integer, nullable=True)
    points: Mapped[int | None] = mapped_column(Integer, nullable=True)
    fps: Mapped[float | None] = mapped_column(Float, nullable=True)
    prefix: Mapped[str | None] = mapped_column(String(300), nullable=True)  # frames in the store
    frame_sha256: Mapped[list[Any]] = mapped_column(JSON, default=list)
    job_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Job(Base):
    __tablename__ = "jobs"
    __table_args__ = (UniqueConstraint("tenant_id", "idempotency_key", name="uq_jobs_tenant_idempotency_key"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: new_id("job"))
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(16))
    state: Mapped[str] = mapped_column(String(16), default=JobState.QUEUED.value, index=True)
    subject_id: Mapped[str | None] = mapped_column(String(32), nullable=True, index=True)
    target_id: Mapped[str] = mapped_column(String(32), index=True)  # outfit, avatar or animation
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(nullable=True)
    stage: Mapped[str | None] = mapped_column(String(100), nullable=True)
    step: Mapped[int | None] = mapped_column(Integer, nullable=True)
    total: Mapped[int | None] = mapped_column(Integer, nullable=True)
    fraction: Mapped[float | None] = mapped_column(Float, nullable=True)
    loss: Mapped[float | None] = mapped_column(Float, nullable=True)
    eta_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    message: Mapped[str | None] = mapped_column(Text, nullable=True)
    error_what: Mapped[str | None] = mapped_column(Text, nullable=True)
    error_why: Mapped[str | None] = mapped_column(Text, nullable=True)
    log_tail: Mapped[str] = mapped_column(Text, default="")
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    webhook_url: Mapped[str | None] = mapped_column(String(2000), nullable=True)
    webhook_status: Mapped[str | None] = mapped_column(String(200), nullable=True)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True)  # unique per tenant
    request_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    resumed_from_step: Mapped[int | None] = mapped_column(Integer, nullable=True)
    worker: Mapped[str | None] = mapped_column(String(200), nullable=True)
    result: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)

    @property
    def job_state(self) -> JobState:
        return JobState(self.state)
