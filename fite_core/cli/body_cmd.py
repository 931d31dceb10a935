"""``fite body ...``: inspect body models."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any

import typer

from fite_core.cli.common import library_errors, print_json

if TYPE_CHECKING:
    from fite_core.body.model import BodyModel

app = typer.Typer(help="Body models: inspect the built-in body or an SMPL model file.", no_args_is_help=True)


@app.command("info")
def info(
    body: Annotated[str, typer.Argument(help="'default' (built-in body) or a .npz/.pkl body model file")] = "default",
    as_json: Annotated[bool, typer.Option("--json", help="print the figures as JSON")] = False,
) -> None:
    """Print joints, vertices, faces, height (m), whether the mesh is watertight and the shape space."""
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
    space = shape_space_figures(model)
    if as_json:
        print_json({**figures, "shape_space": space})
        return
    for key, value in figures.items():
        typer.echo(f"{key:>22}: {value}")
    if space is None:
        return
    typer.echo(
        f"{'shape_space':>22}: {space['components']} components, betas in ±{space['beta_limit']:g}, "
        f"{100 * space['variance_explained']:.3f}% of the variance of {space['samples']} sampled bodies"
    )
    typer.echo(f"{'':>22}  beta  variance  height at -/+ (m)  waist at -/+ (m)  phenotype at -/+ (the most changed)")
    for comp in space["per_component"]:
        pheno = comp["phenotype"]
        top = max(pheno, key=lambda k: abs(pheno[k][1] - pheno[k][0]))
        typer.echo(
            f"{'':>22}  {comp['index']:>4}  {100 * comp['variance']:7.3f}%  "
            f"{comp['height_m'][0]:.3f} / {comp['height_m'][1]:.3f}      "
            f"{comp['waist_girth_m'][0]:.3f} / {comp['waist_girth_m'][1]:.3f}     "
            f"{top} {pheno[top][0]:.2f} / {pheno[top][1]:.2f}"
        )


def shape_space_figures(model: BodyModel) -> dict[str, Any] | None:
    """The body's shape space: K, range, variance explained, and per component its bodies at ±limit."""
    from fite_core.body.joints import JOINT_INDEX
    from fite_core.body.shape_space import summarize_components

    space = model.shape_space
    if space is None or model.shape_dirs is None:
        return None
    summaries = summarize_components(
        model.vertices, model.faces, model.joints, model.joint_regressor, model.shape_dirs, space, JOINT_INDEX["spine1"]
    )
    return {
        "components": space.num_components,
        "beta_limit": space.beta_limit,
        "samples": space.num_samples,
        "variance_explained": round(float(space.explained_variance.sum()), 6),
        "joint_regressor": model.joint_regressor is not None,
        "phenotype_range": {
            k: [float(v) for v in r] for k, r in zip(space.phenotype_labels, space.phenotype_range, strict=True)
        },
        "per_component": [
            {
                "index": c.index,
                "variance": round(c.explained_variance, 6),
                "height_m": [round(h, 4) for h in c.height],
                "waist_girth_m": [round(g, 4) for g in c.waist_girth],
                "volume_m3": [round(v, 5) for v in c.volume],
                "phenotype": {k: [round(a, 3), round(b, 3)] for k, (a, b) in c.phenotype.items()},
                "watertight": list(c.watertight),
            }
            for c in summaries
        ],
    }
