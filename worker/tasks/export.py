"""Mesh exports of animations (fite_core.export) and the PNG previews the avatar and animation jobs
leave behind: all kept as artefacts (kind ``export`` / ``preview``)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from api.core.db.models import Animation, Artefact
from worker.inputs import animation_inputs, store_artefact
from worker.runner import InputMissingError, JobContext

if TYPE_CHECKING:
    import numpy as np
    from jaxtyping import Float, UInt8

    from fite_core.avatar.artefact import Avatar as TrainedAvatar

log = logging.getLogger(__name__)

EXPORT_KIND = "export"
PREVIEW_KIND = "preview"
PNG = "image/png"
BATCH = 8


def run_export(ctx: JobContext) -> dict[str, Any]:
    """The export job: the animation's poses through the avatar, written in the requested format."""
    import torch

    from fite_core.export import export_format
    from fite_core.jobs import ExportConfig, export_job

    torch.set_num_threads(ctx.services.settings.animate_torch_threads)
    spec = export_format(str(ctx.params.get("format")))
    inputs = animation_inputs(ctx, "the animation's pose sequence")
    ani, model, seq = inputs.animation, inputs.model, inputs.poses
    fps = float(ani.fps or seq.fps)
    normals = bool(ctx.params.get("normals", True))
    path = ctx.scratch / f"export{spec.suffix}"
    config = ExportConfig(spec.name, ani.method, normals, fps, BATCH)
    result = export_job(model, ani.outfit, seq, path, config, ctx.progress)
    ctx.progress.check_cancelled()
    meta = {
        "format": spec.name,
        "frames": result.frames,
        "vertices": result.vertices,
        "faces": result.faces,
        "method": ani.method,
        "outfit": ani.outfit,
        "fps": fps,
        "seconds": round(result.seconds, 2),
    }
    key = f"animations/{ani.id}/exports/{ctx.job_id}{spec.suffix}"
    stored = store_artefact(
        ctx,
        result.path,
        key,
        kind=EXPORT_KIND,
        owner_kind="animation",
        owner_id=ani.id,
        filename=f"{ani.id}_{spec.name}{spec.suffix}",
        media_type=spec.media_type,
        meta=meta,
    )
    with ctx.services.db.transaction() as s:
        gone = s.get(Animation, ani.id) is None
        if gone:  # deleted while the export ran: leave nothing behind (committed before the error)
            s.delete(s.get(Artefact, stored.id))
    if gone:
        ctx.services.store.delete(key)
        raise InputMissingError(f"animation {ani.id} was deleted while it was exported")
    return {"artefact_id": stored.id, "size": stored.size, **meta}


def store_preview(
    ctx: JobContext, image: UInt8[np.ndarray, "H W 3"], key: str, owner_kind: str, owner_id: str, meta: dict
) -> Artefact:
    """Store a rendered picture (uint8 H x W x 3) as the owner's ``preview`` artefact."""
    from fite_core.export.preview import save_png

    path = save_png(ctx.scratch / "preview.png", image)
    return store_artefact(
        ctx,
        path,
        key,
        kind=PREVIEW_KIND,
        owner_kind=owner_kind,
        owner_id=owner_id,
        filename=f"{owner_id}_preview.png",
        media_type=PNG,
        meta=meta,
    )


def _safely(what: str, make: Callable[[], Artefact]) -> dict[str, Any]:
    """A preview is a picture for people, not part of the result: a failure is logged and reported in the
    job's result (``preview_error``), never fails the job."""
    from fite_core.errors import CancelledError

    try:
        art = make()
    except CancelledError:
        raise
    except Exception as err:  # OSMesa missing, a degenerate mesh, ...: the job's real work is done
        log.warning("no preview of %s: %s: %s", what, type(err).__name__, err)
        return {"preview_error": f"{type(err).__name__}: {err}"[:500]}
    return {"preview_id": art.id}


def avatar_preview(ctx: JobContext, avatar_id: str, model: TrainedAvatar) -> dict[str, Any]:
    """The avatar's first outfit decoded in the canonical pose, shaded (one forward pass and one picture)."""

    def make() -> Artefact:
        from fite_core.jobs import preview_job

        drawn = preview_job(model)
        meta = {"outfit": drawn.outfit, "pose": "canonical", "vertices": drawn.vertices}
        key = f"avatars/{avatar_id}/{ctx.job_id}_preview.png"
        return store_preview(ctx, drawn.image, key, "avatar", avatar_id, meta)

    return _safely(f"avatar {avatar_id}", make)


def animation_preview(
    ctx: JobContext, animation_id: str, points: Float[np.ndarray, "N 3"], normals: Float[np.ndarray, "N 3"]
) -> dict[str, Any]:
    """The animation's first frame: its points coloured by normal."""

    def make() -> Artefact:
        from fite_core.export.preview import render_points

        image = render_points(points, normals)
        key = f"animations/{animation_id}/preview.png"
        return store_preview(ctx, image, key, "animation", animation_id, {"frame": 0, "points": int(len(points))})

    return _safely(f"animation {animation_id}", make)
