"""What a registration found: fits, the subject's shape and per-scan residual figures; written as
the files the project reads.

Output folder of :func:`write_registration`::

    train/<scan>.npz    a FITE scan npz (pose, transl, scan_v, scan_f, scan_pc, scan_n, betas when fitted)
                        in the body's frame (Y up, metres), for scans given as meshes; scan_pc / scan_n are
                        the points the fit read (the floor removed)
    <scan>.fit.json     {"pose": [72], "transl": [3], "betas": [S] when fitted}: the fit JSON of scan uploads
    body.npz            the body in the fitted shape, without a shape space (as `fite synth` writes beside
                        its scans): the fits' betas are already applied to it
    registration.json   the betas, the calibration scan, each scan's residuals, and the config

The layout of a `fite synth` outfit folder: ``fite template OUT`` trains on ``OUT/train/*.npz`` with
``OUT/body.npz``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jaxtyping import Float
from scipy.spatial import cKDTree

from fite_core.atomic import atomic_open, save_npz_atomic
from fite_core.body.model import BodyModel
from fite_core.config_io import plain_values
from fite_core.data.fit import Fit
from fite_core.data.scan import Scan, save_scan
from fite_core.register.config import RegisterConfig
from fite_core.register.inputs import RegisterScan
from fite_core.register.objective import ScanProblem, Terms
from fite_core.register.sdf import sample_sdf

REGISTRATION_FORMAT = "fite-registration/1"
SCAN_SUBDIR = "train"  # as in a `fite synth` outfit folder
OUTSIDE_TOLERANCE_M = 0.005  # body vertices farther than this outside the scan count as outside
TIGHT_DISTANCE_M = 0.02  # scan points this close to the body count as tight clothing or skin
MM = 1000.0


@dataclass(frozen=True)
class ScanResidual:
    """How well one scan's fit sits in it (the whole body, posed by the fit).

    Attributes:
        outside_mean_mm: mean distance outside the scan over the body's vertices (0 inside).
        outside_fraction: share of the body's vertices more than 5 mm outside the scan.
        scan_to_body_median_mm: median distance of the scan's points to the nearest body vertex.
        scan_to_body_p90_mm: its 90th percentile (loose clothing shows here).
        tight_fraction: share of the scan's points within 2 cm of the body.
        loss: the objective at the end.
        steps: optimiser steps spent on the scan.
        seconds: wall time spent on the scan.
        start: ``"fresh"`` (from the scan's own start) or ``"previous"`` (from its neighbour's fit).
    """

    outside_mean_mm: float
    outside_fraction: float
    scan_to_body_median_mm: float
    scan_to_body_p90_mm: float
    tight_fraction: float
    loss: float
    steps: int
    seconds: float
    start: str

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def residuals(
    body: BodyModel,
    scan: RegisterScan,
    problem: ScanProblem,
    fit: Fit,
    betas: Float[np.ndarray, " S"] | None,
    terms: Terms,
    steps: int,
    seconds: float,
    start: str,
) -> ScanResidual:
    """The figures of :class:`ScanResidual` for ``fit`` on ``scan``."""
    verts = posed_vertices(body, fit, betas)
    with torch.no_grad():
        sdf = sample_sdf(problem.grid, torch.as_tensor(verts, dtype=torch.float32)).double().numpy()
    dist, _ = cKDTree(verts).query(scan.points)
    return ScanResidual(
        outside_mean_mm=round(float(np.maximum(sdf, 0.0).mean()) * MM, 3),
        outside_fraction=round(float((sdf > OUTSIDE_TOLERANCE_M).mean()), 4),
        scan_to_body_median_mm=round(float(np.median(dist)) * MM, 3),
        scan_to_body_p90_mm=round(float(np.percentile(dist, 90)) * MM, 3),
        tight_fraction=round(float((dist < TIGHT_DISTANCE_M).mean()), 4),
        loss=float(terms.total),
        steps=int(steps),
        seconds=round(float(seconds), 3),
        start=start,
    )


def posed_vertices(body: BodyModel, fit: Fit, betas: Float[np.ndarray, " S"] | None) -> Float[np.ndarray, "V 3"]:
    """The whole body posed by ``fit`` in the shape ``betas`` (float64)."""
    b = None if betas is None else torch.as_tensor(betas[None], dtype=torch.float64)
    with torch.no_grad():
        out = body.pose(
            torch.as_tensor(fit.pose[None]), torch.as_tensor(fit.transl[None]), betas=b, dtype=torch.float64
        )
    return out.vertices[0].numpy()


@dataclass(frozen=True, eq=False)
class ScanRegistration:
    """One scan's fit and residuals."""

    name: str
    fit: Fit
    residual: ScanResidual


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """A subject's registration.

    Attributes:
        scans: one entry per scan, in the order given.
        betas: the subject's shape (``None``: the body has no shape space, or it was not fitted).
        calibration: the scan fitted first (its betas are the subject's).
        body_name: the body model's name.
        config: the settings used.
    """

    scans: tuple[ScanRegistration, ...]
    betas: Float[np.ndarray, " S"] | None
    calibration: str
    body_name: str
    config: RegisterConfig

    def fit_dict(self, index: int) -> dict[str, list[float]]:
        """The fit JSON of scan ``index`` (pose, transl and, when fitted, betas)."""
        out: dict[str, list[float]] = self.scans[index].fit.to_json_dict()
        if self.betas is not None:
            out["betas"] = [float(b) for b in self.betas]
        return out

    def to_json_dict(self) -> dict[str, Any]:
        return plain_values(
            {
                "format": REGISTRATION_FORMAT,
                "body": self.body_name,
                "betas": None if self.betas is None else self.betas,
                "calibration": self.calibration,
                "scans": [{"name": s.name, **s.residual.to_dict()} for s in self.scans],
                "config": self.config.to_dict(),
            }
        )


def _write_json(path: Path, obj: Any) -> None:
    with atomic_open(path, "w") as fh:
        json.dump(obj, fh, indent=2)
        fh.write("\n")


def write_registration(
    result: RegistrationResult,
    scans: tuple[RegisterScan, ...] | list[RegisterScan],
    body: BodyModel,
    out_dir: str | Path,
) -> list[Path]:
    """Write the files of the module docstring under ``out_dir`` (created); the paths written."""
    out = Path(out_dir)
    (out / SCAN_SUBDIR).mkdir(parents=True, exist_ok=True)
    written = []
    for i, (reg, scan) in enumerate(zip(result.scans, scans, strict=True)):
        fit_path = out / f"{reg.name}.fit.json"
        _write_json(fit_path, result.fit_dict(i))
        written.append(fit_path)
        if scan.vertices is not None and scan.faces is not None:  # a mesh: a FITE scan npz too
            npz = Scan(
                pose=reg.fit.pose, transl=reg.fit.transl, vertices=scan.vertices, faces=scan.faces,
                points=scan.points, normals=scan.normals,
            )  # fmt: skip
            if result.betas is None:
                written.append(save_scan(out / SCAN_SUBDIR / f"{reg.name}.npz", npz))
            else:
                written.append(
                    save_npz_atomic(
                        out / SCAN_SUBDIR / f"{reg.name}.npz",
                        **npz.to_npz_dict(),
                        betas=result.betas.astype(np.float32),
                    )
                )
    shaped = body if result.betas is None else body.shaped(result.betas)
    written.append(shaped.save(out / "body.npz"))
    report = out / "registration.json"
    _write_json(report, result.to_json_dict())
    written.append(report)
    return written
