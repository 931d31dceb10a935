"""The one settings class of the service, read from the environment (``FITE_`` prefix) at start-up.

``REDIS_URL`` and ``DATABASE_URL`` are also read without the prefix, as is usual. Every value is
validated when the settings are built; a bad one stops start-up with a message that names the
variable and what it accepts.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AliasChoices, Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

MB = 1024 * 1024
# the default visibility timeout's lead over the longest job time limit (a job's own start-up and upload)
VISIBILITY_MARGIN_S = 1800.0


class SettingsError(ValueError):
    """The environment does not describe a valid configuration (the message says which variable)."""


class Settings(BaseSettings):
    """Configuration of the API and the workers (both read the same variables).

    Attributes:
        data_dir: root of local state: artefacts, the SQLite file, scratch space (FITE_DATA_DIR).
        database_url: SQLAlchemy URL (DATABASE_URL); default a SQLite file in ``data_dir``.
        redis_url: broker and result backend (REDIS_URL); required by the API and the workers
            (``fite serve`` starts an embedded Redis and sets it when it is not given).
        upload_limit_mb: largest accepted request body of an upload.
        cors_origins: origins allowed to call the API from a browser (comma-separated or JSON list).
        torch_threads: torch CPU threads of training jobs (None: the stage preset's, else torch's default).
        animate_torch_threads: torch CPU threads of animations and posing (small batches: one thread is
            as fast and does not stall when the machine is busy).
        broker_timeout_s: connect/read timeout towards Redis from the API (job creation answers 503
            after at most about twice this when the broker is down).
        visibility_timeout_s: how long a task taken by a worker that died stays invisible before Redis
            delivers it again (the job resumes from its checkpoint). Unset: the longest ``time_limit_*_s``
            plus :data:`VISIBILITY_MARGIN_S`, so that Redis never hands a running job to a second worker.
        progress_interval_s: at most one progress write to a job row per this many seconds.
        lease_timeout_s: a running job whose worker has not written for this long is presumed dead.
        webhook_secret: HMAC-SHA256 key of the webhook signature header of the ``local`` tenant (open mode);
            other tenants sign with their own secret (``fite tenants create`` / ``rotate-webhook-secret``).
        webhook_timeout_s: wall-clock deadline of one webhook attempt, connection to last byte (3 attempts).
        webhook_allow_hosts: host names webhooks may call even when they resolve to internal addresses
            (comma-separated or JSON list); every other host must resolve to public addresses only (api/core/egress.py).
        webhook_allow_private: local development only: webhooks may call loopback, private, link-local and
            CGNAT addresses (never multicast, unspecified or reserved ones).
        webhook_max_response_kb: most of a webhook receiver's answer read (a longer one is cut, the call
            counts as failed).
        webhook_queue_size: webhooks waiting for each process's background sender; one more is dropped (logged).
        trusted_hosts: Host header values the API answers (comma-separated or JSON list; ``host`` or
            ``host:port``, ``*`` for any); others answer 400. Empty: the loopback names (localhost,
            127.0.0.1, ::1) in open mode, any host in keys mode.
        body_models: extra body models by name (JSON object name -> .npz/.pkl path), e.g. SMPL files.
        skinning_resolution: grid resolution of the subjects' diffused skinning fields.
        pose_cache_size: avatars a pose worker keeps loaded for posing on demand.
        pose_timeout_s: longest wait of a posing request for its answer from a pose worker (the ``pose``
            queue); then it answers 503 with Retry-After (a task not taken by then is dropped unrun).
        pose_slots_per_worker: posing requests admitted at once per live pose worker (the one it runs
            and those waiting behind it); one more answers 503 at once, as when no pose worker is live
            (api/core/pose_slots.py), so a burst of posing requests holds at most this many API threads per worker.
        pose_worker_ttl_s: a pose worker counts as live while its last beat in Redis is younger than this
            (it beats every third of it).
        max_poses_per_request: poses in one posing-on-demand request.
        log_tail_lines: lines of worker log kept per job.
        page_size_max: largest page of a list.
        auth_mode: ``keys`` (every /v1 request needs ``Authorization: Bearer <key>`` of a tenant) or ``open``
            (no keys, every request acts as the tenant ``local``: for local use only; ``fite serve``'s default).
        tenant_max_training_jobs: default limit of a tenant's concurrently running train-queue jobs (a
            tenant's own limit overrides it); jobs over the limit wait ``queued``.
        tenant_max_streams: most job event streams (``GET /v1/jobs/{id}/events``) one tenant holds open at
            once, counted in Redis across the API processes (api/core/streams.py); one more answers 429.
        stream_max_s: longest life of one event stream; then it ends with a ``closed`` event and the
            client reconnects.
        stream_recheck_s: an open event stream checks its caller's API key again (and renews its place)
            every this many seconds; a revoked key ends it with a ``closed`` event.
        metrics_cache_s: ``/metrics`` reads the job rows' figures (jobs by state, durations, queue waits)
            at most once per this many seconds per process; 0 reads them at every scrape.
        tenant_max_queued_jobs: most jobs of one tenant ``queued`` at once (every kind); one more answers 429
            (api/http/caps.py).
        tenant_max_animate_jobs: most animate-queue jobs (animations, exports) of one tenant queued or running
            at once; one more answers 429.
        tenant_max_storage_mb: most MiB the rows of one tenant reference (scans, artefacts); an upload that
            would pass it answers 413. 0 (the default): no cap (the disk or bucket is the limit).
        store: where artefacts live: ``local`` (``data_dir/artefacts``) or ``s3`` (an S3-compatible bucket
            shared by several machines; credentials from the usual AWS_* variables).
        s3_bucket: the bucket (required with ``store=s3``).
        s3_prefix: a folder inside the bucket for all keys (empty: the bucket's root).
        s3_endpoint_url: the S3 API's URL for MinIO, moto or another S3-compatible server (None: AWS).
        s3_region: the bucket's region (None: boto3's default chain, AWS_DEFAULT_REGION).
        s3_cache_mb: size of each process's local cache of downloaded objects (``data_dir/cache/s3``).
        json_limit_kb: largest request body of a request that is not an upload (JSON bodies); a larger one
            answers 413 before it is read.
        rate_limit_per_min: requests per minute per client (its API key when it sends one, else its IP),
            counted in Redis across the API processes; 0 turns the limit off (api/http/limits.py).
        time_limit_template_s: longest run of a template job (stage one); over it the job fails.
        time_limit_avatar_s: longest run of an avatar job (stage two).
        time_limit_fit_scan_s: longest run of a fit-scan job.
        time_limit_animation_s: longest run of an animation job.
        time_limit_export_s: longest run of an export job (a mesh file of an animation).
        time_limit_register_s: longest run of a registration job (fits of a subject's scans without fits).
        reaper: run the job reaper (api/core/reaper.py) in this process: every API process and worker starts
            it, one of them (a Redis lock) scans the job rows every ``reap_interval_s``.
        reap_interval_s: seconds between two scans of the reaper; a running job whose heartbeat is older
            than ``lease_timeout_s`` is sent again within about lease + interval (75 s by default).
        reap_queued_grace_s: a ``queued`` job untouched for this long whose task is not waiting in
            Redis (lost: never sent, or taken by a worker that died before starting it) is sent again.
    """

    model_config = SettingsConfigDict(env_prefix="FITE_", extra="ignore", populate_by_name=True)

    data_dir: Path = Path("fite-data")
    database_url: str | None = Field(default=None, validation_alias=AliasChoices("DATABASE_URL", "FITE_DATABASE_URL"))
    redis_url: str | None = Field(default=None, validation_alias=AliasChoices("REDIS_URL", "FITE_REDIS_URL"))
    upload_limit_mb: float = Field(default=512.0, gt=0)
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    torch_threads: int | None = Field(default=None, ge=1)
    animate_torch_threads: int = Field(default=1, ge=1)
    broker_timeout_s: float = Field(default=0.8, gt=0)
    visibility_timeout_s: float | None = Field(default=None, gt=0)
    progress_interval_s: float = Field(default=1.0, ge=0)
    lease_timeout_s: float = Field(default=60.0, gt=0)
    webhook_secret: str = "change-me"
    webhook_timeout_s: float = Field(default=5.0, gt=0)
    webhook_allow_hosts: Annotated[list[str], NoDecode] = Field(default_factory=list)
    webhook_allow_private: bool = False
    webhook_max_response_kb: float = Field(default=64.0, gt=0)
    webhook_queue_size: int = Field(default=100, ge=1)
    trusted_hosts: Annotated[list[str], NoDecode] = Field(default_factory=list)
    body_models: Annotated[dict[str, Path], NoDecode] = Field(default_factory=dict)
    skinning_resolution: int = Field(default=64, ge=16)
    pose_cache_size: int = Field(default=4, ge=1)
    pose_timeout_s: float = Field(default=10.0, gt=0)
    pose_slots_per_worker: int = Field(default=2, ge=1)
    pose_worker_ttl_s: float = Field(default=15.0, gt=0)
    max_poses_per_request: int = Field(default=16, ge=1)
    log_tail_lines: int = Field(default=200, ge=1)
    page_size_max: int = Field(default=200, ge=1)
    auth_mode: Literal["keys", "open"] = "keys"
    tenant_max_training_jobs: int = Field(default=2, ge=1)
    tenant_max_streams: int = Field(default=8, ge=1)
    stream_max_s: float = Field(default=3600.0, gt=0)
    stream_recheck_s: float = Field(default=5.0, gt=0)
    metrics_cache_s: float = Field(default=15.0, ge=0)
    tenant_max_queued_jobs: int = Field(default=20, ge=1)
    tenant_max_animate_jobs: int = Field(default=4, ge=1)
    tenant_max_storage_mb: float = Field(default=0.0, ge=0)
    store: Literal["local", "s3"] = "local"
    s3_bucket: str | None = Field(default=None, min_length=3, max_length=63)
    s3_prefix: str = ""
    s3_endpoint_url: str | None = None
    s3_region: str | None = None
    s3_cache_mb: float = Field(default=2048.0, gt=0)
    json_limit_kb: float = Field(default=256.0, gt=0)
    rate_limit_per_min: int = Field(default=1200, ge=0)
    time_limit_template_s: float = Field(default=4 * 3600.0, gt=0)
    time_limit_avatar_s: float = Field(default=8 * 3600.0, gt=0)
    time_limit_fit_scan_s: float = Field(default=2 * 3600.0, gt=0)
    time_limit_animation_s: float = Field(default=1800.0, gt=0)
    time_limit_export_s: float = Field(default=1800.0, gt=0)
    time_limit_register_s: float = Field(default=2 * 3600.0, gt=0)
    # the job reaper (api/core/reaper.py): recovery from dead workers and lost tasks
    reaper: bool = True
    reap_interval_s: float = Field(default=15.0, gt=0)
    reap_queued_grace_s: float = Field(default=60.0, gt=0)

    @field_validator("cors_origins", "webhook_allow_hosts", "trusted_hosts", mode="before")
    @classmethod
    def _origins(cls, value: Any) -> Any:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                return json.loads(text)
            return [o.strip() for o in text.split(",") if o.strip()]
        return value

    @field_validator("webhook_allow_hosts", "trusted_hosts")
    @classmethod
    def _hosts(cls, value: list[str]) -> list[str]:
        return [h.strip().lower().rstrip(".") for h in value if h.strip()]

    @field_validator("body_models", mode="before")
    @classmethod
    def _bodies(cls, value: Any) -> Any:
        if isinstance(value, str):
            text = value.strip()
            if not text:
                return {}
            try:
                return json.loads(text)
            except json.JSONDecodeError as err:
                raise ValueError(f"not JSON ({err}); accepted: a JSON object name -> model file path") from None
        return value

    @field_validator("body_models")
    @classmethod
    def _bodies_exist(cls, value: dict[str, Path]) -> dict[str, Path]:
        for name, path in value.items():
            if name == "default":
                raise ValueError("'default' is the built-in body; accepted: another name")
            if not Path(path).is_file():
                raise ValueError(f"body model {name!r}: file {str(path)!r} does not exist")
            if Path(path).suffix not in (".npz", ".pkl"):
                raise ValueError(f"body model {name!r}: {str(path)!r} is not a .npz or .pkl model file")
        return value

    @field_validator("s3_bucket", "s3_endpoint_url", "s3_region", mode="before")
    @classmethod
    def _empty_is_none(cls, value: Any) -> Any:
        return None if value == "" else value

    @field_validator("s3_endpoint_url")
    @classmethod
    def _s3_endpoint(cls, value: str | None) -> str | None:
        if value is not None and not value.startswith(("http://", "https://")):
            raise ValueError("accepted: an http:// or https:// URL of an S3-compatible API")
        return value or None

    @model_validator(mode="after")
    def _s3_needs_bucket(self) -> Settings:
        if self.store == "s3" and not self.s3_bucket:
            raise ValueError("FITE_STORE=s3 needs FITE_S3_BUCKET (the bucket's name)")
        return self

    @field_validator("database_url")
    @classmethod
    def _db(cls, value: str | None) -> str | None:
        if value is not None and not value.startswith(("sqlite", "postgresql")):
            raise ValueError(
                f"{value.split(':')[0]!r} databases are not supported; accepted: sqlite:// or postgresql://"
            )
        if value is not None and value.startswith("postgresql://"):
            value = "postgresql+psycopg://" + value.removeprefix("postgresql://")
        return value

    @field_validator("redis_url")
    @classmethod
    def _redis(cls, value: str | None) -> str | None:
        if value is not None and not value.startswith(("redis://", "rediss://", "redis+socket://", "unix://")):
            raise ValueError("accepted: redis://HOST:PORT/DB, rediss://..., or redis+socket:///path/to/socket")
        return value

    # ------------------------------------------------------------------ derived
    @property
    def upload_limit_bytes(self) -> int:
        return int(self.upload_limit_mb * MB)

    @property
    def json_limit_bytes(self) -> int:
        return int(self.json_limit_kb * 1024)

    def time_limits(self) -> dict[str, float]:
        """Every job kind's time limit by setting name (``time_limit_avatar_s``: seconds)."""
        return {n: float(getattr(self, n)) for n in type(self).model_fields if n.startswith("time_limit_")}

    @property
    def redelivery_after_s(self) -> float:
        """The broker's visibility timeout: ``visibility_timeout_s``, else the longest job time limit plus
        :data:`VISIBILITY_MARGIN_S`."""
        if self.visibility_timeout_s is not None:
            return self.visibility_timeout_s
        return max(self.time_limits().values()) + VISIBILITY_MARGIN_S

    def time_limit_s(self, kind: str) -> tuple[float, str]:
        """The time limit of a job kind (``template``, ``avatar``, ``fit_scan``, ``animation``) and the
        variable that sets it."""
        name = f"time_limit_{kind}_s"
        return float(getattr(self, name)), "FITE_" + name.upper()

    @property
    def sqlalchemy_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'fite.db').resolve()}"

    @property
    def artefact_dir(self) -> Path:
        return self.data_dir / "artefacts"

    @property
    def scratch_dir(self) -> Path:
        """Per-job working folders (checkpoints live here so that a restarted worker resumes)."""
        return self.data_dir / "scratch"

    @property
    def upload_dir(self) -> Path:
        return self.data_dir / "uploads"

    def require_redis(self) -> str:
        if not self.redis_url:
            raise SettingsError("REDIS_URL is not set; accepted: redis://HOST:PORT/DB (or run `fite serve`)")
        return self.redis_url


def load_settings(**overrides: Any) -> Settings:
    """Settings from the environment (and ``overrides``); :class:`SettingsError` naming each bad variable."""
    try:
        return Settings(**overrides)
    except ValidationError as err:
        lines = []
        for e in err.errors():
            name = "FITE_" + "_".join(str(x) for x in e["loc"]).upper() if e["loc"] else "settings"
            if name in ("FITE_DATABASE_URL", "FITE_REDIS_URL"):
                name = name.removeprefix("FITE_")
            lines.append(f"{name}: {e['msg']}")
        raise SettingsError("invalid configuration: " + "; ".join(lines)) from None


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings (read once)."""
    return load_settings()
