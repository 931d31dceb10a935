"""The ``fite`` command: fite_core's science commands plus ``fite serve`` (the service) and the
service's tenants and API keys (``fite tenants ...``, ``fite keys ...``), which work on the database
that DATABASE_URL (or FITE_DATA_DIR's SQLite file) names, migrating it first when needed."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import typer

from fite_core.cli.common import fail
from fite_core.cli.main import app

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

log = logging.getLogger(__name__)
tenants_app = typer.Typer(help="Tenants of the service: who owns resources and API keys.", no_args_is_help=True)
keys_app = typer.Typer(help="API keys of tenants (shown once when made, stored hashed).", no_args_is_help=True)
app.add_typer(tenants_app, name="tenants")
app.add_typer(keys_app, name="keys")
DataDirOption = Annotated[
    Path | None, typer.Option("--data-dir", help="the service's data dir (default: FITE_DATA_DIR)")
]


@app.command("serve")
def serve(
    host: Annotated[str, typer.Option("--host", help="address of the API")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", help="port of the API")] = 8000,
    data_dir: Annotated[
        Path | None, typer.Option("--data-dir", help="artefacts, SQLite file, scratch (default: FITE_DATA_DIR)")
    ] = None,
    api_workers: Annotated[int, typer.Option("--api-workers", help="API (uvicorn) processes")] = 2,
    train_workers: Annotated[int, typer.Option("--train-workers", help="workers on the train queue")] = 1,
    animate_workers: Annotated[int, typer.Option("--animate-workers", help="workers on the animate queue")] = 1,
    pose_workers: Annotated[
        int, typer.Option("--pose-workers", min=0, help="workers on the pose queue (posing on demand; 0: none)")
    ] = 1,
    auth: Annotated[
        Literal["open", "keys"],
        typer.Option(
            "--auth",
            help="open: no API keys, every request acts as the tenant 'local' (for local use only); "
            "keys: every /v1 request needs a tenant's key (`fite keys create`)",
        ),
    ] = "open",
    allow_open_network: Annotated[
        bool,
        typer.Option(
            "--allow-open-network",
            help="serve open mode (no keys) on an address other machines reach; set FITE_TRUSTED_HOSTS to "
            "the host names they use",
        ),
    ] = False,
) -> None:
    """Run the API, a worker per queue and (without REDIS_URL) an embedded Redis; Ctrl-C stops them all."""
    from api.core.settings import SettingsError, load_settings
    from api.core.webhooks import warn_default_secret
    from api.serve import ServeConfig, configure_logging, log_dir, serve_forever, start

    try:
        settings = load_settings(auth_mode=auth, **({"data_dir": data_dir} if data_dir else {}))
    except SettingsError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    if settings.auth_mode == "open" and not is_loopback_bind(host) and not allow_open_network:
        typer.echo(
            f"error: open mode (no API keys) on --host {host}, which other machines can reach, would let anyone "
            "there act as the tenant 'local'; accepted: --auth keys (with `fite keys create`), a loopback --host "
            "(127.0.0.1, ::1, localhost), or --allow-open-network to do it anyway",
            err=True,
        )
        raise typer.Exit(2)
    logs = log_dir(settings)
    configure_logging(logs)  # its own lines to logs/serve.log; warnings and errors on the console
    if settings.auth_mode == "open" and not is_loopback_bind(host) and not settings.trusted_hosts:
        log.warning(
            "open mode on %s: the API answers only Host headers of the loopback names unless FITE_TRUSTED_HOSTS "
            "names the host names other machines use",
            host,
        )
    warn_default_secret(settings)
    config = ServeConfig(
        host=host,
        port=port,
        api_workers=api_workers,
        train_workers=train_workers,
        animate_workers=animate_workers,
        pose_workers=pose_workers,
    )
    try:
        stack = start(settings, config)
    except RuntimeError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(1) from None
    typer.echo(f"FITE service at {stack.url} (docs: {stack.url}/docs); data in {settings.data_dir}; Ctrl-C stops it")
    typer.echo(AUTH_BANNER[settings.auth_mode])
    typer.echo(f"logs: {logs}/ (serve.log, api.log, worker-*.log; rotated); only warnings and errors are shown here")
    code = serve_forever(stack)
    typer.echo("stopped")
    raise typer.Exit(code)


def is_loopback_bind(host: str) -> bool:
    """Whether an address to listen on is reachable from this machine only (127.0.0.0/8, ::1, localhost)."""
    import ipaddress

    if host.strip().lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: whatever it resolves to may be reachable


AUTH_BANNER = {
    "open": "auth: open mode, no API keys: for local use only; --auth keys requires keys",
    "keys": "auth: keys mode: every /v1 request needs 'Authorization: Bearer <key>' (fite keys create --tenant T)",
}


# ---------------------------------------------------------------------------------------------- tenants and keys
@contextmanager
def _database(data_dir: Path | None) -> Iterator[Session]:
    """A session on the service's database (migrated to the newest schema first); exit 2 with one line
    when the settings are bad, the database cannot be reached, or an operation is refused."""
    from sqlalchemy.exc import SQLAlchemyError

    from api.core.auth import TenancyError
    from api.core.db.migrate import upgrade
    from api.core.db.session import Database
    from api.core.settings import SettingsError, load_settings

    try:
        settings = load_settings(**({"data_dir": data_dir} if data_dir else {}))
    except SettingsError as err:
        fail(str(err))
    url = settings.sqlalchemy_url
    try:
        upgrade(url)
    except (SQLAlchemyError, OSError) as err:
        fail(f"cannot open the database {_safe_url(url)}: {type(err).__name__}: {str(err).splitlines()[0]}")
    db = Database(url)
    try:
        with db.session() as session:
            yield session
    except TenancyError as err:
        fail(str(err))
    finally:
        db.dispose()


def _safe_url(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def _limit_text(limit: int | None) -> str:
    return "default" if limit is None else str(limit)


@tenants_app.command("create")
def tenants_create(
    name: Annotated[str, typer.Argument(help="the tenant's name (letters, digits, '.', '_', '-')")],
    max_training_jobs: Annotated[
        int | None,
        typer.Option(
            "--max-training-jobs",
            help="its limit of concurrently running training jobs (default: FITE_TENANT_MAX_TRAINING_JOBS)",
        ),
    ] = None,
    data_dir: DataDirOption = None,
) -> None:
    """Make a tenant; prints its id and its webhook secret (shown once)."""
    from api.core.auth import create_tenant

    with _database(data_dir) as s:
        made = create_tenant(s, name, max_training_jobs)
        typer.echo(f"tenant {made.tenant.id} {made.tenant.name} (max training jobs: {_limit_text(max_training_jobs)})")
        typer.echo(f"webhook secret (shown once; its webhooks are signed with it): {made.webhook_secret}")


@tenants_app.command("list")
def tenants_list(data_dir: DataDirOption = None) -> None:
    """Every tenant: id, name, training-job limit, usable keys."""
    from api.core.auth import list_tenants

    with _database(data_dir) as s:
        typer.echo(f"{'ID':<22} {'NAME':<24} {'MAX TRAINING JOBS':<18} KEYS")
        for tenant, keys in list_tenants(s):
            typer.echo(f"{tenant.id:<22} {tenant.name:<24} {_limit_text(tenant.max_training_jobs):<18} {keys}")


@tenants_app.command("set-limit")
def tenants_set_limit(
    tenant: Annotated[str, typer.Argument(help="tenant id or name")],
    max_training_jobs: Annotated[
        int | None, typer.Option("--max-training-jobs", help="the new limit (omit for the default)")
    ] = None,
    data_dir: DataDirOption = None,
) -> None:
    """Set (or, without --max-training-jobs, reset to the default) a tenant's limit of running training jobs."""
    from api.core.auth import set_training_limit

    with _database(data_dir) as s:
        row = set_training_limit(s, tenant, max_training_jobs)
        typer.echo(f"tenant {row.id} {row.name}: max training jobs {_limit_text(row.max_training_jobs)}")


