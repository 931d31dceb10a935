"""``fite register``: fit the body's pose, translation and shape to bare scans of one subject."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fite_core.cli.common import fail, library_errors, print_json, progress_bar

UPS = ("y", "z")
UNITS = ("m", "cm", "mm")


def register(
    scans: Annotated[
        list[Path],
        typer.Argument(
            help="scans of one subject in sequence order: PLY/OBJ meshes, PLY points with normals, or FITE scan npz",
            show_default=False,
        ),
    ],
    out: Annotated[
        Path, typer.Option("--out", help="output folder (fits, scan npz files, body.npz, registration.json)")
    ],
    up: Annotated[str, typer.Option("--up", help="the scans' up axis: y (SMPL's) or z")] = "y",
    units: Annotated[str, typer.Option("--units", help="the scans' units: m, cm or mm")] = "m",
    body: Annotated[
        str, typer.Option("--body", help="'default' (built-in body) or a .npz/.pkl body model")
    ] = "default",
    preset: Annotated[str, typer.Option("--preset", help="settings: 'default' or 'fast'")] = "default",
    calibration: Annotated[
        str | None,
        typer.Option("--calibration", help="name (file stem) of the calibration scan fitted first (default: chosen)"),
    ] = None,
    steps: Annotated[int | None, typer.Option("--steps", help="steps of a scan's full fit (default: preset's)")] = None,
    threads: Annotated[int | None, typer.Option("--threads", help="torch threads (default: torch's)")] = None,
    show_progress: Annotated[bool, typer.Option("--progress/--no-progress", help="show a progress bar")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON summary")] = False,
) -> None:
    """Register bare scans: the body inside the clothing, one shape for the subject, a fit per scan.

    Writes OUT/<scan>.fit.json (pose, transl, betas), OUT/train/<scan>.npz (FITE scan, for meshes),
    OUT/body.npz (the body in the fitted shape) and OUT/registration.json (residuals per scan):
    `fite template OUT` trains on it as on a `fite synth` outfit folder.
    """
    from fite_core.body import load_body
    from fite_core.jobs import register_config, register_job
    from fite_core.register.result import write_registration

    if up not in UPS:
        fail(f"--up {up!r}; accepted: {' | '.join(UPS)}")
    if units not in UNITS:
        fail(f"--units {units!r}; accepted: {' | '.join(UNITS)}")
    with library_errors():
        config = register_config(preset, steps, threads)
        model = load_body(body)
        with progress_bar(show_progress and not as_json) as progress:
            outcome = register_job(scans, model, config, up, units, calibration, progress)
        written = write_registration(outcome.result, outcome.scans, model, out)
    report = outcome.result.to_json_dict()
    summary = {
        "out": str(out),
        "calibration": report["calibration"],
        "betas": report["betas"],
        "scans": report["scans"],
        "files": [str(p) for p in written],
    }
    if as_json:
        print_json(summary)
        return
    for s in report["scans"]:
        typer.echo(
            f"{s['name']}: {s['outside_mean_mm']:.1f} mm outside on average, scan-to-body median "
            f"{s['scan_to_body_median_mm']:.1f} mm, {s['seconds']:.1f} s ({s['start']})"
        )
    typer.echo(f"{len(report['scans'])} scans registered to {out} (calibration {report['calibration']})")
