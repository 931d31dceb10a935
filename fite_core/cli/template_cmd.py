"""``fite template``: stage one on one outfit (implicit template with the fixed skinning field)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fite_core.cli.common import BETAS_HELP, library_errors, load_shaped_body, print_json, progress_bar


def template(
    outfit_dir: Annotated[Path, typer.Argument(help="folder of FITE scan npz files (or a `fite synth` outfit)")],
    out: Annotated[Path, typer.Option("--out", help="template artefact to write (.npz)")],
    skinning: Annotated[Path, typer.Option("--skinning", help="skinning field of the body (`fite skinning`)")],
    body: Annotated[str, typer.Option("--body", help="'default' or a .npz/.pkl body model")] = "default",
    betas: Annotated[str | None, typer.Option("--betas", help=BETAS_HELP)] = None,
    preset: Annotated[
        str, typer.Option("--preset", help="cpu | paper | tiny (smoke tests only; quality is poor)")
    ] = "cpu",
    steps: Annotated[int | None, typer.Option("--steps", help="optimizer steps (default: the preset's)")] = None,
    threads: Annotated[int | None, typer.Option("--threads", help="torch threads (default: the preset's)")] = None,
    mode: Annotated[
        str | None, typer.Option("--mode", help="correspondences: cached | recompute (default: cached)")
    ] = None,
    resume: Annotated[Path | None, typer.Option("--resume", help="checkpoint to resume from")] = None,
    checkpoint: Annotated[
        Path | None, typer.Option("--checkpoint", help="checkpoint file (default: OUT with .ckpt.pt)")
    ] = None,
    show_progress: Annotated[bool, typer.Option("--progress/--no-progress", help="show a progress bar")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON summary")] = False,
) -> None:
    """Learn the outfit's implicit template (stage one) and extract it as a mesh plus points."""
    from fite_core.jobs import template_config, template_job
    from fite_core.skinning import load_skinning_field
    from fite_core.template.inputs import load_outfit_scans

    with library_errors():
        config = template_config(preset, steps, threads, mode)
        model = load_shaped_body(body, betas)
        field = load_skinning_field(skinning)
        scans = load_outfit_scans(outfit_dir, model)
        ckpt = checkpoint or out.with_suffix(".ckpt.pt")
        with progress_bar(show_progress and not as_json) as progress:
            result = template_job(scans, model, field, config, progress, checkpoint_path=ckpt, resume_from=resume)
        result.template.save(out)
    summary = {
        "out": str(out),
        "outfit": scans.name,
        "scans": len(scans),
        "steps": result.train.steps_done,
        "stopped_early": result.train.stopped_early,
        "sample_iou": round(result.sample_iou, 4),
        "train_seconds": round(result.train.seconds, 1),
        "search_seconds": round(result.search_seconds, 1),
        "mesh_vertices": int(result.template.vertices.shape[0]),
        "points": int(result.template.points.shape[0]),
        "watertight": result.template.meta.get("watertight"),
        "template_step": result.template_step,
        "template_fidelity": result.template.meta.get("template_fidelity"),
        "fidelity_checks": [[step, round(score, 4)] for step, score in result.fidelity],
        "checkpoint": str(ckpt),
    }
    if as_json:
        print_json(summary)
    else:
        for key, value in summary.items():
            typer.echo(f"{key:>16}: {value}")


def template_quality(
    template_file: Annotated[Path, typer.Argument(help="template artefact (`fite template --out`)")],
    outfit_dir: Annotated[
        Path, typer.Argument(help="the `fite synth` outfit folder it was trained on (holds gt_canonical.ply)")
    ],
    points: Annotated[int, typer.Option("--points", help="uniform points in the box for the IoUs")] = 200_000,
    seed: Annotated[int, typer.Option("--seed", help="seed of the IoU points")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """Score a template against the ground truth of a `fite synth` outfit: volumetric IoU against
    gt_canonical.ply and against the ground truth at the template's own pose (paper Eq. 7), the
    number of connected components and the loops of its mid-shin slice."""
    import trimesh

    from fite_core.template.artefact import load_template
    from fite_core.template.quality import template_quality as score

    with library_errors():
        tpl = load_template(template_file)
        quality = score(
            tpl.vertices, tpl.faces, outfit_dir, tpl.meta.get("template_scan"), tpl.body_vertices, points, seed
        )
    mesh = trimesh.Trimesh(tpl.vertices, tpl.faces, process=False)
    at_pose = quality.at_template_pose
    summary = {
        "template": str(template_file),
        "outfit_dir": str(outfit_dir),
        "iou_canonical": round(quality.canonical.iou, 4),
        "iou_at_template_pose": round(at_pose.iou, 4) if at_pose else None,
        "template_scan": quality.template_scan,
        "components": len(mesh.split(only_watertight=False)),
        "watertight": bool(mesh.is_watertight),
        "mid_shin_loops": quality.mid_shin_loops,
        "points": points,
    }
    if as_json:
        print_json(summary)
    else:
        for key, value in summary.items():
            typer.echo(f"{key:>21}: {value}")
