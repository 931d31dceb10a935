"""From an upload to validated FITE scans: a scan npz, a zip of scan npz frames, or a PLY/OBJ mesh
plus its fit (JSON or npz). Everything is read by fite_core.data (never unpickling) and checked
against the subject's body (closed mesh, the fit matches the body, betas agree) before anything
is kept. A mesh sent without a fit (or a PLY of points with normals, no faces) is read in its
declared units and up axis and kept as a bare scan (:func:`read_bare`) until a registration job fits it.

Decompression is bounded: a scan npz holding keys other than a scan's is refused before anything is
inflated; every zip member (of the upload's zip, and of each npz in it) is held to
fite_core.data.npz's ratio cap; and the arrays of all the upload's scans share one
:class:`~fite_core.data.npz.DecompressionBudget` of :data:`BUDGET_FACTOR` times the upload limit."""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from api.core.bodies import check_fit_betas
from api.http.errors import ApiError

if TYPE_CHECKING:
    from fite_core.body.model import BodyModel
    from fite_core.data.bare_scan import BareScan
    from fite_core.data.npz import DecompressionBudget
    from fite_core.data.scan import Scan

MESH_POINTS = 20_000  # surface samples drawn from an uploaded mesh (as many as `fite synth` scans have)
MAX_ZIP_MEMBERS = 1000
BUDGET_FACTOR = 4  # an upload's scans may unpack to this many times the upload limit, in all
ACCEPTED = (
    "multipart/form-data with 'file': a FITE scan .npz (pose, transl, scan_v, scan_f, scan_pc, scan_n) or a .zip "
    "of such .npz frames; or 'mesh' (.ply/.obj) with 'fit' (.json {\"pose\": [72], \"transl\": [3]} or .npz); "
    "or 'mesh' alone (a closed .ply/.obj, or a .ply of points with normals and no faces) with optional 'units' "
    "(m, cm, mm) and 'up' (y, z): kept without a fit until a registration job fits it"
)
UNITS = ("m", "cm", "mm")
UP_AXES = ("y", "z")


@dataclass(frozen=True)
class IntakeScan:
    filename: str
    scan: Scan


@dataclass(frozen=True)
class IntakeBare:
    """A scan sent without a fit, read in its declared units and up axis (metres, Y up)."""

    filename: str
    scan: BareScan


def is_bare(files: dict[str, tuple[Path, str]]) -> bool:
    """The upload is a mesh (or point set) alone: a scan without a fit."""
    return set(files) == {"mesh"}


def read_bare(files: dict[str, tuple[Path, str]], units: str, up: str) -> IntakeBare:
    """The bare scan of an upload of ``mesh`` alone; 422 naming the client's file and what is accepted."""
    from fite_core.data.bare_scan import BARE_ACCEPTED, read_bare_scan
    from fite_core.errors import InvalidInputError

    if units not in UNITS:
        raise ApiError(422, f"units {units!r}", " | ".join(UNITS))
    if up not in UP_AXES:
        raise ApiError(422, f"up {up!r}", " | ".join(UP_AXES))
    path, name = files["mesh"]
    path = _with_suffix(path, name, (".ply", ".obj"), "mesh")
    try:
        return IntakeBare(name, read_bare_scan(path, MESH_POINTS, units, up))
    except InvalidInputError as err:
        accepted = err.accepted if "units" in err.accepted else f"{err.accepted} ({BARE_ACCEPTED})"
        raise ApiError(422, f"{name}: {err.problem}", accepted) from None


def _with_suffix(path: Path, filename: str, allowed: tuple[str, ...], field: str) -> Path:
    suffix = Path(filename).suffix.lower()
    if suffix not in allowed:
        raise ApiError(422, f"{field} {filename!r} has type {suffix or '(no suffix)'!r}", ACCEPTED)
    target = path.with_name(f"{field}{suffix}")
    os.replace(path, target)
    return target


def _zip_members(archive: zipfile.ZipFile, limit_bytes: int) -> list[zipfile.ZipInfo]:
    from fite_core.data.npz import check_ratio
    from fite_core.data.zips import check_member_names
    from fite_core.errors import InvalidInputError

    try:
        check_member_names(archive, ACCEPTED, None)
        for info in archive.infolist():
            check_ratio(info, ACCEPTED, None)
    except InvalidInputError as err:
        raise ApiError(422, err.problem, err.accepted) from None
    members = [
        m
        for m in archive.infolist()
        if not m.is_dir() and not m.filename.startswith("__MACOSX/") and not Path(m.filename).name.startswith(".")
    ]
    bad = [m.filename for m in members if not m.filename.lower().endswith(".npz")]
    if bad:
        raise ApiError(422, f"the zip holds files that are not .npz scans: {bad[:5]}", ACCEPTED)
    if not members:
        raise ApiError(422, "the zip holds no .npz scan files", ACCEPTED)
    if len(members) > MAX_ZIP_MEMBERS:
        raise ApiError(413, f"the zip holds {len(members)} files", f"at most {MAX_ZIP_MEMBERS} scans per zip")
    total = sum(m.file_size for m in members)
    if total > BUDGET_FACTOR * limit_bytes:
        raise ApiError(
            413, f"the zip unpacks to {total} bytes", f"at most {BUDGET_FACTOR * limit_bytes} bytes unpacked"
        )
    return members


