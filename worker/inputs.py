"""Loading a job's inputs by id: rows from the database, files from the store (into the job's
scratch folder in the layout fite_core reads), and the subject's cached skinning field.

Anything that no longer exists raises :class:`InputMissingError` with what is missing.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from api.core.bodies import subject_body
from api.core.db.models import Animation, Artefact, Avatar, Base, Outfit, Scan, ScanFit, Subject
from api.core.storage import StoredObject
from worker.runner import InputMissingError, JobContext

if TYPE_CHECKING:
    from fite_core.avatar.artefact import Avatar as TrainedAvatar
    from fite_core.body.model import BodyModel
    from fite_core.data.pose_sequence import PoseSequence
    from fite_core.data.scan import Scan as FiteScan
    from fite_core.skinning.field import SkinningField
    from fite_core.template.inputs import OutfitScans

log = logging.getLogger(__name__)

T = TypeVar("T", bound=Base)


def row(ctx: JobContext, model: type[T], ident: str, what: str) -> T:
    with ctx.services.db.session() as s:
        obj = s.get(model, ident)
        if obj is None:
            raise InputMissingError(f"{what} {ident} was deleted")
        s.expunge(obj)
        return obj


def local_file(ctx: JobContext, key: str, what: str) -> Path:
    try:
        return ctx.services.store.local_path(key)
    except FileNotFoundError:
        raise InputMissingError(f"{what} is missing from the artefact store ({key})") from None


@dataclass(frozen=True)
class AnimationInputs:
    """What an animation's job (frames or a mesh export) runs on."""

    animation: Animation
    model: TrainedAvatar
    poses: PoseSequence


def animation_inputs(ctx: JobContext, poses_what: str) -> AnimationInputs:
    """The job's animation row, its avatar's trained model and its pose sequence (the uploaded one, named
    ``poses_what`` in the error when it is gone, or the built-in motion)."""
    from fite_core.avatar.artefact import load_avatar
    from fite_core.data import builtin_motion, load_pose_sequence

    ani = row(ctx, Animation, ctx.target_id, "animation")
    avatar = row(ctx, Avatar, ani.avatar_id, "avatar")
    if avatar.artefact_id is None:
        raise InputMissingError(f"avatar {avatar.id} has no trained artefact any more")
    art = row(ctx, Artefact, avatar.artefact_id, "avatar artefact")
    model = load_avatar(local_file(ctx, art.key, "the avatar file"))
    if ani.poses_key:
        seq = load_pose_sequence(local_file(ctx, ani.poses_key, poses_what))
    else:
        seq = builtin_motion(ani.motion)
    return AnimationInputs(ani, model, seq)


def link_into(src: Path, dest: Path) -> None:
    """``dest`` names the file ``src``: a hard link (it outlives the store's name for it: an S3 store's
    cache may evict its copy while the job still reads it), else a symbolic link (another file system)."""
    try:
        os.link(src, dest)
    except OSError:
        os.symlink(src, dest)


@dataclass(frozen=True)
class OutfitFolder:
    """An outfit's training scans linked into the job's scratch folder.

    Attributes:
        path: ``scratch/outfits/NAME`` (its ``train/`` holds the files, as fite_core reads an outfit).
        scans: the file name of each scan row in ``train/``.
    """

    path: Path
    scans: dict[str, Scan]

    def validated(self, body_fingerprint: str) -> dict[str, str]:
        """File name -> digest of the files their upload validated against this body (read after only a
        digest check); the other files (uploaded before migration 0003, or checked on another body) are
        validated by fite_core."""
        return {
            name: scan.validated_sha256
            for name, scan in self.scans.items()
            if scan.validated_sha256 is not None and scan.validated_body == body_fingerprint
        }


def outfit_folder(ctx: JobContext, outfit: Outfit) -> OutfitFolder:
    """``scratch/outfits/NAME/train/*.npz``: the outfit's training scans (links to the store's local files)."""
    with ctx.services.db.session() as s:
        scans = s.scalars(
            select(Scan).where(Scan.outfit_id == outfit.id, Scan.split == "train").order_by(Scan.id)
        ).all()
        for scan in scans:
            s.expunge(scan)
    if not scans:
        raise InputMissingError(f"outfit {outfit.id} ({outfit.name}) has no training scans any more")
    refuse_unfitted(outfit.subject_id, [s for s in scans if s.fit == ScanFit.NONE.value])
    folder = ctx.scratch / "outfits" / outfit.name / "train"
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.iterdir():
        old.unlink()
    names = {}
    for i, scan in enumerate(scans):
        src = local_file(ctx, scan.key, f"scan {scan.id} of outfit {outfit.name}")
        name = f"{i:05d}_{scan.id}.npz"
        link_into(src, folder / name)
        names[name] = scan
    return OutfitFolder(folder.parent, names)


def refuse_unfitted(subject_id: str | None, scans: list[Scan]) -> None:
    """A job's scans without fits (uploaded bare since the job was accepted) refuse the job."""
    from fite_core.errors import InvalidInputError

    if scans:
        route = f"POST /v1/subjects/{subject_id or '{subject_id}'}/registration-jobs"
        raise InvalidInputError(
            f"scan(s) {', '.join(s.id for s in scans[:20])} have no fit yet",
            f"scans with fits (a registration job, {route}, gives them fits)",
        )


