"""``fite export`` and ``fite preview``: animated meshes (.glb, PLY mesh zips, Poisson meshes) and PNG pictures.

Every output is written atomically and only at the end, after all inputs were checked.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fite_core.cli.common import fail, library_errors, load_motion, print_json, progress_bar

FORMATS = ("glb", "ply_mesh", "poisson_ply")
METHODS = ("fite", "lbs")


def export(
    avatar: Annotated[Path, typer.Argument(help="avatar file (.pt) from `fite avatar train`")],
    outfit: Annotated[str, typer.Option("--outfit", help="outfit name in the avatar")],
    poses: Annotated[
        Path,
        typer.Option(
            "--poses", help="pose sequence (any format of `fite data`; AMASS npz too), or 'dance' (the built-in motion)"
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="file to write (.glb for glb, .zip for the others)")],
    fmt: Annotated[
        str,
        typer.Option(
            "--format",
            help="glb (glTF 2.0 binary, a morph target per frame) | ply_mesh (zip of PLY meshes, the template's "
            "faces in every frame) | poisson_ply (zip of screened-Poisson meshes of the predicted points)",
        ),
    ] = "glb",
    method: Annotated[str, typer.Option("--method", help="fite (the avatar) | lbs (template by LBS only)")] = "fite",
    normals: Annotated[
        bool, typer.Option("--normals/--no-normals", help="glb: per-frame normals (about twice the size)")
    ] = True,
    fps: Annotated[float | None, typer.Option("--fps", help="frame rate (default: the sequence's)")] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", help="frames per forward pass")] = 8,
    show_progress: Annotated[bool, typer.Option("--progress/--no-progress", help="show a progress bar")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON summary")] = False,
) -> None:
    """Export an outfit of an avatar in a pose sequence as an animated mesh (the template mesh decoded per frame)."""
    from fite_core.avatar.artefact import load_avatar
    from fite_core.jobs import ExportConfig, export_job

    if fmt not in FORMATS:
        fail(f"unknown format {fmt!r}; accepted: {' | '.join(FORMATS)}")
    if method not in METHODS:
        fail(f"unknown method {method!r}; accepted: {' | '.join(METHODS)}")
    if fps is not None and not fps > 0:
        fail(f"--fps {fps}; accepted: a positive frame rate")
    if out.exists() and out.is_dir():
        fail(f"{str(out)!r} is a folder; accepted: a file path to write")
    with library_errors():
        model = load_avatar(avatar)
        model.outfit(outfit)
        seq = load_motion(poses)
        with progress_bar(show_progress and not as_json) as progress:
            config = ExportConfig(fmt, method, normals, fps, batch_size)
            result = export_job(model, outfit, seq, out, config, progress)
    summary = {
        "out": str(result.path),
        "format": result.format,
        "frames": result.frames,
        "vertices": result.vertices,
        "faces": result.faces,
        "bytes": result.size,
        "seconds": round(result.seconds, 2),
    }
    if as_json:
        print_json(summary)
    else:
        shape = f" of {result.vertices} vertices" if result.vertices is not None else ""
        typer.echo(f"{result.frames} frames{shape} written to {out} ({result.size / 2**20:.1f} MiB, {fmt})")


def preview(
    avatar: Annotated[Path, typer.Argument(help="avatar file (.pt) from `fite avatar train`")],
    out: Annotated[Path, typer.Option("--out", help="PNG file to write")],
    outfit: Annotated[str | None, typer.Option("--outfit", help="outfit name (default: the first)")] = None,
    poses: Annotated[
        Path | None,
        typer.Option("--poses", help="pose sequence or 'dance': draw a frame of it (default: the canonical pose)"),
    ] = None,
    frame: Annotated[int, typer.Option("--frame", help="frame of --poses to draw")] = 0,
    size: Annotated[int, typer.Option("--size", help="picture width and height, pixels")] = 512,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON summary")] = False,
) -> None:
    """A PNG picture of an avatar's outfit: its template mesh decoded in the canonical pose (or a frame of a motion)."""
    from fite_core.avatar.artefact import load_avatar
    from fite_core.export.preview import PreviewConfig, save_png
    from fite_core.jobs import preview_job

    with library_errors():
        config = PreviewConfig(width=size, height=size)
        model = load_avatar(avatar)
        name = outfit if outfit is not None else model.outfit_names[0]
        model.outfit(name)
        seq = None if poses is None else load_motion(poses)
        if seq is not None and not 0 <= frame < seq.num_frames:
            fail(f"--frame {frame}; accepted: a frame of the sequence, 0..{seq.num_frames - 1}")
        result = preview_job(model, name, seq, frame, config)
        save_png(out, result.image)
        k = result.frame
    summary = {"out": str(out), "outfit": name, "frame": k, "size": size}
    if as_json:
        print_json(summary)
    else:
        typer.echo(f"preview of outfit {name} written to {out}")
