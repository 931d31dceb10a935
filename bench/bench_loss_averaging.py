"""Stage two's loss averaging: the reference's (every term a mean over all elements) against the old
one (normal, residual and correction terms summed over x, y, z, then averaged over points).

The old averaging is exactly the reference one with the normal, residual and correction weights
x 3, so both are runs of the same code with two :class:`~fite_core.avatar.config.LossConfig`\\ s.

Setup: the synthetic data set (``test`` preset, tight / skirt / dress, ``FRAMES`` frames: train on
the even ones, score on both splits), a STAND-IN template per outfit (the ground-truth canonical
mesh, ``TEMPLATE_POINTS`` points, nearest-body-point weights), the ``tiny`` training preset with
``STEPS`` steps (small networks, 32² maps: a small run, not the product's quality). Figures: the
final data terms and total, and the point-based Chamfer-L2 x 10^5 / cosine
(:func:`~fite_core.eval.metrics.point_metrics`) of the trained avatar and of ``lbs`` on the
training and on the held-out frames, per outfit and averaged.
Usage: ``python -m bench loss_averaging`` (about 2-4 min on 2 busy cores); ``FITE_BENCH_STEPS`` sets
the steps, ``FITE_BENCH_SEED`` the training seed.
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from fite_core.avatar.animate import animate
from fite_core.avatar.config import AvatarTrainConfig, LossConfig
from fite_core.avatar.train import train_avatar
from fite_core.data.validate import OrientedCloud
from fite_core.eval.baselines import animate_lbs
from fite_core.eval.config import EvalConfig
from fite_core.eval.inputs import TriangleMesh
from fite_core.eval.metrics import CHAMFER_TABLE_SCALE, point_metrics
from fite_core.eval.run import load_test_set
from testkit.stage2 import make_stage2_data

OUTFITS = ("tight", "skirt", "dress")
FRAMES = 12
TEMPLATE_POINTS = 2000
STEPS = int(os.environ.get("FITE_BENCH_STEPS", "300"))
SEED = int(os.environ.get("FITE_BENCH_SEED", "0"))
EVAL = EvalConfig.preset("points", num_samples=20_000, workers=1)
REFERENCE = LossConfig()
OLD = replace(
    REFERENCE, normal=3 * REFERENCE.normal, residual=3 * REFERENCE.residual, correction=3 * REFERENCE.correction
)


def _score(frames, test) -> tuple[float, float]:  # noqa: ANN001
    chamfer, cosine = [], []
    for k, (v, f) in enumerate(test.meshes):
        m = point_metrics(OrientedCloud(frames.points[k], frames.normals[k]), TriangleMesh(v, f), EVAL)
        chamfer.append(m.chamfer * CHAMFER_TABLE_SCALE)
        cosine.append(m.cosine)
    return float(np.mean(chamfer)), float(np.mean(cosine))


def run() -> list[dict]:
    figures: list[dict] = []
    before = torch.get_num_threads()
    with tempfile.TemporaryDirectory() as tmp:
        data = make_stage2_data(Path(tmp), OUTFITS, FRAMES, TEMPLATE_POINTS)
        dirs, body, templates, scans = data.dirs, data.body, data.templates, data.scans
        splits = {s: [load_test_set(d, s) for d in dirs] for s in ("train", "test")}
        lbs_done = False
        for label, loss in (("reference", REFERENCE), ("old_sum_xyz", OLD)):
            cfg = AvatarTrainConfig.preset("tiny", steps=STEPS, checkpoint_every=0, loss=loss, seed=SEED)
            t0 = time.perf_counter()
            result = train_avatar(scans, templates, cfg, body)
            seconds = time.perf_counter() - t0
            last = result.train.history[-1]
            ctx = {"steps": STEPS, "seed": SEED, "averaging": label, "loss_weights": loss.to_dict()}
            figures.append({"name": f"loss_averaging.{label}.final_loss", "value": result.train.final_loss, **ctx})
            for term in ("point_to_plane", "point_to_point", "normal", "residual", "correction"):
                figures.append({"name": f"loss_averaging.{label}.final_{term}", "value": last[term], **ctx})
            figures.append({"name": f"loss_averaging.{label}.train_seconds", "value": seconds, "unit": "s", **ctx})
            methods = [("fite", result.avatar)] + ([] if lbs_done else [("lbs", result.avatar)])
            for method, avatar in methods:
                tag = label if method == "fite" else "lbs"
                for split, tests in splits.items():
                    cells = []
                    for test in tests:
                        if method == "fite":
                            frames = animate(avatar, test.name, test.poses, test.transl)
                        else:
                            frames = animate_lbs(avatar, test.name, test.poses, test.transl)
                        cells.append(_score(frames, test))
                        figures.append(
                            {
                                "name": f"loss_averaging.{tag}.{split}.{test.name}.chamfer_x1e5",
                                "value": cells[-1][0],
                                "cosine": cells[-1][1],
                                **ctx,
                            }
                        )
                    figures.append(
                        {
                            "name": f"loss_averaging.{tag}.{split}.mean.chamfer_x1e5",
                            "value": float(np.mean([c[0] for c in cells])),
                            "cosine": float(np.mean([c[1] for c in cells])),
                            **ctx,
                        }
                    )
            lbs_done = True
    torch.set_num_threads(before)
    return figures
