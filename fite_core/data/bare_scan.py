"""Scans without fits ("bare" scans): a closed mesh, or oriented points with no faces, kept until a
registration gives them a fit.

Dimension legend: N points, V mesh vertices, F mesh faces.

A bare scan is read in the units and up axis its owner declares and kept in the project's frame
(metres, Y up, :func:`fite_core.data.pointscan.to_project_frame`), so whatever reads it later
(the registration, the reconstruction) needs no declaration any more. Its file (:func:`save_bare_scan`)
is an npz of ``scan_pc`` / ``scan_n`` (N x 3, the points and unit normals) and, for a mesh,
``scan_v`` / ``scan_f`` (the closed mesh): the keys of a FITE scan npz without the fit.

Once a fit is found, :func:`fitted_scan` makes the FITE :class:`~fite_core.data.scan.Scan` the training
stages read: a mesh with the fit as it is; a point set after the reconstruction of
:func:`~fite_core.data.pointscan.reconstruct_point_scan` (the floor removed, screened Poisson, trimmed),
whose steps become the scan's repairs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float, Int

from fite_core.atomic import save_npz_atomic
from fite_core.data.fit import Fit
from fite_core.data.mesh_io import load_mesh, load_points_ply
from fite_core.data.npz import read_npz
from fite_core.data.pointscan import (
    MIN_SCAN_POINTS,
    ReconstructConfig,
    reconstruct_point_scan,
    to_project_frame,
)
from fite_core.data.sampling import sample_surface
from fite_core.data.scan import Scan, check_validated_digest, scan_from_reconstruction
from fite_core.data.validate import MeshCheckConfig, check_cloud, check_faces, check_person_size, check_vectors
from fite_core.errors import InvalidInputError
from fite_core.progress import NULL_PROGRESS, Progress

BARE_MESH_KEYS = ("scan_v", "scan_f")
BARE_POINT_KEYS = ("scan_pc", "scan_n")
BARE_KEYS = (*BARE_POINT_KEYS, *BARE_MESH_KEYS)
BARE_ACCEPTED = (
    "a closed PLY/OBJ mesh, or a PLY of points with normals (x y z nx ny nz, no faces, at least "
    f"{MIN_SCAN_POINTS:,} points), of one person in the declared units (m, cm or mm) and up axis (y or z)"
)
_FILE_ACCEPTED = "an npz with keys scan_pc (N x 3), scan_n (N x 3) and, for a mesh, scan_v (V x 3), scan_f (F x 3)"
# the units are the owner's to declare: the file is read as it is (closed, repaired when that provably
# closes it), then converted, then its size checked in metres
_READ_AS_IS = MeshCheckConfig(check_units=False)


@dataclass(frozen=True, eq=False)
class BareScan:
    """A scan without a fit, in the project's frame (metres, Y up).

    Attributes:
        points: surface points (a mesh's uniform samples, or the point set as it was given).
        normals: unit normals at ``points``.
        vertices: the closed mesh's vertices (``None`` for a point set).
        faces: the closed mesh's triangles (``None`` for a point set).
        repairs: what reading it repaired, in words (not saved).
    """

    points: Float[np.ndarray, "N 3"]
    normals: Float[np.ndarray, "N 3"]
    vertices: Float[np.ndarray, "V 3"] | None = None
    faces: Int[np.ndarray, "F 3"] | None = None
    repairs: tuple[str, ...] = ()

    @property
    def is_mesh(self) -> bool:
        return self.vertices is not None and self.faces is not None

    @property
    def kind(self) -> str:
        """``"mesh"`` or ``"points"``."""
        return "mesh" if self.is_mesh else "points"

    def to_npz_dict(self) -> dict[str, np.ndarray]:
        out = {
            "scan_pc": self.points.astype(np.float32, copy=False),
            "scan_n": self.normals.astype(np.float32, copy=False),
        }
        if self.vertices is not None and self.faces is not None:
            out["scan_v"] = self.vertices.astype(np.float32, copy=False)
            out["scan_f"] = self.faces.astype(np.int32, copy=False)
        return out


def read_bare_scan(path: str | Path, num_points: int, units: str = "m", up: str = "y", seed: int = 0) -> BareScan:
    """A PLY/OBJ mesh (closed, or repaired when that provably closes it) or a PLY point set with normals,
    read in ``units`` with ``up`` as its up axis; a mesh gets ``num_points`` seeded surface samples.
    Raises one :class:`InvalidInputError` naming the file (a person's size is checked after the
    conversion: the message says when the declared units look wrong)."""
    path = Path(path)
    source = str(path)
    to_project_frame(np.zeros((1, 3)), np.zeros((1, 3)), units, up)  # the declaration first: a clear error
    try:
        mesh = load_mesh(path, _READ_AS_IS)
    except InvalidInputError as mesh_error:
        if path.suffix.lower() != ".ply":
            raise
        try:
            cloud = load_points_ply(path)
        except InvalidInputError:
            raise mesh_error from None
        return _bare_points(cloud.points, cloud.normals, units, up, source)
    vertices, _ = to_project_frame(mesh.vertices, np.zeros_like(mesh.vertices), units, up)
    _check_size(vertices, units, source, "mesh")
    samples = sample_surface(vertices, mesh.faces, num_points, seed=seed)
    return BareScan(samples.points, samples.normals, vertices, mesh.faces, mesh.repairs)


def _bare_points(
    points: Float[np.ndarray, "N 3"], normals: Float[np.ndarray, "N 3"], units: str, up: str, source: str
) -> BareScan:
    p, n = to_project_frame(points, normals, units, up)
    checked = check_cloud(p, n, source)
    if len(checked.points) < MIN_SCAN_POINTS:
        raise InvalidInputError(f"{len(checked.points)} points", BARE_ACCEPTED, source)
    _check_size(checked.points, units, source, "point set")
    return BareScan(checked.points, checked.normals)


def _check_size(points: Float[np.ndarray, "N 3"], units: str, source: str, what: str) -> None:
    try:
        check_person_size(points, source, what)
    except InvalidInputError as err:
        raise InvalidInputError(
            f"{err.problem}, read as {units}", f"{err.accepted}, once read in the declared units (m, cm or mm)", source
        ) from None


def save_bare_scan(path: str | Path, scan: BareScan) -> Path:
    """Write a bare scan's npz atomically."""
    return save_npz_atomic(path, **scan.to_npz_dict())


def load_bare_scan(path: str | Path, sha256: str) -> BareScan:
    """A bare scan file :func:`save_bare_scan` wrote after :func:`read_bare_scan` validated it: checked only
    to be that very file (by its SHA-256), then read (never unpickling, only :data:`BARE_KEYS`).

    Raises:
        ValidatedFileChangedError: the file's digest is not ``sha256``.
        InvalidInputError: the file is not a bare scan's npz.
    """
    src = str(path)
    check_validated_digest(path, sha256)
    arrays = read_npz(path, _FILE_ACCEPTED, src, keys=BARE_KEYS, allowed=BARE_KEYS).arrays
    if any(k not in arrays for k in BARE_POINT_KEYS) or (set(BARE_MESH_KEYS) & set(arrays)) not in (
        set(),
        set(BARE_MESH_KEYS),
    ):
        raise InvalidInputError(f"keys {sorted(arrays)}", _FILE_ACCEPTED, source=src)
    points = check_vectors("scan_pc", arrays["scan_pc"], src)
    normals = check_vectors("scan_n", arrays["scan_n"], src)
    if "scan_v" not in arrays:
        return BareScan(points, normals)
    vertices = check_vectors("scan_v", arrays["scan_v"], src)
    return BareScan(points, normals, vertices, check_faces(arrays["scan_f"], len(vertices), src).astype(np.int64))


@dataclass(frozen=True, eq=False)
class FittedScan:
    """A bare scan made a FITE scan with its fit: ``scan`` (whose repairs include the reconstruction's
    steps, for a point set) and the reconstruction's interpolated share (``None`` for a mesh)."""

    scan: Scan
    interpolated_fraction: float | None = None


def fitted_scan(
    bare: BareScan,
    fit: Fit,
    num_points: int,
    seed: int = 0,
    config: ReconstructConfig | None = None,
    source: str | None = None,
    progress: Progress = NULL_PROGRESS,
) -> FittedScan:
    """The FITE scan of ``bare`` with ``fit``: a mesh as it is (its samples kept), a point set reconstructed
    as a closed mesh first (:func:`~fite_core.data.pointscan.reconstruct_point_scan`), then sampled with
    ``num_points`` points (seeded)."""
    if bare.vertices is not None and bare.faces is not None:
        scan = Scan(
            pose=np.asarray(fit.pose, np.float64),
            transl=np.asarray(fit.transl, np.float64),
            vertices=np.asarray(bare.vertices, np.float64),
            faces=np.asarray(bare.faces, np.int64),
            points=bare.points,
            normals=bare.normals,
            repairs=bare.repairs,
        )
        return FittedScan(scan)
    rec = reconstruct_point_scan(bare.points, bare.normals, config, source, progress)
    scan = scan_from_reconstruction(rec, fit, num_points, seed, source)
    return FittedScan(scan, rec.interpolated_fraction)


__all__ = [
    "BARE_ACCEPTED",
    "BareScan",
    "FittedScan",
    "fitted_scan",
    "load_bare_scan",
    "read_bare_scan",
    "save_bare_scan",
]
