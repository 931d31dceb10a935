"""Stage one on real (synthetic) scans: cached vs recompute step time, search share, time to IoU.

Data: `fite synth` dress on the built-in body (24 frames: 12 training scans), a 64³ skinning
field. Figures:
- seconds per training step in ``cached`` and ``recompute`` mode (median over steps that do not
  draw a new sample set), and their ratio (target >= 5x);
- the share of correspondence search in a ``cached`` run of 200 steps (target <= 10%);
- wall time of a ``cpu``-preset stage one on the dress until the volumetric IoU of the extracted
  template reaches 0.90 (checked every 100 steps, target <= 15 min), or the best IoU reached
  within the preset's steps; both IoUs of :func:`fite_core.template.quality.template_quality` are
  reported at every check (against ``gt_canonical.ply``, and against the ground truth at the
  template's pose, the shape paper Eq. 7 extracts), the first decides, and the mid-shin slice of
  the last template (one loop: the dress joins the legs).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from fite_core.body import canonical_pose, load_body
from fite_core.data.synthetic import generate
from fite_core.skinning import compute_diffused_skinning, skinning_preset
from fite_core.template.inputs import load_outfit_scans
from fite_core.template.quality import template_quality
from fite_core.template.train import StageOneConfig, TemplateTask, extract_from_task

OUTFIT = "dress"
FRAMES = 24
TIMED_STEPS = 6
SHARE_STEPS = 200
IOU_TARGET = 0.90
CHECK_EVERY = 100
IOU_POINTS = 200_000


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
        best_iou, reached_s, reached_step, check_s = 0.0, None, None, 0.0
        curve: list[dict] = []
        quality = None
        for step in range(base.train.steps):
            _step(task, step)
            if step + 1 == SHARE_STEPS:
                share = task.search_seconds / (time.perf_counter() - t0)
                figures.append(
                    {"name": "stage_one.cached_search_share", "value": round(share, 3), "unit": "", "target": "<= 0.10"}
                )
            if (step + 1) % CHECK_EVERY == 0:
                c0 = time.perf_counter()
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
                iou = quality.canonical.iou
                at_pose = round(quality.at_template_pose.iou, 4) if quality.at_template_pose else None
                curve.append({"step": step + 1, "iou": round(iou, 4), "iou_at_template_pose": at_pose})
                best_iou = max(best_iou, iou)
                if iou >= IOU_TARGET:  # the time of the last extraction counts, the earlier checks do not
                    reached_s, reached_step = time.perf_counter() - t0 - check_s, step + 1
                    break
                check_s += time.perf_counter() - c0
        figures.append(
            {
                "name": f"stage_one.{OUTFIT}.seconds_to_iou_{IOU_TARGET}",
                "value": None if reached_s is None else round(reached_s, 1),
                "unit": "s",
                "steps": reached_step,
                "best_iou": round(best_iou, 4),
                "target": "<= 900",
                "curve": curve,
                "template_scan": quality.template_scan if quality else None,
                "mid_shin_loops": quality.mid_shin_loops if quality else None,
            }
        )
    return figures
