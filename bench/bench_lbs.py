"""LBS posing throughput of the built-in body (frames per second) at batch 1 and 32."""

from __future__ import annotations

import numpy as np
import torch

from bench.timing import median_seconds
from fite_core.body import load_body
from fite_core.data.poses import builtin_motion


def run() -> list[dict]:
    body = load_body("default")
    motion = builtin_motion("dance")
    figures = []
    for batch in (1, 32):
        idx = np.arange(batch) % motion.poses.shape[0]
        pose = torch.as_tensor(motion.poses[idx], dtype=torch.float32)
        transl = torch.as_tensor(motion.transl[idx], dtype=torch.float32)
        with torch.no_grad():
            sec = median_seconds(lambda p=pose, t=transl: body.pose(p, t), repeats=7)
        figures.append(
            {
                "name": f"lbs.frames_per_s.batch{batch}",
                "value": round(batch / sec, 1),
                "unit": "frames/s",
                "vertices": body.num_vertices,
                "threads": torch.get_num_threads(),
            }
        )
    return figures
