"""Deleting resources and the files they own (scan blobs and uploaded pose sequences are shared by
content: a blob goes when no scan, or no animation, refers to it any more). Both are counted in the
rows' transaction (api/core/blobs.py): the routes end with :func:`api.core.blobs.commit_and_release`, which
deletes such a file only after the commit and only when no reference is left."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from api.core.blobs import drop_blob
from api.core.db.models import Animation, Artefact, Avatar, Outfit, Scan, Subject
from api.core.services import Services


def _delete_artefacts(services: Services, session: Session, owner_ids: list[str]) -> None:
    if not owner_ids:
        return
    for art in session.scalars(select(Artefact).where(Artefact.owner_id.in_(owner_ids))).all():
        shared = session.scalar(select(func.count()).where(Artefact.key == art.key, Artefact.id != art.id))
        if not shared:
            services.store.delete(art.key)
        session.delete(art)


def delete_scan_blob(services: Services, session: Session, scan: Scan) -> None:
    """Remove ``scan``'s row and its reference to its blob; the blob goes at
    :func:`api.core.blobs.commit_and_release` when no other scan (of any tenant) refers to it."""
    drop_blob(session, scan.key)
    session.delete(scan)


def delete_avatar_files(services: Services, session: Session, avatar: Avatar) -> None:
    animations = session.scalars(select(Animation).where(Animation.avatar_id == avatar.id)).all()
    _delete_artefacts(services, session, [ani.id for ani in animations])  # their exports and previews
    for ani in animations:
        if ani.prefix:
            services.store.delete_prefix(ani.prefix)
        if ani.poses_key:  # uploaded poses are shared by content: the file goes at commit_and_release
            drop_blob(session, ani.poses_key)
        session.delete(ani)
    _delete_artefacts(services, session, [avatar.id])


def delete_outfit_files(services: Services, session: Session, outfit: Outfit) -> None:
    for scan in list(outfit.scans):
        delete_scan_blob(services, session, scan)
    session.flush()
    session.expire(outfit, ["scans"])  # gone already: the outfit's delete cascade must not delete them again
    outfit.template_id = None
    session.flush()
    _delete_artefacts(services, session, [outfit.id])


def delete_subject_files(services: Services, session: Session, subject: Subject) -> None:
    for avatar in session.scalars(select(Avatar).where(Avatar.subject_id == subject.id)).all():
        delete_avatar_files(services, session, avatar)
        session.delete(avatar)
    for outfit in list(subject.outfits):
        delete_outfit_files(services, session, outfit)
    _delete_artefacts(services, session, [subject.id])