def record_validated(ctx: JobContext, folder: OutfitFolder, body_fingerprint: str) -> None:
    """Record on the scans that fite_core has just validated (uploaded before their upload stored a
    validation) the digest of the file it validated and the body, so no later job validates them again."""
    done = set(folder.validated(body_fingerprint))
    pending = {name: scan for name, scan in folder.scans.items() if name not in done}
    if not pending:
        return
    from fite_core.data.scan import file_sha256

    digests = {scan.id: file_sha256(folder.path / "train" / name) for name, scan in pending.items()}
    with ctx.services.db.transaction() as s:
        for scan_id, digest in digests.items():
            live = s.get(Scan, scan_id)
            if live is not None and live.sha256 == digest:  # the file of the row, not a replaced one
                live.validated_sha256, live.validated_body = digest, body_fingerprint
    log.info("recorded the validation of %d scan(s) uploaded before scans kept theirs", len(digests))


def outfit_scans(ctx: JobContext, outfit: Outfit, body: BodyModel, min_scans: int) -> OutfitScans:
    """The outfit's training scans for fite_core: those validated at upload (against ``body``) read after a
    digest check only, the others validated once here (and recorded as validated)."""
    from fite_core.template.inputs import load_outfit_scans

    folder = outfit_folder(ctx, outfit)
    fingerprint = body.fingerprint()
    validated = folder.validated(fingerprint)
    scans = load_outfit_scans(folder.path, body, name=outfit.name, min_scans=min_scans, validated=validated)
    record_validated(ctx, folder, fingerprint)
    return scans


def uploaded_scan(ctx: JobContext, scan: Scan) -> FiteScan:
    """One uploaded scan's file: after a digest check only when its upload validated it, else validated."""
    from fite_core.data import load_scan, load_validated_scan

    path = local_file(ctx, scan.key, f"scan {scan.id}")
    if scan.fit == ScanFit.NONE.value:
        refuse_unfitted(None, [scan])
    if scan.validated_sha256 is not None:
        return load_validated_scan(path, scan.validated_sha256)
    return load_scan(path)


def subject_model(ctx: JobContext, subject: Subject) -> BodyModel:
    return subject_body(ctx.services.settings, subject.body, subject.betas)


def store_artefact(
    ctx: JobContext,
    path: Path,
    key: str,
    *,
    kind: str,
    owner_kind: str,
    owner_id: str,
    filename: str,
    media_type: str = "application/octet-stream",
    meta: dict | None = None,
    cache_key: str | None = None,
) -> Artefact:
    """Put ``path`` in the store (atomically) and record it; a concurrent twin with the same cache key wins
    (and this job's copy, stored under its own key, is deleted: two machines may compute different bytes)."""
    obj: StoredObject = ctx.services.store.put_file(key, path)
    art = Artefact(
        tenant_id=ctx.tenant_id,
        kind=kind,
        owner_kind=owner_kind,
        owner_id=owner_id,
        key=obj.key,
        filename=filename,
        media_type=media_type,
        size=obj.size,
        sha256=obj.sha256,
        cache_key=cache_key,
        job_id=ctx.job_id,
        meta=meta or {},
    )
    try:
        with ctx.services.db.transaction() as s:
            s.add(art)
    except IntegrityError:
        with ctx.services.db.session() as s:
            existing = s.scalars(
                select(Artefact).where(Artefact.tenant_id == ctx.tenant_id, Artefact.cache_key == cache_key)
            ).first()
            if existing is None:
                raise
            s.expunge(existing)
        if existing.key != obj.key:
            ctx.services.store.delete(obj.key)
        return existing
    return art


def skinning_field(ctx: JobContext, subject: Subject, body: BodyModel, resolution: int) -> SkinningField:
    """The subject's diffused skinning field: computed once per tenant, shaped body and resolution (the
    artefact rows are the tenant's own, and so is the stored file, named by body, resolution and job)."""
    from fite_core.jobs import skinning_config, skinning_job
    from fite_core.skinning import load_skinning_field

    cache_key = f"skinning:{body.fingerprint()}:{resolution}"
    with ctx.services.db.session() as s:
        art = s.scalars(
            select(Artefact).where(Artefact.tenant_id == ctx.tenant_id, Artefact.cache_key == cache_key)
        ).first()
    if art is not None and ctx.services.store.exists(art.key):
        log.info("skinning field of body %s at %d³ from the cache", body.fingerprint(), resolution)
        return load_skinning_field(ctx.services.store.local_path(art.key))
    log.info("computing the skinning field of body %s at %d³", body.fingerprint(), resolution)
    field = skinning_job(body, skinning_config(resolution), ctx.progress).field
    path = field.save(ctx.scratch / "skinning.npz", float16=True)
    key = f"skinning/{body.fingerprint()}_{resolution}/{ctx.job_id}.npz"  # per job: a twin never overwrites it
    store_artefact(
        ctx,
        path,
        key,
        kind="skinning",
        owner_kind="subject",
        owner_id=subject.id,
        filename=f"skinning_{resolution}.npz",
        cache_key=cache_key,
        meta={"body_fingerprint": body.fingerprint(), "resolution": resolution},
    )
    return load_skinning_field(path)
