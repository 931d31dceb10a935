"""Registration figures on `fite synth` data with known fits (issue 20, item 5): per outfit (tight, skirt,
dress; clean scans), the mean per-joint position error (MPJPE, mm) of the registered fits against the
true ones, the rest body's mean vertex error (mm; only when the body has a shape space, against the
true shape: the mean shape, as `fite synth` builds its subjects on it), and the seconds per scan after
the first (the calibration scan, which also tries every facing, is reported apart).

The training split of each outfit is registered as one sequence (frame 0 is the canonical-pose
calibration scan). Torch runs single-threaded. Settings by environment:

- ``FITE_BENCH_REGISTER_DATA``: a folder `fite synth` wrote (default: generated here, preset default);
- ``FITE_BENCH_REGISTER_OUTFITS`` (``tight,skirt,dress``), ``FITE_BENCH_REGISTER_FRAMES`` (8: 4 train),
  ``FITE_BENCH_REGISTER_PRESET`` (``default``), ``FITE_BENCH_REGISTER_SCANS`` (at most this many per outfit).
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from fite_core.body import BodyModel, load_body
from fite_core.jobs import register_config, register_job
from fite_core.register.inputs import RegisterScan
from fite_core.register.result import RegistrationResult
from fite_core.synthetic import generate
from fite_core.template.inputs import scan_files

GOALS_MPJPE_MM = {"tight": 20.0, "skirt": 35.0, "dress": 35.0}
GOAL_VERTEX_MM = 10.0
GOAL_SECONDS = 10.0


def _joints_and_verts(body: BodyModel, pose: np.ndarray, transl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with torch.no_grad():
        out = body.pose(torch.as_tensor(pose[None]), torch.as_tensor(transl[None]), dtype=torch.float64)
    return out.joints[0].numpy(), out.vertices[0].numpy()


def outfit_figures(name: str, body: BodyModel, result: RegistrationResult, scans: tuple[RegisterScan, ...]) -> dict:
    """MPJPE per scan, the rest-body error and the timings of one outfit's registration."""
    shaped = body if result.betas is None else body.shaped(result.betas)
    per_scan = {}
    for reg, scan in zip(result.scans, scans, strict=True):
        assert scan.known_fit is not None  # synthetic scans carry their true fit
        true_j, _ = _joints_and_verts(body, scan.known_fit.pose, scan.known_fit.transl)
        est_j, _ = _joints_and_verts(shaped, reg.fit.pose, reg.fit.transl)
        per_scan[reg.name] = round(float(np.linalg.norm(true_j - est_j, axis=1).mean()) * 1000.0, 1)
    later = [r.residual.seconds for r in result.scans if r.name != result.calibration]
    calib = next(r.residual.seconds for r in result.scans if r.name == result.calibration)
    vertex = None
    if result.betas is not None:
        vertex = round(float(np.linalg.norm(shaped.vertices - body.vertices, axis=1).mean()) * 1000.0, 2)
    mpjpe = statistics.fmean(per_scan.values())
    return {
        "name": f"register.{name}",
        "mpjpe_mm": round(mpjpe, 1),
        "mpjpe_max_mm": max(per_scan.values()),
        "mpjpe_per_scan_mm": per_scan,
        "goal_mpjpe_mm": GOALS_MPJPE_MM.get(name),
        "rest_vertex_error_mm": vertex,
        "goal_rest_vertex_error_mm": GOAL_VERTEX_MM,
        "seconds_per_scan_after_first": round(statistics.fmean(later), 2) if later else None,
        "seconds_calibration_scan": round(calib, 2),
        "goal_seconds_per_scan": GOAL_SECONDS,
        "scans": len(scans),
        "calibration": result.calibration,
        "starts": {r.name: r.residual.start for r in result.scans},
        "outside_fraction": {r.name: r.residual.outside_fraction for r in result.scans},
        "betas": None if result.betas is None else [round(float(b), 4) for b in result.betas],
        "threads": 1,
        "cpus": os.cpu_count(),
    }


def run() -> list[dict]:
    outfits = os.environ.get("FITE_BENCH_REGISTER_OUTFITS", "tight,skirt,dress").split(",")
    frames = int(os.environ.get("FITE_BENCH_REGISTER_FRAMES", "8"))
    preset = os.environ.get("FITE_BENCH_REGISTER_PRESET", "default")
    limit = int(os.environ.get("FITE_BENCH_REGISTER_SCANS", "100"))
    config = register_config(preset, threads=1)
    figures = []
    with tempfile.TemporaryDirectory() as tmp:
        data = os.environ.get("FITE_BENCH_REGISTER_DATA")
        if data is None:
            data = str(Path(tmp) / "synth")
            t0 = time.perf_counter()
            generate(data, ",".join(outfits), frames=frames, seed=0)
            figures.append({"name": "register.synth_seconds", "value": round(time.perf_counter() - t0, 1), "unit": "s"})
        for name in outfits:
            folder = Path(data) / name
            body = load_body(folder / "body.npz")
            files = scan_files(folder)[:limit]
            t0 = time.perf_counter()
            outcome = register_job(files, body, config)
            fig = outfit_figures(name, body, outcome.result, outcome.scans)
            fig["seconds_total"] = round(time.perf_counter() - t0, 1)
            fig["preset"] = preset
            figures.append(fig)
    return figures