@tenants_app.command("set-caps")
def tenants_set_caps(
    tenant: Annotated[str, typer.Argument(help="tenant id or name")],
    max_queued_jobs: Annotated[
        int | None, typer.Option("--max-queued-jobs", help="jobs queued at once (default: FITE_TENANT_MAX_QUEUED_JOBS)")
    ] = None,
    max_animate_jobs: Annotated[
        int | None,
        typer.Option(
            "--max-animate-jobs", help="animations and exports at once (default: FITE_TENANT_MAX_ANIMATE_JOBS)"
        ),
    ] = None,
    max_storage_mb: Annotated[
        float | None,
        typer.Option(
            "--max-storage-mb", help="MiB its rows reference; 0: no cap (default: FITE_TENANT_MAX_STORAGE_MB)"
        ),
    ] = None,
    reset: Annotated[bool, typer.Option("--reset", help="all three back to the settings' defaults first")] = False,
    data_dir: DataDirOption = None,
) -> None:
    """Set a tenant's own caps on queued jobs, animate-queue jobs and stored MiB (those given; --reset: defaults)."""
    from api.core.auth import set_caps

    with _database(data_dir) as s:
        row = set_caps(
            s,
            tenant,
            max_queued_jobs=max_queued_jobs,
            max_animate_jobs=max_animate_jobs,
            max_storage_mb=max_storage_mb,
            reset=reset,
        )
        storage = "default" if row.max_storage_mb is None else f"{row.max_storage_mb:g}"
        typer.echo(
            f"tenant {row.id} {row.name}: max queued jobs {_limit_text(row.max_queued_jobs)}, max animate jobs "
            f"{_limit_text(row.max_animate_jobs)}, max storage MiB {storage}"
        )


