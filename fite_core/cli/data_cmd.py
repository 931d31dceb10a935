"""``fite data ...``: check input files (scans, fits, meshes, pose sequences)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import typer

from fite_core.cli.common import library_errors, print_json

app = typer.Typer(help="Data files: validate scans, fits, meshes and pose sequences.", no_args_is_help=True)

EXIT_INVALID = 1
# fite_core.data.check.FILE_KINDS and fite_core.data.pose_sequence.UP_AXES (not imported here, to keep
# `fite --help` light); a value outside them is a usage error (exit code 2).
KindChoice = Literal["auto", "scan", "fit", "mesh", "poses"]
UpAxisChoice = Literal["auto", "y", "z"]


@app.command("check")
def check(
    file: Annotated[
        Path,
        typer.Argument(
            help="a scan .npz, a fit (.json/.npz), a mesh (.ply/.obj), or a pose sequence (folder, .zip, .npz, .json)"
        ),
    ],
    kind: Annotated[KindChoice, typer.Option(help="read the file as: auto, scan, fit, mesh or poses")] = "auto",
    up_axis: Annotated[UpAxisChoice, typer.Option("--up-axis", help="pose sequences: auto (detect), y or z")] = "auto",
    repair: Annotated[bool, typer.Option(help="try repairs that provably close an open mesh")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="print the report as JSON")] = False,
) -> None:
    """Validate FILE and print its problems or a short summary.

    Exit codes: 0 when valid (figures, and what was repaired);
    exit code 1 when invalid or missing (the problem, what is accepted);
    2 on usage errors (an unknown option or value) and unexpected errors (one line
    with a hint to report it; `fite --debug data check FILE` shows the traceback).
    """
    from fite_core.data.check import check_file
    from fite_core.data.validate import MeshCheckConfig

    with library_errors():
        report = check_file(file, kind=kind, up_axis=up_axis, config=MeshCheckConfig(repair=repair))
    if as_json:
        print_json(report.to_dict())
    elif report.valid:
        figures = ", ".join(f"{k} {v}" for k, v in report.summary.items())
        typer.echo(f"valid {report.kind}: {report.path}")
        typer.echo(f"  {figures}")
        for item in report.repairs:
            typer.echo(f"  repaired: {item}")
        for item in report.notes:
            typer.echo(f"  note: {item}")
    else:
        typer.echo(f"invalid {report.kind}: {report.path}")
        typer.echo(f"  problem: {report.problem}")
        if report.accepted:
            typer.echo(f"  accepted: {report.accepted}")
    if not report.valid:
        raise typer.Exit(EXIT_INVALID)
