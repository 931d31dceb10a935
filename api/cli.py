"""The ``fite`` command: fite_core's science commands plus ``fite serve`` (the service)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import typer

from fite_core.cli.main import app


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
) -> None:
    """Run the API, a worker per queue and (without REDIS_URL) an embedded Redis; Ctrl-C stops them all."""
    from api.serve import ServeConfig, serve_forever, start
    from api.settings import SettingsError, load_settings

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        settings = load_settings(**({"data_dir": data_dir} if data_dir else {}))
    except SettingsError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    config = ServeConfig(
        host=host, port=port, api_workers=api_workers, train_workers=train_workers, animate_workers=animate_workers
    )
    try:
        stack = start(settings, config)
    except RuntimeError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(1) from None
    typer.echo(f"FITE service at {stack.url} (docs: {stack.url}/docs); data in {settings.data_dir}; Ctrl-C stops it")
    raise typer.Exit(serve_forever(stack))


def main() -> None:
    app()
