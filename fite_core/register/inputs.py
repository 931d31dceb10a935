"""Scans to register: meshes (PLY/OBJ), point sets with normals (PLY), FITE scan npz files.

Dimension legend: N points, V mesh vertices, F mesh faces.

Every scan is brought into the body's frame (Y up, metres; :mod:`fite_core.register.frame`) from
the units and up axis the user names, a floor plane under the person is dropped, and its height is
checked to be a person's. A FITE scan npz carries a fit already; it is kept as :attr:`RegisterScan.known_fit`
(the benchmark's ground truth) and never read by the fit.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float, Int

from fite_core.data.fit import Fit
from fite_core.data.mesh_io import load_mesh, load_points_ply
from fite_core.data.sampling import resample_points, sample_surface
from fite_core.data.scan import Scan, load_scan
from fite_core.data.validate import MeshCheckConfig
from fite_core.errors import InvalidInputError
from fite_core.register.config import ScanPrepConfig
from fite_core.register.frame import check_height, floor_mask, rotate_normals, scan_shape, to_body_frame

SCAN_SUFFIXES = (".npz", ".ply", ".obj")
SCAN_ACCEPTED = "scans as PLY/OBJ meshes, PLY point sets with normals (x y z nx ny nz, no faces) or FITE scan npz files"
# the units and up axis are the user's to give: the mesh is read as it is, then converted
_READ_AS_IS = MeshCheckConfig(require_watertight=False, repair=True, check_units=False)


@dataclass(frozen=True, eq=False)
class RegisterScan:
    """A scan in the body's frame, ready to register.

    Attributes:
        name: the file's stem (names the outputs).
        points: oriented surface points, Y up, metres (a floor removed).
        normals: unit normals at ``points``, outward.
        vertices: the mesh's vertices in the same frame (``None`` for a point set).
        faces: the mesh's triangles (``None`` for a point set).
        known_fit: the fit a FITE scan npz carried (ground truth of synthetic data), never used by the fit.
        floor_points: points dropped as a floor plane.
        source: the file it came from.
    """

    name: str
    points: Float[np.ndarray, "N 3"]
    normals: Float[np.ndarray, "N 3"]
    vertices: Float[np.ndarray, "V 3"] | None = None
    faces: Int[np.ndarray, "F 3"] | None = None
    known_fit: Fit | None = None
    floor_points: int = 0
    source: str = ""

    @property
    def is_mesh(self) -> bool:
        return self.faces is not None and self.vertices is not None


def prepare_scan(
    name: str,
    points: Float[np.ndarray, "N 3"],
    normals: Float[np.ndarray, "N 3"],
    prep: ScanPrepConfig,
    up: str = "y",
    units: str = "m",
    vertices: Float[np.ndarray, "V 3"] | None = None,
    faces: Int[np.ndarray, "F 3"] | None = None,
    known_fit: Fit | None = None,
    source: str = "",
    seed: int = 0,
) -> RegisterScan:
    """Convert to Y-up metres, drop a floor (``prep.remove_floor``), subsample to ``prep.points`` and
    check the height (:func:`~fite_core.register.frame.check_height`)."""
    pts = to_body_frame(points, up, units)
    nrm = rotate_normals(normals, up)
    dropped = 0
    if prep.remove_floor:
        floor = floor_mask(pts, nrm, prep.floor_tolerance_m)
        dropped = int(floor.sum())
        if dropped:
            pts, nrm = pts[~floor], nrm[~floor]
    if len(pts) < 100:
        raise InvalidInputError(
            f"{len(pts)} scan points (after removing a floor)", "a scan of at least 100 points", source
        )
    if len(pts) > prep.points:
        sub = resample_points(pts, nrm, prep.points, seed=seed)
        pts, nrm = sub.points, sub.normals
    check_height(scan_shape(pts), prep.min_height_m, prep.max_height_m, source or name)
    verts = None if vertices is None else to_body_frame(vertices, up, units)
    return RegisterScan(name, pts, nrm, verts, faces, known_fit, dropped, source)


def load_register_scan(
    path: str | Path, prep: ScanPrepConfig, up: str = "y", units: str = "m", seed: int = 0
) -> RegisterScan:
    """Read a scan file of :data:`SCAN_SUFFIXES` and :func:`prepare_scan` it; one :class:`InvalidInputError`
    (naming the file) when it cannot be read."""
    path = Path(path)
    source = str(path)
    suffix = path.suffix.lower()
    if suffix not in SCAN_SUFFIXES:
        raise InvalidInputError(f"unknown scan file type {suffix or '(no suffix)'!r}", SCAN_ACCEPTED, source)
    if not path.is_file():
        raise InvalidInputError("file not found", SCAN_ACCEPTED, source)
    name = path.stem
    if suffix == ".npz":
        scan: Scan = load_scan(path, _READ_AS_IS)
        fit = Fit(pose=np.asarray(scan.pose, np.float64), transl=np.asarray(scan.transl, np.float64))
        return prepare_scan(
            name, scan.points, scan.normals, prep, up, units, scan.vertices, scan.faces, fit, source, seed
        )
    try:
        mesh = load_mesh(path, _READ_AS_IS)
    except InvalidInputError as mesh_error:
        if suffix != ".ply":
            raise
        try:
            cloud = load_points_ply(path)
        except InvalidInputError:
            raise mesh_error from None
        return prepare_scan(name, cloud.points, cloud.normals, prep, up, units, source=source, seed=seed)
    samples = sample_surface(mesh.vertices, mesh.faces, prep.points, seed=seed)
    return prepare_scan(
        name, samples.points, samples.normals, prep, up, units, mesh.vertices, mesh.faces, source=source, seed=seed
    )
