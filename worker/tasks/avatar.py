"""Stage two over outfits of a subject (or the ``pop`` baseline), and novel-scan fitting."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from api.core.db.models import Artefact, Avatar, Outfit, Scan, Subject
from worker.inputs import local_file, outfit_scans, row, store_artefact, subject_model, uploaded_scan
from worker.runner import InputMissingError, JobContext
from worker.tasks.export import avatar_preview

if TYPE_CHECKING:
    from fite_core.avatar.artefact import Avatar as TrainedAvatar

AVATAR_MEDIA = "application/octet-stream"


def publish_avatar(ctx: JobContext, avatar: Avatar, model: TrainedAvatar, meta: dict[str, Any]) -> Artefact:
    """Store the trained avatar file (``model``) as a new version of ``avatar`` and point the row at it."""
    path = model.save(ctx.scratch / "avatar.pt")
    art = store_artefact(
        ctx,
        path,
        f"avatars/{avatar.id}/{ctx.job_id}.pt",
        kind="avatar",
        owner_kind="avatar",
        owner_id=avatar.id,
        filename=f"{avatar.name}.pt",
        media_type=AVATAR_MEDIA,
        meta={"outfits": model.outfit_names, **meta},
    )
    with ctx.services.db.transaction() as s:
        live = s.get(Avatar, avatar.id)
        if live is None:
            raise InputMissingError(f"avatar {avatar.id} was deleted while the job ran")
        live.artefact_id, live.outfit_names = art.id, model.outfit_names
    return art


def run_avatar(ctx: JobContext) -> dict[str, Any]:
    from fite_core.jobs import avatar_config, avatar_job
    from fite_core.template.artefact import load_template
    from fite_core.template.inputs import STAGE_TWO_MIN_SCANS

    avatar = row(ctx, Avatar, ctx.target_id, "avatar")
    subject = row(ctx, Subject, avatar.subject_id, "subject")
    body = subject_model(ctx, subject)
    steps = int(ctx.params["steps"]) if ctx.params.get("steps") else None
    preset = ctx.params.get("preset", "cpu")
    config = avatar_config(preset, steps, ctx.services.settings.torch_threads or None)
    outfits = [row(ctx, Outfit, oid, "outfit") for oid in avatar.outfit_ids]
    scans = [outfit_scans(ctx, o, body, STAGE_TWO_MIN_SCANS) for o in outfits]
    ckpt, resume = ctx.checkpoint()
    templates = []
    for o in outfits:
        if o.template_id is None:
            if avatar.baseline is None:
                raise InputMissingError(f"outfit {o.id} ({o.name}) has no template any more")
            continue
        art = row(ctx, Artefact, o.template_id, f"template of outfit {o.name}")
        templates.append(load_template(local_file(ctx, art.key, f"template of outfit {o.name}")))
    result = avatar_job(
        scans, templates, body, config, avatar.baseline, None, preset, ctx.progress, ckpt, resume_from=resume
    )
    ctx.progress.check_cancelled()
    art = publish_avatar(ctx, avatar, result.avatar, {"steps": result.train.steps_done})
    preview = avatar_preview(ctx, avatar.id, result.avatar)
    return {
        "artefact_id": art.id,
        "outfits": result.avatar.outfit_names,
        "steps": result.train.steps_done,
        "final_loss": result.train.final_loss,
        "train_seconds": round(result.train.seconds, 1),
        "resumed_from_step": ctx.resumed_from,
        **preview,
    }


def run_fit_scan(ctx: JobContext) -> dict[str, Any]:
    from fite_core.avatar.artefact import load_avatar
    from fite_core.jobs import fit_scan_job

    avatar = row(ctx, Avatar, ctx.target_id, "avatar")
    if avatar.artefact_id is None:
        raise InputMissingError(f"avatar {avatar.id} has no trained artefact any more")
    base_art = row(ctx, Artefact, avatar.artefact_id, "avatar artefact")
    scan = row(ctx, Scan, ctx.params["scan_id"], "scan")
    model = load_avatar(local_file(ctx, base_art.key, "the avatar file"))
    data = uploaded_scan(ctx, scan)
    steps = int(ctx.params["steps"]) if ctx.params.get("steps") else None
    name = ctx.params["name"]
    result = fit_scan_job(model, data, ctx.params["outfit"], name, steps, ctx.progress)
    ctx.progress.check_cancelled()
    fitted = result.avatar
    latest = row(ctx, Avatar, avatar.id, "avatar")
    if latest.artefact_id != base_art.id:  # another job changed the avatar meanwhile: add to the newest version
        newest = row(ctx, Artefact, latest.artefact_id, "avatar artefact")
        fitted = load_avatar(local_file(ctx, newest.key, "the avatar file")).with_outfit(result.avatar.outfit(name))
    art = publish_avatar(ctx, avatar, fitted, {})
    return {
        "artefact_id": art.id,
        "outfit": name,
        "outfits": fitted.outfit_names,
        "initial_loss": result.initial_loss,
        "final_loss": result.final_loss,
    }
