"""Animations (a pose sequence, as PLY frames and one zip) and posing on demand (a few poses, answered
directly from an in-memory cache of recently used avatars)."""

from __future__ import annotations

import base64
import logging
import threading
import zipfile
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from api.core import pointbin
from api.core.db.models import Animation
from api.core.storage import file_sha256
from worker.inputs import animation_inputs
from worker.runner import InputMissingError, JobContext
from worker.tasks.export import animation_preview

if TYPE_CHECKING:
    from fite_core.avatar.artefact import Avatar as TrainedAvatar
    from fite_core.avatar.model import PointAvatar

log = logging.getLogger(__name__)

FRAME_NAME = "frame_{:04d}.ply"
BATCH = 8


def run_animation(ctx: JobContext) -> dict[str, Any]:
    import torch

    from fite_core.jobs import AnimationConfig, animation_job

    torch.set_num_threads(ctx.services.settings.animate_torch_threads)
    inputs = animation_inputs(ctx, "the uploaded pose sequence")
    ani, model, seq = inputs.animation, inputs.model, inputs.poses
    config = AnimationConfig(ani.method, BATCH)
    result = animation_job(model, ani.outfit, seq, ctx.scratch / "frames", config, ctx.progress)
    frames, paths = result.frames, result.paths
    prefix = f"animations/{ani.id}"
    shas = []
    archive = ctx.scratch / "frames.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_STORED) as zf:
        for i, path in enumerate(paths):
            ctx.progress.check_cancelled()
            ctx.services.store.put_file(f"{prefix}/{FRAME_NAME.format(i)}", path)
            shas.append(file_sha256(path))
            zf.write(path, FRAME_NAME.format(i))
            ctx.progress.update("animation.store", i + 1, len(paths))
    ctx.services.store.put_file(f"{prefix}/frames.zip", archive, move=True)
    with ctx.services.db.transaction() as s:
        live = s.get(Animation, ani.id)
        if live is None:
            ctx.services.store.delete_prefix(prefix)
            raise InputMissingError(f"animation {ani.id} was deleted while it was computed")
        live.frames, live.points, live.fps = frames.num_frames, int(frames.points.shape[1]), float(seq.fps)
        live.prefix, live.frame_sha256 = prefix, shas
    preview = animation_preview(ctx, ani.id, frames.points[0], frames.normals[0])
    return {"frames": frames.num_frames, "points": int(frames.points.shape[1]), "fps": float(seq.fps), **preview}


class LocalFiles(Protocol):
    """What posing needs of the artefact store: a local file holding an object (api.core.storage's stores)."""

    def local_path(self, key: str) -> Path: ...


@dataclass
class _Loaded:
    avatar: TrainedAvatar
    model: PointAvatar  # the avatar's networks, built once


class AvatarCache:
    """The last few avatars used for posing, loaded with their networks built (LRU)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: OrderedDict[str, _Loaded] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, sha: str, load: Callable[[], _Loaded]) -> _Loaded:
        with self._lock:
            if sha in self._items:
                self._items.move_to_end(sha)
                self.hits += 1
                return self._items[sha]
        loaded = load()
        with self._lock:
            self.misses += 1
            self._items[sha] = loaded
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return loaded


def pose_points(
    cache: AvatarCache,
    store: LocalFiles,
    key: str,
    sha: str,
    outfit: str,
    poses: list[list[float]],
    transl: list[list[float]] | None,
    encoding: str,
    threads: int = 1,
) -> dict[str, Any]:
    """The body of the posing task: ``{"data": base64 compact binary}`` or ``{"error": why}``."""
    import numpy as np
    import torch

    from fite_core.avatar.animate import animate_entry
    from fite_core.avatar.artefact import load_avatar
    from fite_core.errors import InvalidInputError

    torch.set_num_threads(threads)

    def load() -> _Loaded:
        avatar = load_avatar(store.local_path(key))
        return _Loaded(avatar, avatar.build_model())

    try:
        loaded = cache.get(sha, load)
        entry = loaded.avatar.outfit(outfit)
        p = np.asarray(poses, dtype=np.float32)
        t = None if transl is None else np.asarray(transl, dtype=np.float32)
        with torch.no_grad():
            frames = animate_entry(
                loaded.model, entry, loaded.avatar.skeleton, loaded.avatar.render_config, p, t, batch_size=BATCH
            )
        data = pointbin.encode_frames(frames.points, frames.normals, encoding=encoding)
    except FileNotFoundError:
        return {"error": "the avatar file is missing from the store"}
    except InvalidInputError as err:
        return {"error": str(err)}
    return {"data": base64.b64encode(data).decode()}
