"""``fite data ...``: check input files (scans, fits, meshes, pose sequences); mesh point scans."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import typer

from fite_core.cli.common import library_errors, print_json

app = typer.Typer(
    help="Data files: validate scans, fits, meshes and pose sequences; mesh point scans.", no_args_is_help=True
)

EXIT_INVALID = 1
# fite_core.data.check.FILE_KINDS and fite_core.data.pose_sequence.UP_AXES (not imported here, to keep
# `fite --help` light); a value outside them is a usage error (exit code 2).
KindChoice = Literal["auto", "scan", "fit", "mesh", "poses"]
UpAxisChoice = Literal["auto", "y", "z"]
# fite_core.data.pointscan.UNIT_METRES and UP_AXES
UnitsChoice = Literal["m", "cm", "mm"]
ScanUpChoice = Literal["y", "z"]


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


@app.command("reconstruct")
def reconstruct(
    points: Annotated[Path, typer.Argument(help="a point scan: PLY of points with normals (x y z nx ny nz), no faces")],
    out: Annotated[Path, typer.Argument(help="the closed mesh to write (.ply)")],
    units: Annotated[UnitsChoice, typer.Option(help="the scan's units: m, cm or mm")] = "m",
    up: Annotated[ScanUpChoice, typer.Option(help="the scan's up axis: y or z")] = "y",
    floor: Annotated[bool, typer.Option(help="find and remove a floor plane under the person")] = True,
    depth: Annotated[int, typer.Option(min=5, max=12, help="screened Poisson octree depth (8: ~7 mm cells)")] = 8,
    progress: Annotated[bool, typer.Option(help="show a progress bar")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="print the report as JSON")] = False,
) -> None:
    """Mesh a point scan as the scan intake does: units and up axis to metres and Y up, the floor
    removed, a closed surface by screened Poisson, pieces no point supports trimmed.

    Exit codes: 0 when OUT was written; 2 when the scan cannot be meshed (the problem, what is
    accepted) or on usage errors.
    """
    from dataclasses import replace

    from fite_core.cli.common import progress_bar
    from fite_core.data.mesh_io import load_points_ply, save_mesh_ply
    from fite_core.data.pointscan import FloorConfig, ReconstructConfig, reconstruct_point_scan, to_project_frame

    with library_errors():
        cloud = load_points_ply(points)
        p, n = to_project_frame(cloud.points, cloud.normals, units=units, up=up)
        base = ReconstructConfig()
        cfg = replace(base, floor=FloorConfig(enabled=floor), poisson=replace(base.poisson, depth=depth))
        with progress_bar(progress) as bar:
            result = reconstruct_point_scan(p, n, cfg, source=str(points), progress=bar)
        save_mesh_ply(out, result.vertices, result.faces)
    report = {
        "out": str(out),
        "points": len(cloud.points),
        "points_used": result.num_points,
        "vertices": len(result.vertices),
        "faces": len(result.faces),
        "interpolated_fraction": round(result.interpolated_fraction, 4),
        "floor": None
        if result.floor is None
        else {"normal": result.floor.normal.tolist(), "offset_m": result.floor.offset},
        "actions": list(result.actions),
    }
    if as_json:
        print_json(report)
        return
    typer.echo(f"wrote {out}: {len(result.vertices)} vertices, {len(result.faces)} faces (closed)")
    for item in result.actions:
        typer.echo(f"  {item}")
