"""Position-map rendering speed at 128² and 256² (4 views), OSMesa vs reference.

Figures: ``rasterize_ms.<backend>.<res>``: the pose-independent rasterisation of the mesh in
the 4 views (once per template and config); ``posmap_cold_ms.<backend>.<res>``: one pose of a
mesh not rasterised yet (rasterisation + interpolation); ``posmap_ms_per_pose.<res>.batch<B>``:
a pose of an already rasterised mesh (interpolation only, backend-independent), B poses per
call; and the backends' agreement (max abs error on pixels both cover, mask IoU).

Mesh: the built-in default body in its canonical pose when its asset exists (~27k faces),
otherwise the tests' marching-cubes human blob (~28k faces). Posed positions: random poses,
root orientation zero. Each figure is the median of ``RUNS`` timed calls after one warm-up
call (the machine is shared: medians, still noisy), with ``TORCH_THREADS`` torch threads.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench.timing import median_seconds  # noqa: E402
from fite_core.avatar.render import RenderConfig, RenderMesh, osmesa_available, render_position_maps  # noqa: E402
from fite_core.avatar.render.osmesa import rasterize_osmesa  # noqa: E402
from fite_core.avatar.render.reference import rasterize_reference  # noqa: E402

RUNS = 5
BATCHES = (1, 8)
RESOLUTIONS = (128, 256)
BLOB_VOXEL = 0.014
POSE_SCALE = 0.3
SEED = 0
TORCH_THREADS = 1
"""torch intra-op threads during the bench. On the shared 2-core machine a 2-thread OpenMP region
waits for a descheduled worker, and tiny ops (the per-pose gather) took 50-300 ms instead of 2."""


def _mesh_and_poses(batch: int) -> tuple[str, RenderMesh, np.ndarray]:
    from fite_core.body import canonical_pose, default_body_path, load_body

    rng = np.random.default_rng(SEED)
    if default_body_path().is_file():
        body = load_body("default")
        mesh = RenderMesh(body.pose(canonical_pose()).vertices[0].numpy(), body.faces)
        poses = np.tile(canonical_pose(), (batch, 1)) + POSE_SCALE * rng.standard_normal((batch, 72))
        poses[:, :3] = 0.0
        return "default_body", mesh, body.pose(poses.astype(np.float32)).vertices.numpy()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from testkit.human_blob import make_human_blob, posed_positions

    blob = make_human_blob(BLOB_VOXEL)
    return "human_blob", RenderMesh(blob.vertices, blob.faces), posed_positions(blob, batch, seed=SEED)


def _median_ms(fn: Callable[[], object]) -> float:
    return 1000.0 * median_seconds(fn, repeats=RUNS, warmup=1)  # warm-up: context, shaders, caches


def _rasterizer(backend: str) -> Callable[..., object]:
    return rasterize_osmesa if backend == "osmesa" else rasterize_reference


def run() -> list[dict]:
    previous = torch.get_num_threads()
    torch.set_num_threads(TORCH_THREADS)
    try:
        return _run()
    finally:
        torch.set_num_threads(previous)


def _run() -> list[dict]:
    name, mesh, posed_all = _mesh_and_poses(max(BATCHES))
    context = {
        "mesh": name,
        "faces": int(mesh.faces.shape[0]),
        "runs": RUNS,
        "statistic": "median",
        "torch_threads": TORCH_THREADS,
    }
    backends = ["osmesa", "reference"] if osmesa_available() else ["reference"]
    out: list[dict] = []
    for res in RESOLUTIONS:
        for backend in backends:
            cfg = RenderConfig(resolution=res, backend=backend)
            raster = _rasterizer(backend)
            ms = _median_ms(lambda: raster(mesh.vertices, mesh.faces, cfg.views, cfg.box, res))  # noqa: B023
            extra = {"backend": backend, "resolution": res, "views": cfg.num_views, **context}
            # a pose whose mesh is not rasterised yet: rasterisation + interpolation
            interp = _median_ms(lambda: render_position_maps(mesh, posed_all[:1], cfg))  # noqa: B023
            out.append({"name": f"render.rasterize_ms.{backend}.{res}", "value": round(ms, 2), "unit": "ms", **extra})
            out.append(
                {
                    "name": f"render.posmap_cold_ms.{backend}.{res}",
                    "value": round(ms + interp, 2),
                    "unit": "ms",
                    **extra,
                }
            )
        # poses of a rasterised mesh: interpolation only, the same for every backend
        cfg = RenderConfig(resolution=res, backend=backends[0])
        for batch in BATCHES:
            ms = _median_ms(lambda: render_position_maps(mesh, posed_all[:batch], cfg)) / batch  # noqa: B023
            out.append(
                {
                    "name": f"render.posmap_ms_per_pose.{res}.batch{batch}",
                    "value": round(ms, 3),
                    "unit": "ms",
                    "resolution": res,
                    "batch": batch,
                    "device": cfg.device,
                    **context,
                }
            )
        if "osmesa" in backends:
            fast = render_position_maps(mesh, posed_all, RenderConfig(resolution=res, backend="osmesa"))
            ref = render_position_maps(mesh, posed_all, RenderConfig(resolution=res, backend="reference"))
            both = fast.masks & ref.masks
            err = float((fast.maps - ref.maps).abs().amax(2)[both].max())
            iou = float(both.sum() / (fast.masks | ref.masks).sum())
            agree = {"resolution": res, "poses": int(posed_all.shape[0]), **context}
            out.append({"name": f"render.osmesa_vs_reference_max_abs_error.{res}", "value": err, "unit": "m", **agree})
            out.append({"name": f"render.osmesa_vs_reference_mask_iou.{res}", "value": iou, "unit": "", **agree})
    return out
