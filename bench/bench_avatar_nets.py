"""Stage two's networks: parameter counts and forward + backward time of one training batch.

One batch = 4 poses x 4 views of position maps, N template points, the full loss (Chamfer terms
against N ground-truth points with nearest neighbours by the KD-tree, regularisers), backward.
Presets: ``cpu`` (128², N = 10k) and ``paper`` (256², N = 50k). Synthetic inputs (random maps,
points on a sphere): the timing depends only on the sizes. Medians of a few runs; on a shared
2-core machine the figures are noisy.
"""

from __future__ import annotations

import time

import torch

from bench.timing import median_seconds, peak_rss_mb
from fite_core.avatar.config import AvatarNetConfig, LossConfig
from fite_core.avatar.decoder import GeometricFeatures
from fite_core.avatar.losses import avatar_loss
from fite_core.avatar.model import PointAvatar
from fite_core.avatar.nearest import nearest_indices
from fite_core.train import count_parameters

BATCH = 4
NUM_JOINTS = 24
POINTS = {"cpu": 10_000, "paper": 50_000}
REPEATS = {"cpu": 3, "paper": 1}


def _step_fn(name: str, n: int):
    torch.manual_seed(0)
    cfg = AvatarNetConfig.preset(name)
    model = PointAvatar(cfg)
    feats = GeometricFeatures({"a": n}, cfg.geom_dim, cfg.geom_init_std)
    d = torch.nn.functional.normalize(torch.randn(n, 3), dim=-1)
    pts = 0.4 * d
    w = torch.softmax(torch.randn(n, NUM_JOINTS), -1)
    r = cfg.resolution
    maps = 0.5 * torch.randn(BATCH, cfg.num_views, 3, r, r)
    tr = torch.eye(4).expand(BATCH, NUM_JOINTS, 4, 4).contiguous()
    gt, gt_n = (pts + 0.01).expand(BATCH, -1, -1), d.expand(BATCH, -1, -1)
    uv = model.project_template(pts)
    loss_cfg = LossConfig()

    def step() -> None:
        model.zero_grad(set_to_none=True)
        out = model(maps, pts, w, feats("a"), tr, uv=uv)
        avatar_loss(out, feats("a"), gt, gt_n, loss_cfg).total.backward()

    return cfg, model, step


def run() -> list[dict]:
    figures: list[dict] = []
    threads = torch.get_num_threads()
    for name in ("cpu", "paper"):
        n = POINTS[name]
        cfg, model, step = _step_fn(name, n)
        ctx = {"preset": name, "batch": BATCH, "points": n, "resolution": cfg.resolution, "threads": threads}
        figures.append(
            {
                "name": f"avatar.{name}.params.unet_per_view",
                "value": count_parameters(model.encoder.unets[0]),
                "unit": "parameters",
                **ctx,
            }
        )
        figures.append(
            {
                "name": f"avatar.{name}.params.decoder",
                "value": count_parameters(model.decoder),
                "unit": "parameters",
                **ctx,
            }
        )
        figures.append(
            {
                "name": f"avatar.{name}.params.corrector",
                "value": count_parameters(model.corrector),
                "unit": "parameters",
                **ctx,
            }
        )
        figures.append(
            {"name": f"avatar.{name}.params.networks", "value": count_parameters(model), "unit": "parameters", **ctx}
        )
        sec = median_seconds(step, repeats=REPEATS[name], warmup=1)
        figures.append({"name": f"avatar.{name}.train_step", "value": round(sec, 3), "unit": "s/batch", **ctx})
        figures.append({"name": f"avatar.{name}.peak_rss", "value": round(peak_rss_mb()), "unit": "MiB", **ctx})
    q = torch.rand(1, 50_000, 3)
    for method in ("kdtree", "cdist"):
        t0 = time.perf_counter()
        nearest_indices(q, q.flip(1), method=method)
        figures.append(
            {
                "name": f"avatar.nearest.{method}.50k_x_50k",
                "value": round(time.perf_counter() - t0, 3),
                "unit": "s",
                "threads": threads,
            }
        )
    return figures