def _zip_scans(
    path: Path, workdir: Path, limit_bytes: int, subject_betas: list[float] | None, budget: DecompressionBudget
) -> list[IntakeScan]:
    from fite_core.data import read_scan_file
    from fite_core.errors import InvalidInputError, is_disk_full

    try:
        archive = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as err:
        raise ApiError(422, f"cannot be read as a zip archive ({err})", ACCEPTED) from None
    out = []
    with archive:
        members = _zip_members(archive, limit_bytes)
        for i, m in enumerate(sorted(members, key=lambda m: m.filename)):
            tmp = workdir / f"member_{i}.npz"
            try:
                with archive.open(m) as src, open(tmp, "wb") as dst:
                    while chunk := src.read(1 << 20):
                        dst.write(chunk)
            except (OSError, zipfile.BadZipFile, RuntimeError) as err:
                if is_disk_full(err):  # the service's volume, not the member: 507 (api/http/errors.py)
                    raise
                raise ApiError(422, f"{m.filename}: cannot be extracted ({err})", ACCEPTED) from None
            try:
                read = read_scan_file(tmp, budget=budget)  # the scan and its betas, in one read
            except InvalidInputError as err:
                raise ApiError(422, f"{m.filename}: {err.problem}", err.accepted) from None
            check_fit_betas(subject_betas, read.betas, m.filename)
            out.append(IntakeScan(Path(m.filename).name, read.scan))
            tmp.unlink()
    return out


def read_scans(
    files: dict[str, tuple[Path, str]], workdir: Path, limit_bytes: int, subject_betas: list[float] | None
) -> list[IntakeScan]:
    """The scans of an upload (``files``: field -> (path, client file name)); 422 naming what is wrong
    (with the client's file names, never the server's paths)."""
    from fite_core.errors import InvalidInputError

    try:
        return _read_scans(files, workdir, limit_bytes, subject_betas)
    except InvalidInputError as err:
        field = Path(err.source).stem if err.source else ""  # uploads are renamed to FIELD.suffix
        label = files[field][1] if field in files else ", ".join(n for _, n in files.values())
        raise ApiError(422, f"{label}: {err.problem}", err.accepted) from None


def _read_scans(
    files: dict[str, tuple[Path, str]], workdir: Path, limit_bytes: int, subject_betas: list[float] | None
) -> list[IntakeScan]:
    from fite_core.data import load_fit, load_scan_from_mesh, read_scan_file
    from fite_core.data.npz import DecompressionBudget

    budget = DecompressionBudget(BUDGET_FACTOR * limit_bytes)  # every scan of this upload together

    if "file" in files and ("mesh" in files or "fit" in files):
        raise ApiError(422, "both 'file' and 'mesh'/'fit' were sent", ACCEPTED)
    if "file" in files:
        path, name = files["file"]
        path = _with_suffix(path, name, (".npz", ".zip"), "file")
        if path.suffix == ".zip":
            return _zip_scans(path, workdir, limit_bytes, subject_betas, budget)
        read = read_scan_file(path, budget=budget)  # the scan and its betas, in one read
        check_fit_betas(subject_betas, read.betas, name)
        return [IntakeScan(name, read.scan)]
    if "mesh" in files and "fit" in files:
        mesh_path, mesh_name = files["mesh"]
        fit_path, fit_name = files["fit"]
        mesh_path = _with_suffix(mesh_path, mesh_name, (".ply", ".obj"), "mesh")
        fit_path = _with_suffix(fit_path, fit_name, (".json", ".npz"), "fit")
        fit = load_fit(fit_path)  # pose, translation and betas, in one read
        check_fit_betas(subject_betas, fit.betas, fit_name)
        return [IntakeScan(mesh_name, load_scan_from_mesh(mesh_path, fit, MESH_POINTS))]
    sent = sorted(files) or "nothing"
    raise ApiError(422, f"the upload holds {sent}", ACCEPTED)


def check_against_body(body: BodyModel, scans: list[IntakeScan]) -> str:
    """Closed meshes whose fits put the scan on the subject's body (fite_core's stage-one check); returns
    the body's fingerprint (stored with each scan: its jobs do not check it again)."""
    from fite_core.template.inputs import FitCheckConfig, check_scan

    config = FitCheckConfig()
    for item in scans:
        check_scan(body, item.scan, item.filename, config)
    return body.fingerprint()
