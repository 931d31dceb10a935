"""``fite body ...``: inspect body models."""

from __future__ import annotations

from typing import Annotated

import typer

from fite_core.cli.common import library_errors, print_json

app = typer.Typer(help="Body models: inspect the built-in body or an SMPL model file.", no_args_is_help=True)


@app.command("info")
def info(
    body: Annotated[str, typer.Argument(help="'default' (built-in body) or a .npz/.pkl body model file")] = "default",
    as_json: Annotated[bool, typer.Option("--json", help="print the figures as JSON")] = False,
) -> None:
    """Print joints, vertices, faces, height (m) and whether the mesh is watertight."""
    from fite_core.body import load_body

    with library_errors():
        model = load_body(body)
    figures = {
        "name": model.name,
        "joints": model.num_joints,
        "vertices": model.num_vertices,
        "faces": int(model.faces.shape[0]),
        "height_m": round(model.height, 4),
        "watertight": model.is_watertight(),
        "max_weight_sum_error": model.weight_sum_error(),
        "shape_blendshapes": 0 if model.shape_dirs is None else int(model.shape_dirs.shape[-1]),
        "pose_blendshapes": model.pose_dirs is not None,
        "fingerprint": model.fingerprint(),
    }
    if as_json:
        print_json(figures)
        return
    for key, value in figures.items():
        typer.echo(f"{key:>22}: {value}")
