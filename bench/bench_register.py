"""Registration figures on `fite synth` data with known fits (issue 20, item 5).

Cases: each subject shape (the default body, and ``random-<seed>`` subjects of `fite synth --shape random
--seed <seed>`) x outfit (tight, skirt, dress) x capture (``clean``: the scan meshes; ``captured``: each
scan mesh as 3 level depth cameras see it, points with normals only, 3 mm of depth noise, holes where
no camera looks and a floor plane, :func:`fite_core.synthetic.capture.simulate_capture`). The training
split of each case is registered as one sequence (frame 0 is the canonical-pose calibration scan)
against the built-in body with its shape space, betas fitted.

Per case: the mean per-joint position error (MPJPE, mm) of the registered fits against the true ones,
the rest body's mean vertex error (mm, the fitted shape against the true one), the seconds per scan
after the first (the calibration scan, which fits the shape, is reported apart), each beside its goal;
then one ``register.summary`` figure (the worst case per outfit against the goals). Torch runs
single-threaded. Settings by environment:

- ``FITE_BENCH_REGISTER_DATA``: a folder for the `fite synth` data, one sub-folder per shape
  (``default``, ``random-1``, ...), generated where missing and kept (default: a temporary folder);
- ``FITE_BENCH_REGISTER_SHAPES`` (``default,random-1,random-2,random-3``),
  ``FITE_BENCH_REGISTER_OUTFITS`` (``tight,skirt,dress``), ``FITE_BENCH_REGISTER_CAPTURES``
  (``clean,captured``), ``FITE_BENCH_REGISTER_FRAMES`` (8: 4 train), ``FITE_BENCH_REGISTER_PRESET``
  (``default``), ``FITE_BENCH_REGISTER_SCANS`` (at most this many scans per case).
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from fite_core.body import BodyModel, load_body
from fite_core.data.fit import Fit
from fite_core.data.scan import load_scan
from fite_core.jobs import register_config, register_job
from fite_core.register.config import ScanPrepConfig
from fite_core.register.inputs import RegisterScan, prepare_scan
from fite_core.register.result import RegistrationResult
from fite_core.synthetic import generate
from fite_core.synthetic.capture import CaptureConfig, simulate_capture
from fite_core.template.inputs import scan_files

GOALS_MPJPE_MM = {"tight": 20.0, "skirt": 35.0, "dress": 35.0}
GOAL_VERTEX_MM = 10.0
GOAL_SECONDS = 10.0
CAPTURE = CaptureConfig(views=3, noise=0.003, floor=True)
SHAPE_PREFIX = "random-"


def shape_folder(data: Path, shape: str, outfits: list[str], frames: int) -> Path:
    """The `fite synth` folder of ``shape`` (``default`` or ``random-<seed>``), generated when missing."""
    folder = data / shape
    if all((folder / o / "manifest.json").is_file() for o in outfits):
        return folder
    if shape == "default":
        generate(folder, ",".join(outfits), frames=frames, seed=0)
    elif shape.startswith(SHAPE_PREFIX):
        generate(folder, ",".join(outfits), frames=frames, seed=int(shape[len(SHAPE_PREFIX) :]), shape="random")
    else:
        raise ValueError(f"unknown shape {shape!r}: default or random-<seed>")
    return folder


def true_betas(outfit_dir: Path, num: int) -> np.ndarray:
    """The subject's true betas (zeros for the default shape), ``num`` of them."""
    manifest = json.loads((outfit_dir / "manifest.json").read_text())
    out = np.zeros(num)
    given = (manifest.get("shape") or {}).get("betas")
    if given:
        out[: len(given)] = given
    return out


def case_scans(files: list[Path], capture: str, prep: ScanPrepConfig, seed: int = 0) -> tuple[RegisterScan, ...]:
    """The scans of one case: the meshes as they are (``clean``) or their simulated captures."""
    out = []
    for k, path in enumerate(files):
        scan = load_scan(path)
        fit = Fit(pose=np.asarray(scan.pose, np.float64), transl=np.asarray(scan.transl, np.float64))
        if capture == "clean":
            pts, nrm = scan.points, scan.normals
        elif capture == "captured":
            shot = simulate_capture(scan.vertices, scan.faces, replace(CAPTURE, seed=seed + 1000 * k))
            pts, nrm = shot.points, shot.normals
        else:
            raise ValueError(f"unknown capture {capture!r}: clean or captured")
        out.append(prepare_scan(path.stem, pts, nrm, prep, known_fit=fit, source=str(path), seed=seed))
    return tuple(out)


