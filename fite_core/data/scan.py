"""FITE scan files (npz, compatible with the reference code).

Keys: ``pose`` (72), ``transl`` (3), ``scan_v`` (V x 3), ``scan_f`` (F x 3, a closed mesh),
``scan_pc`` (N x 3 surface samples), ``scan_n`` (N x 3 unit normals). Dimension legend:
V vertices, F faces, N sampled points.

Scans are also built from a PLY/OBJ mesh plus a fit (:func:`load_scan_from_mesh`), sampling
``scan_pc``/``scan_n`` with :func:`fite_core.data.sampling.sample_surface`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from jaxtyping import Float, Int

from fite_core.atomic import save_npz_atomic
from fite_core.data.fit import BETAS_KEY, SCAN_ARRAY_KEYS, Fit, check_betas, load_fit
from fite_core.data.mesh_io import load_mesh
from fite_core.data.npz import DecompressionBudget, read_npz
from fite_core.data.pointscan import ReconstructConfig, ReconstructedScan, reconstruct_point_scan
from fite_core.data.sampling import NormalMode, sample_surface
from fite_core.data.validate import (
    MeshCheckConfig,
    check_normals,
    check_points_near_mesh,
    check_pose,
    check_transl,
    check_vectors,
    orient_normals,
    validate_mesh,
)
from fite_core.errors import InvalidInputError, ShapeError, ValidatedFileChangedError
from fite_core.progress import NULL_PROGRESS, Progress

SCAN_KEYS = ("pose", "transl", *SCAN_ARRAY_KEYS)
# every key a scan npz may hold: an unknown one refuses the file before anything is inflated
SCAN_ALLOWED_KEYS = (*SCAN_KEYS, BETAS_KEY)
_ACCEPTED = "an npz with keys pose (72), transl (3), scan_v (V x 3), scan_f (F x 3), scan_pc (N x 3), scan_n (N x 3)"


@dataclass(frozen=True, eq=False)
class Scan:
    """One posed scan with its body fit.

    Attributes:
        pose: SMPL axis-angle pose (joint 0 = global orientation).
        transl: body translation, metres.
        vertices: closed scan mesh vertices (``scan_v``), metres, in the posed space.
        faces: scan mesh triangles (``scan_f``).
        points: uniform surface samples (``scan_pc``); :func:`load_scan` keeps the float32 arrays of a
            scan file as they are (no float64 copy of millions of points), other sources give float64.
        normals: unit normals at ``points`` (``scan_n``), float32 or float64 as ``points``.
        repairs: what the loader repaired in the mesh, in words (not saved; empty when nothing was).
    """

    pose: Float[np.ndarray, " 72"]
    transl: Float[np.ndarray, " 3"]
    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    points: Float[np.ndarray, "N 3"]
    normals: Float[np.ndarray, "N 3"]
    repairs: tuple[str, ...] = ()

    def to_npz_dict(self) -> dict[str, np.ndarray]:
        """The arrays of a scan file (float32, int32 faces); arrays already of that dtype are not copied."""
        return {
            "pose": self.pose.astype(np.float32, copy=False),
            "transl": self.transl.astype(np.float32, copy=False),
            "scan_v": self.vertices.astype(np.float32, copy=False),
            "scan_f": self.faces.astype(np.int32, copy=False),
            "scan_pc": self.points.astype(np.float32, copy=False),
            "scan_n": self.normals.astype(np.float32, copy=False),
        }


def save_scan(path: str | Path, scan: Scan) -> Path:
    """Write a scan npz atomically."""
    return save_npz_atomic(path, **scan.to_npz_dict())


@dataclass(frozen=True, eq=False)
class ScanFile:
    """A scan npz as :func:`read_scan_file` read it, in one pass: the validated ``scan`` and the fit's
    optional ``betas`` (the body's shape; None when the file has none)."""

    scan: Scan
    betas: Float[np.ndarray, " S"] | None = None


def load_scan(
    path: str | Path, config: MeshCheckConfig | None = None, budget: DecompressionBudget | None = None
) -> Scan:
    """Read a scan npz (never unpickling) and validate it; raises one :class:`InvalidInputError`.

    Checks: every key present, numbers finite, pose 72 values (radians), transl 3 (metres), the mesh
    (indices in range, not degenerate, a person's size in metres, closed: repaired when that
    provably closes it, see :attr:`Scan.repairs`), unit normals, one normal per point, points on
    the mesh (same units), normals pointing out of the closed mesh (when the repair turned the faces
    outward, normals that agreed with the file's inward faces are flipped with them and the repair says
    so; normals that disagree with the file's mesh are refused, see
    :func:`fite_core.data.validate.orient_normals`). ``config`` relaxes the mesh checks (default:
    :class:`MeshCheckConfig`).

    The points and normals of a float32 file stay float32 and are checked in blocks, so a file costs
    about its own size in memory (plus the mesh in float64). A file holding another key than
    :data:`SCAN_ALLOWED_KEYS` is refused before anything is inflated; ``budget`` bounds what the arrays
    may unpack to (shared by the files of one upload, see :class:`~fite_core.data.npz.DecompressionBudget`).
    """
    return read_scan_file(path, config, budget).scan


def read_scan_file(
    path: str | Path, config: MeshCheckConfig | None = None, budget: DecompressionBudget | None = None
) -> ScanFile:
    """:func:`load_scan`, and the file's optional ``betas`` (checked by
    :func:`~fite_core.data.fit.check_betas`) from the same read of the file."""
    src = str(path)
    keys = (*SCAN_KEYS, BETAS_KEY)
    arrays = read_npz(path, _ACCEPTED, src, keys=keys, allowed=SCAN_ALLOWED_KEYS, budget=budget).arrays
    missing = [k for k in SCAN_KEYS if k not in arrays]
    if missing:
        raise InvalidInputError(f"missing keys {missing} (keys: {sorted(arrays)[:12]})", _ACCEPTED, source=src)
    pose = check_pose(arrays["pose"], src)
    transl = check_transl(arrays["transl"], src)
    mesh = validate_mesh(arrays["scan_v"], arrays["scan_f"], src, config)
    points = check_vectors("scan_pc", arrays.pop("scan_pc"), src, keep_float32=True)
    normals = check_vectors("scan_n", arrays.pop("scan_n"), src, keep_float32=True)
    if points.shape != normals.shape:
        raise ShapeError(f"scan_pc {points.shape} and scan_n {normals.shape} differ", "one normal per point", src)
    check_normals(normals, src, "scan_n normals")
    check_points_near_mesh(points, mesh.vertices, src, "scan_pc points")
    normals, flipped = orient_normals(points, normals, mesh, arrays["scan_v"], arrays["scan_f"], src, "scan_n normals")
    scan = Scan(
        pose=pose,
        transl=transl,
        vertices=mesh.vertices,
        faces=mesh.faces,
        points=points,
        normals=normals,
        repairs=mesh.repairs + flipped,
    )
    betas = arrays.get(BETAS_KEY)
    return ScanFile(scan, None if betas is None else check_betas(betas, src))


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    """The SHA-256 of a file's bytes (hex), read in ``chunk``-byte blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def check_validated_digest(path: str | Path, sha256: str) -> None:
    """Check that the file at ``path`` is the one validated before, whose SHA-256 was ``sha256``.

    Raises:
        ValidatedFileChangedError: its digest is another (it changed since it was validated).
    """
    digest = file_sha256(path)
    if digest != sha256:
        raise ValidatedFileChangedError(
            f"the file's SHA-256 is {digest[:12]}..., not the validated file's {sha256[:12]}...: it changed "
            "after it was validated",
            "the scan file exactly as it was validated (upload it again)",
            source=str(path),
        )


def _float64_or_float32(arr: np.ndarray) -> np.ndarray:
    """As :func:`load_scan` keeps a scan's point arrays: float32 as they are, anything else as float64."""
    return arr if arr.dtype == np.float32 else arr.astype(np.float64, copy=False)


def load_validated_scan(path: str | Path, sha256: str) -> Scan:
    """A scan npz that :func:`load_scan` validated before (an upload's, stored as :func:`save_scan` wrote
    it): checked only to be that very file, by its SHA-256 ``sha256``, then read (never unpickling) into
    the arrays :func:`load_scan` gives for it, without validating or repairing it again.

    Raises:
        ValidatedFileChangedError: the file's digest is not ``sha256`` (it changed since it was validated).
        InvalidInputError: the file is not an npz with the scan's keys (it cannot be one that was validated).
    """
    src = str(path)
    check_validated_digest(path, sha256)
    arrays = read_npz(path, _ACCEPTED, src, keys=SCAN_KEYS, allowed=SCAN_ALLOWED_KEYS).arrays
    missing = [k for k in SCAN_KEYS if k not in arrays]
    if missing:
        raise InvalidInputError(f"missing keys {missing} (keys: {sorted(arrays)[:12]})", _ACCEPTED, source=src)
    return Scan(
        pose=np.asarray(arrays["pose"], np.float64).reshape(-1),
        transl=np.asarray(arrays["transl"], np.float64).reshape(-1),
        vertices=np.asarray(arrays["scan_v"], np.float64),
        faces=np.asarray(arrays["scan_f"]).astype(np.int64),
        points=_float64_or_float32(arrays["scan_pc"]),
        normals=_float64_or_float32(arrays["scan_n"]),
    )


def scan_from_mesh(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    fit: Fit,
    num_points: int,
    seed: int = 0,
    normals: NormalMode = "face",
    config: MeshCheckConfig | None = None,
    source: str | None = None,
) -> Scan:
    """A :class:`Scan` from an in-memory mesh and fit: the mesh is validated (and repaired when that
    provably closes it), then ``num_points`` surface samples with unit normals are drawn (seeded)."""
    mesh = validate_mesh(vertices, faces, source, config)
    samples = sample_surface(mesh.vertices, mesh.faces, num_points, seed=seed, normals=normals)
    return Scan(
        pose=fit.pose,
        transl=fit.transl,
        vertices=mesh.vertices,
        faces=mesh.faces,
        points=samples.points,
        normals=samples.normals,
        repairs=mesh.repairs,
    )


def load_scan_from_mesh(
    mesh_path: str | Path,
    fit: str | Path | Fit,
    num_points: int,
    seed: int = 0,
    normals: NormalMode = "face",
    config: MeshCheckConfig | None = None,
) -> Scan:
    """A :class:`Scan` from a PLY/OBJ mesh file and a fit (a JSON or npz fit file, or a :class:`Fit`
    already read by :func:`~fite_core.data.fit.load_fit`), sampled as :func:`scan_from_mesh` does."""
    mesh = load_mesh(mesh_path, config)
    fit = fit if isinstance(fit, Fit) else load_fit(fit)
    scan = scan_from_mesh(mesh.vertices, mesh.faces, fit, num_points, seed, normals, config, str(mesh_path))
    return replace(scan, repairs=mesh.repairs + scan.repairs)


def scan_from_points(
    points: Float[np.ndarray, "N 3"],
    normals: Float[np.ndarray, "N 3"],
    fit: Fit,
    num_points: int,
    seed: int = 0,
    config: ReconstructConfig | None = None,
    source: str | None = None,
    progress: Progress = NULL_PROGRESS,
) -> Scan:
    """A :class:`Scan` from an oriented point scan (metres, Y up; see
    :func:`fite_core.data.pointscan.to_project_frame`) and its fit: the floor removed, a closed
    surface reconstructed and trimmed (:func:`~fite_core.data.pointscan.reconstruct_point_scan`),
    then sampled as :func:`scan_from_mesh` does; the repairs say what the reconstruction did."""
    rec = reconstruct_point_scan(points, normals, config, source, progress)
    return scan_from_reconstruction(rec, fit, num_points, seed, source)


def scan_from_reconstruction(
    rec: ReconstructedScan, fit: Fit, num_points: int, seed: int = 0, source: str | None = None
) -> Scan:
    """A :class:`Scan` from a point scan already made a closed mesh, sampled as :func:`scan_from_mesh`
    does; the repairs say what the reconstruction did, then what the mesh check repaired."""
    scan = scan_from_mesh(rec.vertices, rec.faces, fit, num_points, seed, source=source)
    return replace(scan, repairs=rec.actions + scan.repairs)