@tenants_app.command("rotate-webhook-secret")
def tenants_rotate_webhook_secret(
    tenant: Annotated[str, typer.Argument(help="tenant id or name")], data_dir: DataDirOption = None
) -> None:
    """Give a tenant a new webhook secret (printed once); webhooks sent from now on are signed with it."""
    from api.core.auth import rotate_webhook_secret

    with _database(data_dir) as s:
        typer.echo(rotate_webhook_secret(s, tenant))


@keys_app.command("create")
def keys_create(
    tenant: Annotated[str, typer.Option("--tenant", help="tenant id or name")],
    name: Annotated[str, typer.Option("--name", help="what the key is for")] = "",
    data_dir: DataDirOption = None,
) -> None:
    """Make an API key; prints the key (only this once: it is stored hashed) on stdout."""
    from api.core.auth import create_key

    with _database(data_dir) as s:
        made = create_key(s, tenant, name)
        typer.echo(f"key {made.id} of tenant {made.tenant_id} (shown once, keep it now):", err=True)
        typer.echo(made.key)


@keys_app.command("list")
def keys_list(
    tenant: Annotated[str | None, typer.Option("--tenant", help="only this tenant's (id or name)")] = None,
    data_dir: DataDirOption = None,
) -> None:
    """API keys (ids only: the keys themselves are not stored)."""
    from api.core.auth import list_keys

    with _database(data_dir) as s:
        typer.echo(f"{'KEY ID':<22} {'TENANT':<22} {'NAME':<20} {'CREATED':<20} REVOKED")
        for k in list_keys(s, tenant):
            revoked = k.revoked_at.strftime("%Y-%m-%d %H:%M:%S") if k.revoked_at else "-"
            created = k.created_at.strftime("%Y-%m-%d %H:%M:%S")
            typer.echo(f"{k.id:<22} {k.tenant_id:<22} {k.name or '-':<20} {created:<20} {revoked}")


@keys_app.command("revoke")
def keys_revoke(
    key_id: Annotated[str, typer.Argument(help="the key's id (key_..., as `fite keys list` shows)")],
    data_dir: DataDirOption = None,
) -> None:
    """Revoke a key: requests with it answer 401 from now on."""
    from api.core.auth import revoke_key

    with _database(data_dir) as s:
        row = revoke_key(s, key_id)
        typer.echo(f"key {row.id} of tenant {row.tenant_id} revoked")


def main() -> None:
    app()
