"""Scans of an outfit: uploads (validated by fite_core.data before anything is kept), listing, deletion."""

from __future__ import annotations

import tempfile
from pathlib import Path

from fastapi import Request, Response
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from api.core.blobs import commit_and_release, hold_blobs
from api.core.bodies import subject_body
from api.core.db.models import Outfit, Scan
from api.core.services import Services
from api.core.storage import file_sha256
from api.http.caps import check_storage
from api.http.deps import ServicesDep, SessionDep, TenantDep, get_outfit, get_scan, tenant_router
from api.http.errors import ApiError
from api.http.pagination import LimitQuery, OffsetQuery, paginate
from api.http.resources import delete_scan_blob
from api.http.scan_intake import ACCEPTED, IntakeScan, check_against_body, read_scans
from api.http.schemas.common import Page, problems
from api.http.schemas.outfits import ScanOut, ScanUploadOut
from api.http.uploads import receive_form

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
                        "mesh": {"type": "string", "format": "binary", "description": ".ply or .obj (with fit)"},
                        "fit": {"type": "string", "format": "binary", "description": ".json or .npz (with mesh)"},
                        "split": {"type": "string", "enum": list(SPLITS), "default": "train"},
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
        created_at=scan.created_at,
    )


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


def scan_key(digest: str) -> str:
    """The store key of a normalised scan npz of sha256 ``digest`` (content-addressed, shared by tenants)."""
    return f"scans/{digest[:2]}/{digest}.npz"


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
    "FITE_TENANT_MAX_STORAGE_MB).",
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
        text_fields=("split",),
    )
    try:
        split = form.fields.get("split", "train")
        if split not in SPLITS:
            raise ApiError(422, f"split {split!r}", "train or test")
        files = {name: (f.path, f.filename) for name, f in form.files.items()}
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
