"""``fite skinning``: the diffused skinning field of a body (paper Eq. 4-6)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from fite_core.cli.common import BETAS_HELP, library_errors, load_shaped_body, print_json, progress_bar


def skinning(
    body: Annotated[str, typer.Argument(help="'default' (built-in body) or a .npz/.pkl body model file")],
    out: Annotated[Path, typer.Argument(help="skinning field to write (.npz)")],
    betas: Annotated[str | None, typer.Option("--betas", help=BETAS_HELP)] = None,
    res: Annotated[int, typer.Option("--res", help="grid resolution: 64 or 128 (presets); any m·2^k >= 16")] = 128,
    margin: Annotated[float, typer.Option("--margin", help="cube side = body extent x margin")] = 1.1,
    float16: Annotated[bool, typer.Option("--float16", help="store the grid as float16 (half the size)")] = False,
    show_progress: Annotated[bool, typer.Option("--progress/--no-progress", help="show a progress bar")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="print the figures of the field as JSON")] = False,
) -> None:
    """Solve the body's diffused skinning field in its canonical pose and save it.

    With --json it also measures the field against the body (surface error, normal-offset
    change, shell smoothness vs the nearest-point baseline, mirror symmetry) and prints it all.
    """
    from fite_core.jobs import skinning_config, skinning_job

    with library_errors():
        model = load_shaped_body(body, betas)
        config = skinning_config(res, margin)
        with progress_bar(show_progress) as progress:
            result = skinning_job(model, config, progress, figures=as_json)
        field = result.field
        t0 = time.perf_counter()
        path = field.save(out, float16=float16)
        save_seconds = time.perf_counter() - t0
        summary: dict[str, object] = {
            "out": str(path),
            "body": model.name,
            "body_fingerprint": model.fingerprint(),
            "resolution": field.resolution,
            "float16": float16,
            "file_mb": round(path.stat().st_size / 1e6, 2),
            "save_seconds": round(save_seconds, 2),
            **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in field.solve_info.items()},
        }
        if result.figures is not None:
            summary["figures"] = result.figures.to_dict()
    if as_json:
        print_json(summary)
    else:
        for key, value in summary.items():
            typer.echo(f"{key:>24}: {value}")
