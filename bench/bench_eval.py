"""Evaluation figures: seconds to score one frame per preset, and each preset's noise floor.

Ground truth: the built-in body's rest mesh, each triangle split in four (~107k faces, the density
of a scan; the surface is unchanged). Prediction: 50k area-uniform samples of that surface with
face normals, i.e. a perfect avatar frame, so the figures are also each preset's floor: the Chamfer
and cosine a perfect prediction gets (Poisson smoothing and sampling noise for ``paper``/``fast``,
the point spacing for ``points``). Medians over a few runs (shared, noisy CPU cores).
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import trimesh

from fite_core.body import load_body
from fite_core.data.poisson import poisson_reconstruct
from fite_core.data.sampling import sample_surface
from fite_core.eval.config import EVAL_PRESETS, EvalConfig
from fite_core.eval.metrics import CHAMFER_TABLE_SCALE, frame_metrics

NUM_POINTS = 50_000
REPEATS = {"paper": 3, "fast": 3, "points": 5}
SEED = 11


def _inputs() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    body = load_body("default")
    v, f = trimesh.remesh.subdivide(np.asarray(body.vertices, dtype=np.float64), np.asarray(body.faces))
    s = sample_surface(v, f, NUM_POINTS, seed=SEED)
    return s.points, s.normals, np.asarray(v), np.asarray(f)


def _poisson_seconds(points: np.ndarray, normals: np.ndarray, cfg: EvalConfig, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        poisson_reconstruct(points, normals, cfg.poisson)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run() -> list[dict]:
    points, normals, v, f = _inputs()
    figures = []
    for name, cfg in EVAL_PRESETS.items():
        results = [frame_metrics(points, normals, v, f, cfg) for _ in range(REPEATS[name])]
        context = {
            "mode": cfg.mode,
            "num_samples": cfg.num_samples,
            "pred_points": NUM_POINTS,
            "gt_faces": len(f),
            "repeats": REPEATS[name],
        }
        if cfg.mode == "protocol":
            context["poisson_depth"] = cfg.poisson.depth
            context["poisson_threads"] = cfg.poisson.threads
        figures.append(
            {
                "name": f"eval.frame_seconds.{name}",
                "value": round(statistics.median(r.seconds for r in results), 2),
                "unit": "s",
                **context,
            }
        )
        if cfg.mode == "protocol":
            figures.append(
                {
                    "name": f"eval.poisson_seconds.{name}",
                    "value": round(_poisson_seconds(points, normals, cfg, REPEATS[name]), 2),
                    "unit": "s",
                    **context,
                }
            )
        last = results[-1]
        figures.append(
            {
                "name": f"eval.floor_chamfer_x1e5.{name}",
                "value": round(last.chamfer * CHAMFER_TABLE_SCALE, 4),
                "unit": "x1e-5",
                "pred_to_gt_x1e5": round(last.chamfer_pred_to_gt * CHAMFER_TABLE_SCALE, 4),
                "gt_to_pred_x1e5": round(last.chamfer_gt_to_pred * CHAMFER_TABLE_SCALE, 4),
                "pred_closed": last.pred_closed,
                **context,
            }
        )
        figures.append({"name": f"eval.floor_cosine.{name}", "value": round(last.cosine, 4), "unit": "", **context})
    return figures
