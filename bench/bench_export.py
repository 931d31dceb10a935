"""Mesh exports of the 127-frame dance at the ``cpu`` preset's template size: seconds and bytes of the
``glb`` (with and without per-frame normals) and ``ply_mesh`` exports, and seconds per frame of
``poisson_ply`` (its first ``POISSON_FRAMES`` frames), beside the point animation of the same avatar.

Setup: the synthetic skirt (``test`` preset) with a STAND-IN template of the cpu preset's size: its
ground-truth canonical mesh meshed like a cpu extraction (occupancy from the mesh's winding number on
the cpu preset's marching-cubes grid over the canonical body's cube, ``TEMPLATE_POINTS`` points spread
evenly, nearest-body-point weights); the cpu networks after one training step (speed does not depend on
the weights), one torch thread. Noisy machine: one run each.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import igl  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import trimesh  # noqa: E402

from fite_core.avatar.animate import animate  # noqa: E402
from fite_core.avatar.config import AvatarTrainConfig  # noqa: E402
from fite_core.avatar.train import train_avatar  # noqa: E402
from fite_core.body.canonical import canonical_pose, pose_canonical  # noqa: E402
from fite_core.body.loaders import load_body  # noqa: E402
from fite_core.data import builtin_motion  # noqa: E402
from fite_core.export import export_motion  # noqa: E402
from fite_core.synthetic import generate  # noqa: E402
from fite_core.template.artefact import Template  # noqa: E402
from fite_core.template.config import STAGE_ONE_PRESETS  # noqa: E402
from fite_core.template.extract import Cube, mesh_level_set  # noqa: E402
from fite_core.template.inputs import load_outfit_scans  # noqa: E402
from testkit.stage2 import mesh_template  # noqa: E402

EXTRACTION = STAGE_ONE_PRESETS["cpu"].extraction
TEMPLATE_POINTS = EXTRACTION.num_points
POISSON_FRAMES = 10
OUTFIT = "skirt"


def cpu_size_template(outfit_dir: Path, body) -> Template:  # noqa: ANN001
    """The stand-in template of the module docstring."""
    gt = trimesh.load(outfit_dir / "gt_canonical.ply", process=False)
    canon = pose_canonical(body, canonical_pose())
    cube = Cube.around(canon.vertices, EXTRACTION.cube_margin)
    res = EXTRACTION.resolution
    grid_points = cube.grid_points(res).reshape(-1, 3)
    winding = igl.fast_winding_number(np.asarray(gt.vertices, np.float64), np.asarray(gt.faces, np.int64), grid_points)
    mesh = mesh_level_set((winding.reshape(res, res, res) - 0.5).astype(np.float32), cube).mesh
    return mesh_template(mesh, body, OUTFIT, TEMPLATE_POINTS)


def run() -> list[dict]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    figures: list[dict] = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            generate(root / "s", outfits=(OUTFIT,), frames=6, seed=0, config="test")
            outfit_dir = root / "s" / OUTFIT
            body = load_body(outfit_dir / "body.npz")
            template = cpu_size_template(outfit_dir, body)
            config = AvatarTrainConfig.preset("cpu", steps=1)
            avatar = train_avatar([load_outfit_scans(outfit_dir, body)], [template], config, body).avatar
            seq = builtin_motion("dance")
            shape = {"vertices": int(len(template.vertices)), "faces": int(len(template.faces))}
            for fmt, normals in (("glb", True), ("glb", False), ("ply_mesh", True)):
                out = root / f"{fmt}_{normals}"
                r = export_motion(avatar, OUTFIT, seq.poses, seq.transl, seq.fps, fmt, out, normals=normals)
                name = f"export.{fmt}" + ("" if normals else "_no_normals")
                figures.append(
                    {"name": name, "frames": r.frames, **shape, "mb": round(r.size / 1e6, 1), "s": round(r.seconds, 1)}
                )
            t0 = time.perf_counter()
            animate(avatar, OUTFIT, seq.poses, seq.transl)
            figures.append(
                {
                    "name": "export.points_animation",
                    "frames": seq.num_frames,
                    "points": TEMPLATE_POINTS,
                    "s": round(time.perf_counter() - t0, 1),
                }
            )
            p, t = seq.poses[:POISSON_FRAMES], seq.transl[:POISSON_FRAMES]
            r = export_motion(avatar, OUTFIT, p, t, seq.fps, "poisson_ply", root / "poisson.zip")
            figures.append(
                {
                    "name": "export.poisson_ply",
                    "frames": r.frames,
                    "s_per_frame": round(r.seconds / r.frames, 2),
                    "mb": round(r.size / 1e6, 1),
                }
            )
    finally:
        torch.set_num_threads(before)
    return figures
