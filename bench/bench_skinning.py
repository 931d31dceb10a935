"""Diffused skinning on the built-in default body: solve seconds, peak RSS, file sizes, figures.

Each resolution (64³, 128³) runs in its own child process (so its peak RSS is its own): it
solves ``REPEATS`` times (the first run also loads the compiled kernels from numba's cache;
compiling them the very first time after an install takes about a minute more and is not
counted), reports the median and the first, saves the last field as float16 and float32 and
measures its "done when" figures (issue 3). The machine is shared: medians.
Reference anchor (PointInterpolant, 24 joints, same kind of machine): about 36 s at 64³, 40 s at
128³, 400 MB.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

RESOLUTIONS = (64, 128)
REPEATS = int(os.environ.get("FITE_BENCH_SKINNING_REPEATS", "3"))
TARGET_SECONDS = {64: 15.0, 128: 40.0}
MB = 1e6


def _child(resolution: int, repeats: int, queue: Any) -> None:
    from fite_core.body import canonical_pose, load_body
    from fite_core.skinning import compute_diffused_skinning, pose_canonical, skinning_preset
    from fite_core.skinning.metrics import evaluate_field
    from fite_core.skinning.solver import peak_rss_mb

    body = load_body("default")
    config = skinning_preset(str(resolution))
    seconds, infos = [], []
    field = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        field = compute_diffused_skinning(body, canonical_pose(), config)
        seconds.append(time.perf_counter() - t0)
        infos.append(field.solve_info)
    rss = peak_rss_mb()
    assert field is not None
    sizes = {}
    with tempfile.TemporaryDirectory() as tmp:
        for half in (True, False):
            t0 = time.perf_counter()
            path = field.save(Path(tmp) / f"skin_{resolution}_{16 if half else 32}.npz", float16=half)
            sizes[half] = (path.stat().st_size / MB, time.perf_counter() - t0)
    figures = evaluate_field(field, pose_canonical(body, canonical_pose())).to_dict()
    queue.put({"seconds": seconds, "infos": infos, "rss": rss, "sizes": sizes, "figures": figures})


def _measure(resolution: int) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(resolution, REPEATS, queue))
    proc.start()
    result = queue.get()
    proc.join()
    return result


def run() -> list[dict]:
    out: list[dict] = []
    for r in RESOLUTIONS:
        m = _measure(r)
        ctx = {"resolution": r, "repeats": REPEATS, "joints": 24, "threads": os.cpu_count()}
        info = m["infos"][-1]
        out.append(
            {
                "name": f"skinning.solve_seconds.{r}",
                "value": round(statistics.median(m["seconds"]), 2),
                "unit": "s",
                "first_run_s": round(m["seconds"][0], 2),
                "runs_s": [round(s, 2) for s in m["seconds"]],
                "setup_s": round(info["setup_seconds"], 2),
                "multigrid_s": round(info["solve_seconds"], 2),
                "fine_iterations": info["fine_iterations"],
                "target_s": TARGET_SECONDS[r],
                **ctx,
            }
        )
        out.append({"name": f"skinning.peak_rss.{r}", "value": round(m["rss"], 1), "unit": "MiB", **ctx})
        for half, (size, secs) in m["sizes"].items():
            kind = "float16" if half else "float32"
            out.append(
                {
                    "name": f"skinning.file_size.{r}.{kind}",
                    "value": round(size, 2),
                    "unit": "MB",
                    "save_s": round(secs, 2),
                    **ctx,
                }
            )
        fig = m["figures"]
        for key in (
            "max_sum_error",
            "surface_l1_mean",
            "surface_l1_p95",
            "shell_jump_ratio",
            "outer_shell_jump_ratio",
            "mirror_l1_mean",
        ):
            out.append({"name": f"skinning.{key}.{r}", "value": fig[key], "unit": "", **ctx})
        for k, v in fig["offset_l1_mean"].items():
            out.append({"name": f"skinning.offset_l1_mean.{k}.{r}", "value": v, "unit": "", **ctx})
    return out
