"""Stage two speed at the ``cpu`` preset: animation frames/s of the 127-frame dance (position maps
included), peak memory, and seconds per training step.

Setup: the synthetic data set (``test`` preset, 2 outfits, 8 frames: 4 train scans each of 2000
points) with a STAND-IN template per outfit (the ground-truth canonical mesh, ``TEMPLATE_POINTS``
points spread evenly on it, nearest-body-point weights), the cpu networks (untrained: speed does
not depend on the weights). Animation: a fresh position-map cache, so every pose is rendered.
Training: median of ``STEP_RUNS`` steps after ``STEP_WARMUP``, torch threads of the preset
(1: on the shared 2-core box two threads were ~8x slower, see the report). Noisy machine: medians.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench.timing import peak_rss_mb  # noqa: E402
from fite_core.avatar.animate import animate  # noqa: E402
from fite_core.avatar.config import AvatarTrainConfig  # noqa: E402
from fite_core.avatar.posing import Skeleton  # noqa: E402
from fite_core.avatar.render import PosMapCache  # noqa: E402
from fite_core.avatar.train import AvatarTrainTask, entries_from_templates, train_avatar  # noqa: E402
from fite_core.body.canonical import canonical_pose  # noqa: E402
from fite_core.data import builtin_motion  # noqa: E402
from fite_core.template.config import STAGE_ONE_PRESETS  # noqa: E402
from testkit.stage2 import make_stage2_data  # noqa: E402

TEMPLATE_POINTS = STAGE_ONE_PRESETS["cpu"].extraction.num_points  # what a cpu-preset template has (6000)
OUTFITS = ("tight", "skirt")
FRAMES = 8
STEP_WARMUP = 2
STEP_RUNS = 6
ANIM_BATCH = 8
THREE_OUTFIT_BUDGET_MIN = 45.0


def run() -> list[dict]:
    cfg = AvatarTrainConfig.preset("cpu")
    before = torch.get_num_threads()
    torch.set_num_threads(cfg.num_threads or before)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            data = make_stage2_data(Path(tmp), OUTFITS, FRAMES, TEMPLATE_POINTS)
            body, templates, scans = data.body, data.templates, data.scans
            skeleton = Skeleton.from_body(body, canonical_pose())
            task = AvatarTrainTask(scans, entries_from_templates(scans, templates, cfg.net.geom_dim), skeleton, cfg)
            times = []
            for step in range(STEP_WARMUP + STEP_RUNS):
                t0 = time.perf_counter()
                task.optimizer.zero_grad(set_to_none=True)
                task.compute_loss(step).total.backward()
                task.optimizer.step()
                times.append(time.perf_counter() - t0)
            step_s = statistics.median(times[STEP_WARMUP:])
            avatar = train_avatar(scans, templates, AvatarTrainConfig.preset("cpu", steps=0), body).avatar
            dance = builtin_motion("dance")
            t0 = time.perf_counter()
            frames = animate(avatar, "skirt", dance.poses, dance.transl, ANIM_BATCH, cache=PosMapCache())
            anim_s = time.perf_counter() - t0
            assert np.isfinite(frames.points).all()
    finally:
        torch.set_num_threads(before)
    ctx = {"preset": "cpu", "template_points": TEMPLATE_POINTS, "threads": cfg.num_threads}
    return [
        {
            "name": "avatar.train_seconds_per_step",
            "value": step_s,
            "unit": "s",
            **ctx,
            "points_per_step": cfg.points_per_step,
            "gt_points_per_step": cfg.gt_points_per_step,
            "batch": cfg.batch_size,
        },
        {
            "name": "avatar.train_minutes_cpu_preset",
            "value": step_s * (cfg.steps or 0) / 60.0,
            "unit": "min",
            **ctx,
            "steps": cfg.steps,
            "budget_min": THREE_OUTFIT_BUDGET_MIN,
            "note": "steps are shared round-robin by all outfits: the same for 3 outfits together",
        },
        {
            "name": "avatar.animate_fps_dance",
            "value": dance.num_frames / anim_s,
            "unit": "frames/s",
            **ctx,
            "frames": dance.num_frames,
            "batch": ANIM_BATCH,
            "position_maps": "included (fresh cache)",
        },
        {"name": "avatar.peak_rss", "value": peak_rss_mb(), "unit": "MiB", **ctx},
    ]


if __name__ == "__main__":
    for row in run():
        print(row)
