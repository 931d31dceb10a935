"""The training scans of an outfit, checked against the body (stage one and stage two), and the field check.

:func:`load_outfit_scans` is the one loader of an outfit folder's training scans, for both
stages. Every refusal names the file and says why: too few scans, a scan that is not
watertight, a fit that does not match the body (most scan points far from the posed body), a
skinning field made for another body.

Dimension legend: S scans, N points per scan.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from jaxtyping import Float
from scipy.spatial import cKDTree

from fite_core.body.model import BodyModel
from fite_core.data.scan import Scan, load_scan, load_validated_scan
from fite_core.errors import IncompatibleArtefactError, InvalidInputError

log = logging.getLogger(__name__)

MIN_SCANS = 2  # stage one: an implicit template from several poses
STAGE_TWO_MIN_SCANS = 1  # stage two trains (and the pop baseline) on any number of scans
TRAIN_SUBDIR = "train"
BODY_FILE = "body.npz"  # an outfit folder's body model, as `fite synth` writes it


@dataclass(frozen=True)
class FitCheckConfig:
    """When a scan's fit is refused as not matching the body.

    A scan is refused when more than ``max_far_fraction`` of ``sample_points`` of its surface
    points lie farther than ``far_distance`` (metres) from the body posed by its fit.
    """

    far_distance: float = 0.20
    max_far_fraction: float = 0.5
    sample_points: int = 2000
    seed: int = 0


@dataclass(frozen=True, eq=False)
class OutfitScans:
    """The checked training scans of one outfit (GT in the scan frame, translation included).

    Attributes:
        name: outfit name.
        paths: the scan files, sorted.
        scans: the scans (closed mesh, surface samples ``scan_pc`` / ``scan_n``, body fit).
        folder: the outfit folder they were read from (None: built in memory).
    """

    name: str
    paths: tuple[Path, ...]
    scans: tuple[Scan, ...]
    folder: Path | None = None

    @property
    def poses(self) -> Float[np.ndarray, "S 72"]:
        return np.stack([scan.pose for scan in self.scans])

    @property
    def transl(self) -> Float[np.ndarray, "S 3"]:
        return np.stack([scan.transl for scan in self.scans])

    @property
    def points(self) -> list[Float[np.ndarray, "N 3"]]:
        """Each scan's surface samples, float32."""
        return [np.asarray(scan.points, np.float32) for scan in self.scans]

    @property
    def normals(self) -> list[Float[np.ndarray, "N 3"]]:
        """Each scan's unit normals, float32."""
        return [np.asarray(scan.normals, np.float32) for scan in self.scans]

    @property
    def num_scans(self) -> int:
        return len(self.scans)

    @property
    def body_path(self) -> Path | None:
        """The outfit folder's ``body.npz``, when it has one."""
        return folder_body_path(self.folder) if self.folder is not None else None

    def __len__(self) -> int:
        return len(self.scans)


def folder_body_path(outfit_dir: str | Path) -> Path | None:
    """``OUTFIT/body.npz`` (the body `fite synth` wrote beside the scans), or None."""
    path = Path(outfit_dir) / BODY_FILE
    return path if path.is_file() else None


def scan_files(outfit_dir: str | Path) -> list[Path]:
    """The scan npz files of an outfit folder: its ``train/`` subfolder if present, else itself."""
    root = Path(outfit_dir)
    if not root.is_dir():
        raise InvalidInputError(f"outfit folder {str(root)!r} does not exist", "a folder of FITE scan npz files")
    folder = root / TRAIN_SUBDIR if (root / TRAIN_SUBDIR).is_dir() else root
    return sorted(folder.glob("*.npz"))


def far_fraction(body: BodyModel, scan: Scan, config: FitCheckConfig) -> float:
    """Fraction of (a sample of) the scan's points farther than ``far_distance`` from the posed body."""
    with torch.no_grad():
        posed = body.pose(scan.pose[None], scan.transl[None], dtype=torch.float64).vertices[0].numpy()
    rng = np.random.default_rng(config.seed)
    count = min(config.sample_points, len(scan.points))
    pts = scan.points[rng.choice(len(scan.points), size=count, replace=False)]
    dist, _ = cKDTree(posed).query(pts)
    return float((dist > config.far_distance).mean())


def check_scan(body: BodyModel, scan: Scan, source: str, config: FitCheckConfig) -> None:
    """Refuse a scan that is not watertight or whose fit does not match ``body``."""
    mesh = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
    if not mesh.is_watertight:
        raise InvalidInputError(
            "scan mesh is not watertight (it has open boundaries or non-manifold edges)",
            "closed scan meshes (repair the scan, e.g. with `fite data check`)",
            source=source,
        )
    frac = far_fraction(body, scan, config)
    if frac > config.max_far_fraction:
        raise InvalidInputError(
            f"{frac:.0%} of the scan points lie more than {config.far_distance * 100:.0f} cm from the body posed "
            "by the scan's fit: the fit does not match this body (wrong pose, translation, units or body model?)",
            f"scans whose fit puts at most {config.max_far_fraction:.0%} of the points that far",
            source=source,
        )


def load_outfit_scans(
    outfit_dir: str | Path,
    body: BodyModel,
    config: FitCheckConfig | None = None,
    name: str | None = None,
    min_scans: int = MIN_SCANS,
    validated: Mapping[str, str] | None = None,
) -> OutfitScans:
    """Load and check the training scans of an outfit folder (its ``train/`` subfolder if present).

    Raises :class:`InvalidInputError` (naming the file) for fewer than ``min_scans`` scans (stage
    one: :data:`MIN_SCANS`, a template needs several poses; stage two: :data:`STAGE_TWO_MIN_SCANS`), a
    scan that is not watertight or whose fit does not match ``body``.

    ``validated`` maps file names (of the folder) to the SHA-256 of the file as it was validated and
    checked against this ``body`` before (a service's upload): such a file is only checked to be that
    file (:func:`~fite_core.data.scan.load_validated_scan`; :class:`~fite_core.errors.ValidatedFileChangedError`
    when it changed), not validated again; every other file is.
    """
    config = config or FitCheckConfig()
    files = scan_files(outfit_dir)
    if len(files) < min_scans:
        raise InvalidInputError(
            f"found {len(files)} scan file(s) in {str(outfit_dir)!r}",
            f"at least {min_scans} FITE scan npz files (in the folder or its {TRAIN_SUBDIR}/ subfolder)",
        )
    known = validated or {}
    scans = []
    for path in files:
        if path.name in known:
            scans.append(load_validated_scan(path, known[path.name]))
            continue
        scan = load_scan(path)
        check_scan(body, scan, str(path), config)
        scans.append(scan)
    log.info("loaded %d scans from %s", len(scans), outfit_dir)
    return OutfitScans(
        name=name or Path(outfit_dir).name, paths=tuple(files), scans=tuple(scans), folder=Path(outfit_dir)
    )


def check_field_body(field_fingerprint: str, body: BodyModel, source: str) -> None:
    """Refuse a skinning field made for another body."""
    if field_fingerprint != body.fingerprint():
        raise IncompatibleArtefactError(
            f"skinning field was computed for body {field_fingerprint}, not for {body.name!r} ({body.fingerprint()})",
            "a field made by `fite skinning` for the same body",
            source=source,
        )
