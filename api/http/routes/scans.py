"""Scans of an outfit: uploads (validated by fite_core.data before anything is kept), listing, deletion."""

from __future__ import annotations

import tempfile
from pathlib import Path

from fastapi import Request, Response
from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from api.core.blobs import commit_and_release, hold_blobs, scan_key
from api.core.bodies import subject_body
from api.core.db.models import Outfit, Scan, ScanFit, Tenant
from api.core.services import Services
from api.core.storage import file_sha256
from api.http.caps import check_storage
from api.http.deps import ServicesDep, SessionDep, TenantDep, get_outfit, get_scan, tenant_router
from api.http.errors import ApiError
from api.http.pagination import LimitQuery, OffsetQuery, paginate
from api.http.resources import delete_scan_blob
from api.http.scan_intake import (
    ACCEPTED,
    UNITS,
    UP_AXES,
    IntakeBare,
    IntakeScan,
    check_against_body,
    is_bare,
    read_bare,
    read_scans,
)
from api.http.schemas.common import Page, problems
from api.http.schemas.outfits import ScanOut, ScanUploadOut
from api.http.uploads import ReceivedForm, receive_form

router = tenant_router(tags=["scans"])

SPLITS = ("train", "test")
UPLOAD_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "file": {"type": "string", "format": "binary", "description": "scan .npz or .zip of them"},
                        "mesh": {
                            "type": "string",
                            "format": "binary",
                            "description": ".ply or .obj, with fit; alone: a scan without a fit (a closed mesh, "
                            "or a .ply of points with normals and no faces)",
                        },
                        "fit": {"type": "string", "format": "binary", "description": ".json or .npz (with mesh)"},
                        "split": {"type": "string", "enum": list(SPLITS), "default": "train"},
                        "units": {
                            "type": "string",
                            "enum": list(UNITS),
                            "default": "m",
                            "description": "of a mesh sent without a fit",
                        },
                        "up": {
                            "type": "string",
                            "enum": list(UP_AXES),
                            "default": "y",
                            "description": "the up axis of a mesh sent without a fit",
                        },
                    },
                }
            }
        },
    }
}


def scan_out(scan: Scan) -> ScanOut:
    return ScanOut(
        id=scan.id,
        outfit_id=scan.outfit_id,
        split=scan.split,
        filename=scan.filename,
        sha256=scan.sha256,
        size=scan.size,
        summary=scan.summary or {},
        fit=scan.fit,
        residuals=scan.fit_residuals,
        created_at=scan.created_at,
    )


def _bare_summary(item: IntakeBare, units: str, up: str) -> dict:
    scan = item.scan
    return {
        "kind": scan.kind,
        "vertices": 0 if scan.vertices is None else int(len(scan.vertices)),
        "faces": 0 if scan.faces is None else int(len(scan.faces)),
        "points": int(len(scan.points)),
        "repairs": list(scan.repairs),
        "units": units,
        "up": up,
    }


def _validate_bare(form_files: dict, units: str, up: str, workdir: Path) -> tuple[IntakeBare, Path]:
    """A scan without a fit, validated and written as a bare scan npz (nothing is stored yet)."""
    from fite_core.data.bare_scan import save_bare_scan

    item = read_bare(form_files, units, up)
    return item, save_bare_scan(workdir / "bare.npz", item.scan)


def _summary(item: IntakeScan) -> dict:
    return {
        "vertices": int(len(item.scan.vertices)),
        "faces": int(len(item.scan.faces)),
        "points": int(len(item.scan.points)),
        "repairs": list(item.scan.repairs),
    }


def _validate(
    services: Services, outfit: Outfit, form_files: dict, workdir: Path
) -> tuple[list[tuple[IntakeScan, Path]], str]:
    """Validate everything first and write the normalised npz files (nothing is stored yet); also the
    fingerprint of the body the fits were checked against."""
    from fite_core.data import save_scan

    subject = outfit.subject
    items = read_scans(form_files, workdir, services.settings.upload_limit_bytes, subject.betas)
    body = check_against_body(subject_body(services.settings, subject.body, subject.betas), items)
    return [(item, save_scan(workdir / f"normalised_{i}.npz", item.scan)) for i, item in enumerate(items)], body


def _store(services: Services, keyed: list[tuple[IntakeScan, Path, str]]) -> list[tuple]:
    """Put the normalised npz files in the store under their keys; returns (item, stored) pairs."""
    return [(item, services.store.put_file(key, path, move=True)) for item, path, key in keyed]


