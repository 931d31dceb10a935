"""Stage one on real (synthetic) scans: cached vs recompute step time, search share, time to IoU.

Data: `fite synth` dress on the built-in body (48 frames: 24 training scans, the first a
calibration scan in the canonical pose), a 64³ skinning field. Figures:
- seconds per training step in ``cached`` and ``recompute`` mode (median over steps that do not
  draw a new sample set), and their ratio (target >= 5x);
- the share of correspondence search in a ``cached`` run over one resample period of the preset
  (one search of a sample set, then training on it until the next is drawn; target <= 10%);
- wall time of a ``cpu``-preset stage one on the dress until the volumetric IoU of the extracted
  template reaches 0.90 (checked every 100 steps, target <= 15 min), or the best IoU reached
  within the preset's steps; both IoUs of :func:`fite_core.template.quality.template_quality` are
  reported at every check (against ``gt_canonical.ply``, and against the ground truth at the
  template's pose, the shape paper Eq. 7 extracts), each with its own time to 0.90, and the
  mid-shin slice of the last template (one loop: the dress joins the legs). The run stops when
  both are reached or after the preset's steps (the cpu preset's early stop is not used here).
  Each check also records the ground-truth-free score the cpu preset keeps its best weights by
  (:func:`fite_core.template.train.template_fidelity`), and the median time of that score.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from fite_core.body import canonical_pose, load_body
from fite_core.data.mesh_io import load_mesh
from fite_core.skinning import compute_diffused_skinning, skinning_preset
from fite_core.synthetic import generate
from fite_core.synthetic.generator import CANONICAL_FRAMES_FILE, CANONICAL_MESH_FILE
from fite_core.template.config import StageOneConfig
from fite_core.template.inputs import load_outfit_scans
from fite_core.template.quality import template_quality, volumetric_iou
from fite_core.template.train import TemplateTask, extract_from_task, template_fidelity

OUTFIT = "dress"
FRAMES = 48  # 24 training scans
TIMED_STEPS = 6
IOU_TARGET = 0.90
CHECK_EVERY = 100
IOU_POINTS = 200_000
# against gt_canonical.ply; against the ground truth at the template's pose (what Eq. 7 extracts)
IOU_MEASURES = ("canonical", "at_template_pose")


def _step(task: TemplateTask, step: int) -> float:
    t0 = time.perf_counter()
    task.optimizer.zero_grad()
    out = task.compute_loss(step)
    out.total.backward()
    torch.nn.utils.clip_grad_norm_(task.network.parameters(), task.config.train.grad_clip_norm)
    task.optimizer.step()
    return time.perf_counter() - t0


def _mode_config(config: StageOneConfig, mode: str) -> StageOneConfig:
    corr = replace(config.model.correspondence, mode=mode)
    return replace(config, model=replace(config.model, correspondence=corr))


def run() -> list[dict]:
    body = load_body("default")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        generate(root, OUTFIT, frames=FRAMES, seed=0, body=body)
        field = compute_diffused_skinning(body, canonical_pose(), skinning_preset("64"))
        scans = load_outfit_scans(root / OUTFIT, body)
        body_canonical = body.pose(canonical_pose(), use_pose_blendshapes=False).vertices[0].numpy()
        base = StageOneConfig.preset("cpu")
        figures: list[dict] = []

        per_step = {}
        for mode in ("cached", "recompute"):
            task = TemplateTask(scans, body, field, _mode_config(base, mode))
            _step(task, 0)  # draws the first sample set (and, cached, searches it)
            per_step[mode] = statistics.median(_step(task, s) for s in range(1, 1 + TIMED_STEPS))
            name = f"stage_one.seconds_per_step.{mode}"
            figures.append({"name": name, "value": round(per_step[mode], 3), "unit": "s"})
        figures.append(
            {
                "name": "stage_one.recompute_over_cached",
                "value": round(per_step["recompute"] / per_step["cached"], 1),
                "unit": "x",
                "target": ">= 5",
            }
        )

        task = TemplateTask(scans, body, field, base)
        t0 = time.perf_counter()
        check_s = 0.0
        tcfg = base.train
        fidelity_s: list[float] = []
        best = {m: 0.0 for m in IOU_MEASURES}
        reached: dict[str, tuple[float, int] | None] = {m: None for m in IOU_MEASURES}
        curve: list[dict] = []
        quality = None
        for step in range(base.train.steps):
            _step(task, step)
            if step + 1 == base.model.correspondence.resample_every:
                share = task.search_seconds / (time.perf_counter() - t0)
                figures.append(
                    {"name": "stage_one.cached_search_share", "value": round(share, 3), "unit": "", "target": "<= 0.10"}
                )
            if (step + 1) % CHECK_EVERY == 0:
                c0 = time.perf_counter()
                fidelity = template_fidelity(task, tcfg.fidelity_resolution)
                fidelity_s.append(time.perf_counter() - c0)
                template = extract_from_task(task, body, field)
                task.network.train()
                quality = template_quality(
                    template.vertices,
                    template.faces,
                    root / OUTFIT,
                    template.meta["template_scan"],
                    body_canonical,
                    IOU_POINTS,
                )
                ious = {
                    "canonical": quality.canonical.iou,
                    "at_template_pose": quality.at_template_pose.iou if quality.at_template_pose else 0.0,
                }
                curve.append(
                    {"step": step + 1, **{m: round(v, 4) for m, v in ious.items()}, "fidelity": round(fidelity, 4)}
                )
                for m, v in ious.items():
                    best[m] = max(best[m], v)
                    if v >= IOU_TARGET and reached[m] is None:  # the last extraction counts, earlier checks do not
                        reached[m] = (time.perf_counter() - t0 - check_s, step + 1)
                if all(r is not None for r in reached.values()):
                    break
                check_s += time.perf_counter() - c0
        figures.append(
            {
                "name": "stage_one.keep_best_check_seconds",
                "value": round(statistics.median(fidelity_s), 2) if fidelity_s else None,
                "unit": "s",
                "every_steps": tcfg.check_every,
            }
        )
        for m in IOU_MEASURES:
            hit = reached[m]
            figures.append(
                {
                    "name": f"stage_one.{OUTFIT}.seconds_to_iou_{IOU_TARGET}.{m}",
                    "value": None if hit is None else round(hit[0], 1),
                    "unit": "s",
                    "steps": None if hit is None else hit[1],
                    "best_iou": round(best[m], 4),
                    "target": "<= 900",
                }
            )
        bound = None
        if quality is not None and quality.template_scan is not None:
            # the canonical IoU of a perfect stage one: the ground truth at the template's pose
            with np.load(root / OUTFIT / CANONICAL_FRAMES_FILE) as frames:
                files = [str(f) for f in frames["files"]]
                at_pose = frames["vertices"][files.index(quality.template_scan)].astype(np.float64)
            gt = load_mesh(root / OUTFIT / CANONICAL_MESH_FILE)
            bound = round(volumetric_iou(at_pose, gt.faces, gt.vertices, gt.faces, IOU_POINTS).iou, 4)
        figures.append(
            {
                "name": f"stage_one.{OUTFIT}.iou_curve",
                "canonical_iou_of_the_ground_truth_at_the_template_pose": bound,
                "value": round(best["at_template_pose"], 4),
                "unit": "",
                "curve": curve,
                "template_scan": quality.template_scan if quality else None,
                "mid_shin_loops": quality.mid_shin_loops if quality else None,
            }
        )
    return figures
