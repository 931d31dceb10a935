"""Stage one of an outfit: the implicit template (the subject's skinning field first when missing)."""

from __future__ import annotations

from typing import Any

from api.core.db.models import Outfit, Subject
from worker.inputs import outfit_scans, row, skinning_field, store_artefact, subject_model
from worker.runner import JobContext


def run_template(ctx: JobContext) -> dict[str, Any]:
    from fite_core.jobs import template_config, template_job
    from fite_core.template.inputs import MIN_SCANS

    outfit = row(ctx, Outfit, ctx.target_id, "outfit")
    subject = row(ctx, Subject, outfit.subject_id, "subject")
    body = subject_model(ctx, subject)
    steps = int(ctx.params["steps"]) if ctx.params.get("steps") else None
    config = template_config(ctx.params.get("preset", "cpu"), steps)
    resolution = int(ctx.params.get("resolution") or ctx.services.settings.skinning_resolution)
    field = skinning_field(ctx, subject, body, resolution)
    scans = outfit_scans(ctx, outfit, body, MIN_SCANS)
    ckpt, resume = ctx.checkpoint()
    result = template_job(scans, body, field, config, ctx.progress, checkpoint_path=ckpt, resume_from=resume)
    ctx.progress.check_cancelled()
    path = result.template.save(ctx.scratch / "template.npz")
    art = store_artefact(
        ctx,
        path,
        f"templates/{outfit.id}/{ctx.job_id}.npz",
        kind="template",
        owner_kind="outfit",
        owner_id=outfit.id,
        filename=f"{outfit.name}_template.npz",
        meta={"steps": result.train.steps_done, "sample_iou": round(result.sample_iou, 4)},
    )
    with ctx.services.db.transaction() as s:
        live = s.get(Outfit, outfit.id)
        if live is not None:
            live.template_id = art.id
    return {
        "template_id": art.id,
        "steps": result.train.steps_done,
        "stopped_early": result.train.stopped_early,
        "sample_iou": round(result.sample_iou, 4),
        "mesh_vertices": int(result.template.vertices.shape[0]),
        "points": int(result.template.points.shape[0]),
        "train_seconds": round(result.train.seconds, 1),
        "resumed_from_step": ctx.resumed_from,
    }
