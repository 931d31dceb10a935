"""Animation of a trained avatar: a whole pose sequence in batches -> points + normals per frame.

For each batch of poses: position maps of the outfit's template mesh (root orientation removed,
no translation; through a :class:`PosMapCache`, so a pose is rendered once), the relative
transforms canonical -> pose of the full pose, one forward pass of the frozen networks, the
translation added back. Output in the scan's frame. :func:`write_animation` writes one binary PLY
per frame (``frame_0000.ply`` ...), only after every frame is computed.

Dimension legend: T frames, B batch, N template points, J joints.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from jaxtyping import Float

from fite_core.avatar.artefact import Avatar, OutfitEntry
from fite_core.avatar.model import PointAvatar
from fite_core.avatar.posing import Skeleton, canonical_transforms, check_motion, position_maps
from fite_core.avatar.render import PosMapCache, RenderConfig
from fite_core.data.mesh_io import save_points_ply
from fite_core.errors import InvalidInputError
from fite_core.progress import NULL_PROGRESS, Progress

log = logging.getLogger(__name__)

DEFAULT_BATCH = 8
FRAME_NAME = "frame_{:04d}.ply"


@dataclass(frozen=True)
class AnimationFrames:
    """Per-frame predictions (float32, scan frame, translation included)."""

    points: Float[np.ndarray, "T N 3"]
    normals: Float[np.ndarray, "T N 3"]

    @property
    def num_frames(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True)
class BatchInputs:
    """Network inputs of a batch of poses of one outfit."""

    posmaps: torch.Tensor  # B V 3 H W
    transforms: torch.Tensor  # B J 4 4
    transl: torch.Tensor  # B 3


def batch_inputs(
    entry: OutfitEntry,
    skeleton: Skeleton,
    render: RenderConfig,
    poses: Float[np.ndarray, "B 72"],
    transl: Float[np.ndarray, "B 3"],
    cache: PosMapCache | None = None,
    device: str = "cpu",
) -> BatchInputs:
    """Position maps (cached), transforms canonical -> pose and translations of ``poses``."""
    maps = position_maps(entry.mesh, entry.vertex_weights, skeleton, poses, render, cache).maps
    tf = canonical_transforms(skeleton, torch.as_tensor(poses, dtype=torch.float32))
    return BatchInputs(
        posmaps=maps.to(device, torch.float32),
        transforms=tf.to(device),
        transl=torch.as_tensor(transl, dtype=torch.float32, device=device),
    )


def outfit_tensors(entry: OutfitEntry, device: str = "cpu") -> dict[str, torch.Tensor]:
    """Template points, normals, weights and geometric features as float32 tensors."""
    return {
        k: torch.as_tensor(getattr(entry, k), dtype=torch.float32, device=device)
        for k in ("points", "normals", "point_weights", "geom")
    }


def animate_entry(
    model: PointAvatar,
    entry: OutfitEntry,
    skeleton: Skeleton,
    render: RenderConfig,
    poses: object,
    transl: object | None = None,
    batch_size: int = DEFAULT_BATCH,
    progress: Progress = NULL_PROGRESS,
    cache: PosMapCache | None = None,
    stage: str = "avatar.animate",
) -> AnimationFrames:
    """Animate one outfit entry with ``model`` (see :func:`animate`)."""
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise InvalidInputError(f"batch_size = {batch_size!r}", "a positive integer number of frames")
    p, t = check_motion(poses, transl)
    device = str(next(model.parameters()).device)
    tens = outfit_tensors(entry, device)
    uv = model.project_template(tens["points"])
    cache = cache if cache is not None else PosMapCache()
    frames = p.shape[0]
    points = np.empty((frames, entry.num_points, 3), np.float32)
    normals = np.empty_like(points)
    was_training = model.training
    model.eval()
    progress.update(stage, 0, frames)
    try:
        with torch.no_grad():
            for lo in range(0, frames, batch_size):
                progress.check_cancelled()
                hi = min(lo + batch_size, frames)
                x = batch_inputs(entry, skeleton, render, p[lo:hi], t[lo:hi], cache, device)
                out = model(x.posmaps, tens["points"], tens["point_weights"], tens["geom"], x.transforms, x.transl, uv)
                points[lo:hi] = out.points.cpu().numpy()
                normals[lo:hi] = out.normals.cpu().numpy()
                progress.update(stage, hi, frames)
    finally:
        model.train(was_training)
    return AnimationFrames(points=points, normals=normals)


def animate(
    avatar: Avatar,
    outfit: str,
    poses: object,
    transl: object | None = None,
    batch_size: int = DEFAULT_BATCH,
    progress: Progress = NULL_PROGRESS,
    cache: PosMapCache | None = None,
    device: str = "cpu",
) -> AnimationFrames:
    """Points + unit normals of ``outfit`` in every pose (T x 72) with translations (T x 3, default 0).

    Raises:
        InvalidInputError: unknown outfit (the message lists the avatar's outfits), NaN/Inf poses.
        ShapeError: poses not T x 72, or not one translation per pose.
    """
    entry = avatar.outfit(outfit)
    check_motion(poses, transl)
    model = avatar.build_model(device)
    render = avatar.render_config
    return animate_entry(model, entry, avatar.skeleton, render, poses, transl, batch_size, progress, cache)


def write_animation(directory: str | Path, frames: AnimationFrames, progress: Progress = NULL_PROGRESS) -> list[Path]:
    """Write ``frame_0000.ply`` ... (binary little-endian x y z nx ny nz) into ``directory``.

    The files are written into a temporary folder beside ``directory`` and moved in at the end,
    so a failure leaves no partial animation behind. Existing ``frame_*.ply`` files are replaced.
    """
    out = Path(directory)
    if out.exists() and not out.is_dir():
        raise InvalidInputError(f"{str(out)!r} exists and is not a folder", "a new or existing folder for the frames")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        names = []
        for i in range(frames.num_frames):
            progress.check_cancelled()
            save_points_ply(tmp / FRAME_NAME.format(i), frames.points[i], frames.normals[i])
            names.append(FRAME_NAME.format(i))
            progress.update("avatar.write", i + 1, frames.num_frames)
        out.mkdir(exist_ok=True)
        for old in out.glob("frame_*.ply"):
            old.unlink()
        for name in names:
            os.replace(tmp / name, out / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    log.info("wrote %d frames to %s", frames.num_frames, out)
    return [out / n for n in names]
