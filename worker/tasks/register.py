"""Registration: fits (and, once per subject, the shape) of the scans a subject's owner uploaded without fits.

The job reads the bare scans it was given (those still without a fit), registers them in upload order
with :func:`fite_core.jobs.register_job`, turns each into a FITE scan with its fit (a point set
reconstructed as a closed surface first, recorded in its repairs), stores the new files and then, in
one transaction, points every scan row at its new file (``fit: registered``, residuals kept) and gives
the subject its shape. A job that dies before that transaction leaves every row as it was.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy import select

from api.core.blobs import drop_blob, hold_blobs, release_unreferenced, scan_key
from api.core.bodies import subject_body
from api.core.db.models import Outfit, Scan, ScanFit, Subject
from worker.inputs import local_file, row, subject_model
from worker.runner import InputMissingError, JobContext

if TYPE_CHECKING:
    from fite_core.data.bare_scan import BareScan

log = logging.getLogger(__name__)

SCAN_SAMPLES = 20_000  # points sampled from a reconstructed point scan (as many as an upload's mesh gets)
STAGE = "register.scans"


def within_shape_space(betas: list[float], limit: float | None) -> tuple[list[float], list[int]]:
    """``betas`` clipped to the body's ``[-limit, limit]`` (a subject's betas must lie there, see
    api/core/bodies.py), and the indices that were clipped (``limit`` None: none)."""
    if limit is None:
        return list(betas), []
    clipped = [k for k, b in enumerate(betas) if abs(b) > limit]
    return [max(-limit, min(limit, b)) for b in betas], clipped


def _waiting(ctx: JobContext, subject: Subject, ids: list[str]) -> list[Scan]:
    """The job's scans that still exist and still have no fit, in the job's order."""
    with ctx.services.db.session() as s:
        rows = {
            r.id: r
            for r in s.scalars(select(Scan).join(Outfit).where(Outfit.subject_id == subject.id, Scan.id.in_(ids))).all()
        }
        for r in rows.values():
            s.expunge(r)
    return [rows[i] for i in ids if i in rows and rows[i].fit == ScanFit.NONE.value]


def _subject_has_fits(ctx: JobContext, subject: Subject) -> bool:
    """Whether a scan of the subject already has a fit (its shape is then the subject's as it is)."""
    with ctx.services.db.session() as s:
        found = s.scalars(
            select(Scan.id).join(Outfit).where(Outfit.subject_id == subject.id, Scan.fit != ScanFit.NONE.value)
        ).first()
    return found is not None


def _bare(ctx: JobContext, scan: Scan) -> BareScan:
    from fite_core.data.bare_scan import load_bare_scan

    path = local_file(ctx, scan.key, f"scan {scan.id} ({scan.filename})")
    return load_bare_scan(path, scan.validated_sha256 or scan.sha256)


@dataclasses.dataclass(frozen=True)
class _Fitted:
    """A scan's registered FITE scan, written to scratch and waiting to be stored."""

    scan: Scan  # the bare scan's row, as the job read it
    path: Path
    digest: str
    residuals: dict[str, Any]
    summary: dict[str, Any]
    validated: bool  # its fit passed the check: training jobs need not check it again


def run_register(ctx: JobContext) -> dict[str, Any]:
    from fite_core.data.bare_scan import fitted_scan
    from fite_core.data.scan import file_sha256, save_scan
    from fite_core.errors import InvalidInputError
    from fite_core.jobs import register_config, register_job
    from fite_core.register.inputs import prepare_scan
    from fite_core.template.inputs import FitCheckConfig, check_scan

    t0 = time.perf_counter()
    subject = row(ctx, Subject, ctx.target_id, "subject")
    scans = _waiting(ctx, subject, list(ctx.params.get("scan_ids") or []))
    if not scans:
        raise InputMissingError(f"no scan of subject {subject.id} is waiting for a fit any more (deleted or fitted)")
    steps = int(ctx.params["steps"]) if ctx.params.get("steps") else None
    config = register_config(ctx.params.get("preset", "default"), steps)
    # one shape per subject: fitted only while none is set (betas given at creation, or by a scan's fit)
    shape_fixed = bool(subject.betas) or _subject_has_fits(ctx, subject)
    if shape_fixed:
        config = dataclasses.replace(config, fit_betas=False)
    body = subject_model(ctx, subject)
    bares, prepared = [], []
    for scan in scans:
        ctx.progress.check_cancelled()
        bare = _bare(ctx, scan)
        bares.append(bare)
        prepared.append(
            prepare_scan(
                scan.id,
                bare.points,
                bare.normals,
                config.prep,
                vertices=bare.vertices,
                faces=bare.faces,
                source=scan.filename,
                seed=config.optim.seed,
            )  # fmt: skip
        )
    calibration = ctx.params.get("calibration")
    if calibration is not None and calibration not in {s.id for s in scans}:
        calibration = None  # deleted or fitted since the request: the fit chooses
    outcome = register_job(prepared, body, config, calibration=calibration, progress=ctx.progress)
    result = outcome.result
    betas = None if shape_fixed or result.betas is None else [float(b) for b in result.betas]
    clipped: list[int] = []
    if betas is not None:  # the fit does not bound the shape to the body's range: the subject's must be in it
        betas, clipped = within_shape_space(betas, body.beta_limit)
        if clipped:
            log.warning("registration betas %s beyond the body's limit %s: clipped", clipped, body.beta_limit)
    shaped = body if betas is None else subject_body(ctx.services.settings, subject.body, betas)
    fingerprint = shaped.fingerprint()
    check = FitCheckConfig()
    made: list[_Fitted] = []
    for i, (scan, bare, reg) in enumerate(zip(scans, bares, result.scans, strict=True)):
        ctx.progress.update(STAGE, i, len(scans), message=f"scan {scan.id}")
        ctx.progress.check_cancelled()
        fitted = fitted_scan(
            bare, reg.fit, SCAN_SAMPLES, config.optim.seed, source=scan.filename, progress=ctx.progress
        )
        residuals: dict[str, Any] = {**reg.residual.to_dict(), "calibration": reg.name == result.calibration}
        try:
            check_scan(shaped, fitted.scan, scan.filename, check)
            residuals["fit_check"] = "passed"
        except InvalidInputError as err:  # kept, and validated again (and refused) by a training job
            residuals["fit_check"] = err.problem
        if fitted.interpolated_fraction is not None:
            residuals["interpolated_fraction"] = round(fitted.interpolated_fraction, 4)
        path = save_scan(ctx.scratch / f"{scan.id}.npz", fitted.scan)
        summary = {
            **(scan.summary or {}),
            "vertices": int(len(fitted.scan.vertices)),
            "faces": int(len(fitted.scan.faces)),
            "points": int(len(fitted.scan.points)),
            "repairs": list(fitted.scan.repairs),
        }
        made.append(_Fitted(scan, path, file_sha256(path), residuals, summary, residuals["fit_check"] == "passed"))
    ctx.progress.update(STAGE, len(scans), len(scans), message="storing the fitted scans")
    with ctx.services.db.transaction() as s:  # the references first: no delete takes the files meanwhile
        hold_blobs(s, [scan_key(m.digest) for m in made])
    released: list[str] = []
    try:
        for m in made:
            ctx.services.store.put_file(scan_key(m.digest), m.path, move=True)
        ctx.progress.check_cancelled()
        with ctx.services.db.transaction() as s:
            registered = []
            for m in made:
                live = s.get(Scan, m.scan.id)
                key = scan_key(m.digest)
                if live is None or live.fit != ScanFit.NONE.value or live.key != m.scan.key:
                    drop_blob(s, key)  # deleted or replaced meanwhile: this file is not needed
                    released.append(key)
                    continue
                drop_blob(s, live.key)  # the bare scan's file
                released.append(live.key)
                live.key, live.sha256, live.size = key, m.digest, ctx.services.store.size(key)
                live.validated_sha256 = m.digest if m.validated else None
                live.validated_body = fingerprint if m.validated else None
                live.fit, live.fit_residuals, live.summary = ScanFit.REGISTERED.value, m.residuals, m.summary
                registered.append(m.scan.id)
            if betas is not None:
                live_subject = s.get(Subject, subject.id)
                if live_subject is None:
                    raise InputMissingError(f"subject {subject.id} was deleted while the job ran")
                live_subject.betas, live_subject.body_fingerprint = betas, fingerprint
    except BaseException:
        with ctx.services.db.transaction() as s:  # nothing was pointed at the new files: let them go
            for m in made:
                drop_blob(s, scan_key(m.digest))
        release_unreferenced(ctx.services, [scan_key(m.digest) for m in made])
        raise
    release_unreferenced(ctx.services, released)
    log.info("registered %d scan(s) of subject %s", len(registered), subject.id)
    return {
        "registered": registered,
        "calibration": result.calibration,
        "betas": betas if betas is not None else subject.betas,
        "shape_fitted": betas is not None,
        "betas_clipped": clipped,  # indices of fitted betas beyond the body's beta_limit, clipped to it
        "fit_check_failed": [m.scan.id for m in made if not m.validated and m.scan.id in registered],
        "seconds": round(time.perf_counter() - t0, 1),
    }