def _joints(body: BodyModel, fit: Fit, betas: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        out = body.pose(
            torch.as_tensor(fit.pose[None]),
            torch.as_tensor(fit.transl[None]),
            betas=torch.as_tensor(betas[None]),
            dtype=torch.float64,
        )
    return out.joints[0].numpy()


def _rest(body: BodyModel, betas: np.ndarray) -> np.ndarray:
    assert body.shape_dirs is not None
    dirs = np.asarray(body.shape_dirs, np.float64)[..., : len(betas)]
    return np.asarray(body.vertices, np.float64) + np.einsum("vcs,s->vc", dirs, betas)


def case_figures(
    name: str,
    outfit: str,
    body: BodyModel,
    result: RegistrationResult,
    scans: tuple[RegisterScan, ...],
    truth: np.ndarray,
) -> dict:
    """MPJPE per scan, the rest-body error and the timings of one case's registration."""
    est = np.zeros(body.num_betas) if result.betas is None else np.asarray(result.betas, np.float64)
    est = np.pad(est, (0, body.num_betas - len(est)))
    per_scan = {}
    for reg, scan in zip(result.scans, scans, strict=True):
        assert scan.known_fit is not None  # synthetic scans carry their true fit
        err = np.linalg.norm(_joints(body, scan.known_fit, truth) - _joints(body, reg.fit, est), axis=1)
        per_scan[reg.name] = round(float(err.mean()) * 1000.0, 1)
    later = [r.residual.seconds for r in result.scans if r.name != result.calibration]
    calib = next(r.residual.seconds for r in result.scans if r.name == result.calibration)
    vertex = float(np.linalg.norm(_rest(body, est) - _rest(body, truth), axis=1).mean()) * 1000.0
    mpjpe = statistics.fmean(per_scan.values())
    return {
        "name": f"register.{name}",
        "outfit": outfit,
        "mpjpe_mm": round(mpjpe, 1),
        "mpjpe_max_mm": max(per_scan.values()),
        "mpjpe_per_scan_mm": per_scan,
        "goal_mpjpe_mm": GOALS_MPJPE_MM.get(outfit),
        "rest_vertex_error_mm": round(vertex, 2),
        "goal_rest_vertex_error_mm": GOAL_VERTEX_MM,
        "seconds_per_scan_after_first": round(statistics.median(later), 2) if later else None,
        "seconds_calibration_scan": round(calib, 2),
        "goal_seconds_per_scan": GOAL_SECONDS,
        "scans": len(scans),
        "calibration": result.calibration,
        "starts": {r.name: r.residual.start for r in result.scans},
        "true_betas": [round(float(b), 3) for b in truth],
        "betas": [round(float(b), 3) for b in est],
        "threads": 1,
        "cpus": os.cpu_count(),
    }


def summary(cases: list[dict]) -> dict:
    """The worst case per outfit against the goals, and whether every goal is met."""
    per_outfit = {}
    for outfit in sorted({c["outfit"] for c in cases}):
        mine = [c for c in cases if c["outfit"] == outfit]
        per_outfit[outfit] = {
            "mpjpe_mm_worst_case": max(c["mpjpe_mm"] for c in mine),
            "mpjpe_mm_mean": round(statistics.fmean(c["mpjpe_mm"] for c in mine), 1),
            "goal_mpjpe_mm": GOALS_MPJPE_MM.get(outfit),
            "rest_vertex_error_mm_worst_case": max(c["rest_vertex_error_mm"] for c in mine),
        }
    seconds = [c["seconds_per_scan_after_first"] for c in cases if c["seconds_per_scan_after_first"] is not None]
    met = all(v["goal_mpjpe_mm"] is None or v["mpjpe_mm_worst_case"] <= v["goal_mpjpe_mm"] for v in per_outfit.values())
    met = met and all(v["rest_vertex_error_mm_worst_case"] <= GOAL_VERTEX_MM for v in per_outfit.values())
    return {
        "name": "register.summary",
        "cases": len(cases),
        "outfits": per_outfit,
        "seconds_per_scan_after_first_median": round(statistics.median(seconds), 2) if seconds else None,
        "goal_seconds_per_scan": GOAL_SECONDS,
        "accuracy_goals_met": met,
        "load_average_1min": round(os.getloadavg()[0], 1),
    }


def run() -> list[dict]:
    env = os.environ.get
    shapes = env("FITE_BENCH_REGISTER_SHAPES", "default,random-1,random-2,random-3").split(",")
    outfits = env("FITE_BENCH_REGISTER_OUTFITS", "tight,skirt,dress").split(",")
    captures = env("FITE_BENCH_REGISTER_CAPTURES", "clean,captured").split(",")
    frames = int(env("FITE_BENCH_REGISTER_FRAMES", "8"))
    preset = env("FITE_BENCH_REGISTER_PRESET", "default")
    limit = int(env("FITE_BENCH_REGISTER_SCANS", "100"))
    config = register_config(preset, threads=1)
    body = load_body("default")
    figures: list[dict] = []
    cases: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(env("FITE_BENCH_REGISTER_DATA") or Path(tmp) / "synth")
        for shape in shapes:
            t0 = time.perf_counter()
            cached = all((data / shape / o / "manifest.json").is_file() for o in outfits)
            folder = shape_folder(data, shape, outfits, frames)
            if not cached:
                seconds = round(time.perf_counter() - t0, 1)
                figures.append({"name": f"register.{shape}.synth_seconds", "value": seconds, "unit": "s"})
            for outfit in outfits:
                files = scan_files(folder / outfit)[:limit]
                truth = true_betas(folder / outfit, body.num_betas)
                for capture in captures:
                    scans = case_scans(files, capture, config.prep, config.optim.seed)
                    t0 = time.perf_counter()
                    outcome = register_job(list(scans), body, config)
                    fig = case_figures(f"{shape}.{outfit}.{capture}", outfit, body, outcome.result, scans, truth)
                    fig["seconds_total"] = round(time.perf_counter() - t0, 1)
                    fig["preset"] = preset
                    fig["load_average_1min"] = round(os.getloadavg()[0], 1)
                    figures.append(fig)
                    cases.append(fig)
    if cases:
        figures.append(summary(cases))
    return figures