@router.post(
    "/v1/outfits/{outfit_id}/scans",
    operation_id="uploadScans",
    status_code=201,
    response_model=ScanUploadOut,
    responses=problems(400, 404, 413, 415, 422, 507),
    openapi_extra=UPLOAD_DOC,
    description=f"Upload one scan, or a zip of scan frames. Accepted: {ACCEPTED}. Nothing is kept when any part "
    "is refused, nor when the normalised scans would take the tenant over its storage cap (413, "
    "FITE_TENANT_MAX_STORAGE_MB). A scan sent without a fit is stored with fit 'none' (a point set is "
    "reconstructed later, by the registration job, not during the upload).",
)
async def upload_scans(
    outfit_id: str, request: Request, services: ServicesDep, session: SessionDep, tenant: TenantDep
) -> ScanUploadOut:
    outfit = get_outfit(session, tenant, outfit_id)
    services.settings.upload_dir.mkdir(parents=True, exist_ok=True)
    form = await receive_form(
        request,
        services.settings.upload_dir,
        limit_bytes=services.settings.upload_limit_bytes,
        file_fields=("file", "mesh", "fit"),
        text_fields=("split", "units", "up"),
    )
    try:
        split = form.fields.get("split", "train")
        if split not in SPLITS:
            raise ApiError(422, f"split {split!r}", "train or test")
        files = {name: (f.path, f.filename) for name, f in form.files.items()}
        if is_bare(files):
            return await _upload_bare(services, session, tenant, outfit, split, files, form)
        declared = sorted({"units", "up"} & set(form.fields))
        if declared:
            raise ApiError(
                422, f"{declared} sent with a fit", "'units' and 'up' only with a mesh sent alone (without a fit)"
            )
        with tempfile.TemporaryDirectory(dir=form.directory) as work:
            normalised, body = await run_in_threadpool(_validate, services, outfit, files, Path(work))
            check_storage(session, tenant, sum(p.stat().st_size for _, p in normalised), services.settings)
            keyed = [(item, path, scan_key(file_sha256(path))) for item, path in normalised]
            hold_blobs(session, [key for _, _, key in keyed])  # before the files: no delete takes them meanwhile
            stored = await run_in_threadpool(_store, services, keyed)
    finally:
        form.cleanup()
    rows = []
    for item, obj in stored:
        row = Scan(
            outfit_id=outfit.id,
            split=split,
            key=obj.key,
            sha256=obj.sha256,
            size=obj.size,
            filename=item.filename,
            summary=_summary(item),
            validated_sha256=obj.sha256,  # the normalised file, as validated: jobs check only this digest
            validated_body=body,
        )
        session.add(row)
        rows.append(row)
    session.commit()
    return ScanUploadOut(scans=[scan_out(r) for r in rows])


async def _upload_bare(
    services: Services, session: Session, tenant: Tenant, outfit: Outfit, split: str, files: dict, form: ReceivedForm
) -> ScanUploadOut:
    """Store a scan sent without a fit (fit 'none'); the caller cleans the form up."""
    units, up = form.fields.get("units", "m"), form.fields.get("up", "y")
    with tempfile.TemporaryDirectory(dir=form.directory) as work:
        item, path = await run_in_threadpool(_validate_bare, files, units, up, Path(work))
        check_storage(session, tenant, path.stat().st_size, services.settings)
        key = scan_key(file_sha256(path))
        hold_blobs(session, [key])  # before the file: no delete takes it meanwhile
        ((_, obj),) = await run_in_threadpool(_store, services, [(item, path, key)])
    row = Scan(
        outfit_id=outfit.id,
        split=split,
        key=obj.key,
        sha256=obj.sha256,
        size=obj.size,
        filename=item.filename,
        summary=_bare_summary(item, units, up),
        validated_sha256=obj.sha256,  # the bare scan file as validated (fite_core.data.bare_scan)
        validated_body=None,  # no fit: checked against no body
        fit=ScanFit.NONE.value,
    )
    session.add(row)
    session.commit()
    return ScanUploadOut(scans=[scan_out(row)])


@router.get(
    "/v1/outfits/{outfit_id}/scans",
    operation_id="listScans",
    response_model=Page[ScanOut],
    responses=problems(404, 422),
)
def list_scans(
    outfit_id: str,
    session: SessionDep,
    tenant: TenantDep,
    split: str | None = None,
    limit: LimitQuery = 50,
    offset: OffsetQuery = 0,
) -> Page[ScanOut]:
    get_outfit(session, tenant, outfit_id)
    stmt = select(Scan).where(Scan.outfit_id == outfit_id)
    if split is not None:
        if split not in SPLITS:
            raise ApiError(422, f"split {split!r}", "train or test")
        stmt = stmt.where(Scan.split == split)
    return paginate(session, stmt.order_by(Scan.created_at.desc(), Scan.id), limit, offset, scan_out)


@router.get("/v1/scans/{scan_id}", operation_id="getScan", response_model=ScanOut, responses=problems(404))
def read_scan(scan_id: str, session: SessionDep, tenant: TenantDep) -> ScanOut:
    return scan_out(get_scan(session, tenant, scan_id))


@router.delete("/v1/scans/{scan_id}", operation_id="deleteScan", status_code=204, responses=problems(404))
def delete_scan(scan_id: str, services: ServicesDep, session: SessionDep, tenant: TenantDep) -> Response:
    delete_scan_blob(services, session, get_scan(session, tenant, scan_id))
    commit_and_release(services, session)
    return Response(status_code=204)
