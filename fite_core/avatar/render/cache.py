"""A cache of position maps: each pose is rendered once.

Key: (mesh fingerprint, pose key, :meth:`RenderConfig.cache_key`); the pose key is the pose's
bytes (e.g. the 72 SMPL values as float32) or, when none is given, a hash of the posed
positions themselves. Backend, device and batching are not part of the key (backends agree to
~1e-4 m). Entries live in an in-memory LRU bounded in bytes, and optionally in a directory of
``.npz`` files (one per entry, written atomically; unreadable files are re-rendered).

Thread-safe (one lock); the disk layer may be shared by processes (atomic renames; the same key
always holds the same maps).

Dimension legend: B poses, N views, H height, W width, V vertices.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jaxtyping import Bool, Float
from torch import Tensor

from fite_core.atomic import save_npz_atomic
from fite_core.avatar.render.posmap import PositionMaps, RenderMesh, check_posed, render_position_maps
from fite_core.avatar.render.views import RenderConfig
from fite_core.errors import InvalidInputError

logger = logging.getLogger(__name__)

DEFAULT_MAX_BYTES = 512 * 1024 * 1024
"""In-memory bound: ~680 poses at 128², ~170 at 256² (4 views)."""
KEY_HEX_DIGITS = 32

PosedSource = Tensor | np.ndarray | Callable[[list[int]], Any]
"""Posed positions B x V x 3, or a function from the indices of the poses to render (cache
misses) to their posed positions (len x V x 3): LBS then runs only for misses."""


def pose_key(pose: Any) -> bytes:
    """The bytes of one pose (any array-like, e.g. 72 axis-angle values), as float32."""
    if isinstance(pose, bytes):
        return pose
    if isinstance(pose, Tensor):
        pose = pose.detach().cpu().numpy()
    arr = np.ascontiguousarray(np.asarray(pose, dtype=np.float32))
    return np.asarray(arr.shape, dtype=np.int64).tobytes() + arr.tobytes()


@dataclass(frozen=True)
class _Entry:
    maps: Float[np.ndarray, "N 3 H W"]
    masks: Bool[np.ndarray, "N H W"]

    @property
    def nbytes(self) -> int:
        return int(self.maps.nbytes + self.masks.nbytes)


@dataclass
class CacheStats:
    """Counts since creation: memory hits, disk hits, rendered poses."""

    memory_hits: int = 0
    disk_hits: int = 0
    rendered: int = 0


class PosMapCache:
    """Position maps by (mesh, pose, config); see the module docstring.

    Args:
        max_bytes: bound of the in-memory LRU (0 disables the memory layer).
        directory: folder for the on-disk layer, or ``None`` for memory only.
    """

    def __init__(self, max_bytes: int = DEFAULT_MAX_BYTES, directory: str | Path | None = None) -> None:
        if max_bytes < 0:
            raise InvalidInputError(f"max_bytes {max_bytes}", "a number of bytes >= 0")
        self.max_bytes = int(max_bytes)
        self.directory = Path(directory) if directory is not None else None
        self.stats = CacheStats()
        self._entries: OrderedDict[str, _Entry] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ keys and layers
    @staticmethod
    def key(mesh: RenderMesh, pose: bytes, config: RenderConfig) -> str:
        h = hashlib.sha256(f"{mesh.fingerprint()}|{config.cache_key()}|".encode())
        h.update(pose)
        return h.hexdigest()[:KEY_HEX_DIGITS]

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def memory_bytes(self) -> int:
        return self._bytes

    def clear(self) -> None:
        """Empty the memory layer (files on disk are kept)."""
        with self._lock:
            self._entries.clear()
            self._bytes = 0

    def _path(self, key: str) -> Path:
        assert self.directory is not None
        return self.directory / key[:2] / f"{key}.npz"

    def _get(self, key: str, shape: tuple[int, int]) -> _Entry | None:
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None:
                self._entries.move_to_end(key)
                self.stats.memory_hits += 1
                return entry
        if self.directory is None:
            return None
        entry = self._load(key, shape)
        if entry is not None:
            self.stats.disk_hits += 1
            self._remember(key, entry)
        return entry

    def _load(self, key: str, shape: tuple[int, int]) -> _Entry | None:
        path = self._path(key)
        if not path.is_file():
            return None
        try:
            with np.load(path) as z:
                entry = _Entry(maps=z["maps"].astype(np.float32), masks=z["masks"].astype(bool))
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
            logger.warning("ignoring unreadable position-map cache file %s: %s", path, exc)
            return None
        num_views, res = shape
        if entry.maps.shape != (num_views, 3, res, res) or entry.masks.shape != (num_views, res, res):
            logger.warning("ignoring position-map cache file %s of shape %s", path, entry.maps.shape)
            return None
        return entry

    def _remember(self, key: str, entry: _Entry) -> None:
        if entry.nbytes > self.max_bytes:
            return
        with self._lock:
            if key in self._entries:
                self._entries.move_to_end(key)
                return
            self._entries[key] = entry
            self._bytes += entry.nbytes
            while self._bytes > self.max_bytes:
                _, old = self._entries.popitem(last=False)
                self._bytes -= old.nbytes

    def _put(self, key: str, entry: _Entry) -> None:
        self._remember(key, entry)
        if self.directory is not None:
            save_npz_atomic(self._path(key), compressed=True, maps=entry.maps, masks=entry.masks)

    # ------------------------------------------------------------------ public
    def render(
        self,
        mesh: RenderMesh,
        posed: PosedSource,
        config: RenderConfig | None = None,
        poses: Sequence[Any] | None = None,
    ) -> PositionMaps:
        """Position maps of B poses, rendering only the poses not cached yet (in one batch).

        Args:
            mesh: the canonical template mesh.
            posed: posed positions (B x V x 3), or a function of the miss indices (see
                :data:`PosedSource`; it needs ``poses``).
            config: rendering config (default ``RenderConfig()``).
            poses: one key per pose (e.g. the B x 72 pose array, or bytes); ``None``: key by
                the posed positions' bytes.
        """
        config = config or RenderConfig()
        if poses is None:
            if callable(posed):
                raise InvalidInputError("posed is a function but no pose keys were given", "poses=B pose arrays")
            arr = check_posed(posed, mesh.num_vertices)
            keys = [hashlib.sha256(p.numpy().tobytes()).digest() for p in arr]
        else:
            keys = [pose_key(p) for p in poses]
            if not callable(posed):
                arr = check_posed(posed, mesh.num_vertices)
                if arr.shape[0] != len(keys):
                    raise InvalidInputError(
                        f"{len(keys)} pose keys for {arr.shape[0]} posed meshes", "one pose key per posed mesh"
                    )
        if not keys:
            raise InvalidInputError("no poses", "at least one pose")
        full = [self.key(mesh, k, config) for k in keys]
        shape = (config.num_views, config.resolution)
        entries: list[_Entry | None] = [self._get(k, shape) for k in full]
        missing = [i for i, e in enumerate(entries) if e is None]
        backend = "cache"
        if missing:
            if callable(posed):
                todo = check_posed(posed(missing), mesh.num_vertices)
                if todo.shape[0] != len(missing):
                    raise InvalidInputError(
                        f"posed function returned {todo.shape[0]} poses for {len(missing)} indices",
                        "one posed mesh per requested index",
                    )
            else:
                todo = arr[missing]
            cpu_config = replace(config, device="cpu")
            fresh = render_position_maps(mesh, todo, cpu_config)
            backend = fresh.backend
            for j, i in enumerate(missing):
                entry = _Entry(maps=fresh.maps[j].numpy(), masks=fresh.masks[j].numpy())
                self._put(full[i], entry)
                entries[i] = entry
            self.stats.rendered += len(missing)
        device = torch.device(config.device)
        maps = torch.from_numpy(np.stack([e.maps for e in entries if e is not None])).to(device)
        masks = torch.from_numpy(np.stack([e.masks for e in entries if e is not None])).to(device)
        return PositionMaps(maps=maps, masks=masks, backend=backend)
